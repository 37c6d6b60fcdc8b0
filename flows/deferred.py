"""Prefect tasks made on first use, so that importing the tasks does not import Prefect.

Importing Prefect takes 1.5–2 s, and a process that only answers finished videos from the store
(``tasks.probe``, a collection rerun) calls the tasks' plain functions and never a task run. So the
tasks' modules decorate with :func:`task` from here: the object it returns is the plain function's
``.fn`` at once, and the real ``prefect.Task`` (built with the same options, once, on first use)
for everything else: calling it inside a flow, ``.submit``, ``.with_options``, ``.name``. Flows stay
real Prefect flows, made where they are defined (``depthsync_flows.video``, ``.collection``).
"""
from __future__ import annotations

import functools
import threading
from typing import Any, Callable

#: stands for ``prefect.cache_policies.NO_CACHE`` in :func:`task`'s options until the task is built
NO_CACHE = "NO_CACHE"

_lock = threading.Lock()


class DeferredTask:
    """A Prefect task built on first use (see the module). ``fn`` is the plain function."""

    def __init__(self, fn: Callable[..., Any], options: dict[str, Any]):
        self.fn = fn
        self._options = options
        self._task: Any = None
        functools.update_wrapper(self, fn)

    def prefect_task(self) -> Any:
        """The ``prefect.Task``, built once (importing Prefect, and with it the masking of recorded
        parameters, ``depthsync_flows.prefect_params``)."""
        if self._task is None:
            with _lock:
                if self._task is None:
                    from prefect import task as prefect_task
                    from prefect.cache_policies import NO_CACHE as no_cache

                    from depthsync_flows import prefect_params

                    prefect_params.install()
                    options = {k: (no_cache if v == NO_CACHE else v) for k, v in self._options.items()}
                    self._task = prefect_task(**options)(self.fn)
        return self._task

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.prefect_task()(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:  # only for what this object does not have itself
        if name.startswith("__") or name in ("_task", "_options", "fn"):
            raise AttributeError(name)
        return getattr(self.prefect_task(), name)

    def __repr__(self) -> str:
        return f"<deferred Prefect task {self._options.get('name') or self.fn.__name__!r}>"


def task(**options: Any) -> Callable[[Callable[..., Any]], DeferredTask]:
    """``@task(name=..., cache_policy=NO_CACHE, ...)`` as Prefect's, the task made on first use."""

    def wrap(fn: Callable[..., Any]) -> DeferredTask:
        return DeferredTask(fn, options)

    return wrap
