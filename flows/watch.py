"""The limits on a plugin's calls (``DEPTHSYNC_PLUGIN_TIMEOUT``) and constructors
(``DEPTHSYNC_PLUGIN_BUILD_TIMEOUT``), and running one thing in a watched thread under one. Below both
``depthsync_flows.components`` (which builds plugins through :func:`within`) and
``depthsync_flows.validate`` (which runs their calls), so neither imports the other."""
from __future__ import annotations

import contextlib
import contextvars
import math
import os
import sys
import threading
from typing import Any, Callable

#: environment variable: the longest one plugin call may take, in seconds (unset or 0: no limit)
TIMEOUT_ENV = "DEPTHSYNC_PLUGIN_TIMEOUT"


#: environment variable: the longest building one plugin's component (its constructor) may take, in seconds
#: (unset or 0: no limit). Apart from the calls' limit: loading a base model's weights can take minutes
#: where none of its windows may.
BUILD_TIMEOUT_ENV = "DEPTHSYNC_PLUGIN_BUILD_TIMEOUT"


def _seconds(env: str, what: str) -> float | None:
    raw = os.environ.get(env, "").strip()
    if raw.lower() in ("", "0", "off", "none"):
        return None
    try:
        limit = float(raw)
    except ValueError:
        limit = math.nan
    if not (math.isfinite(limit) and limit >= 0):
        raise ValueError(f"{env}={raw!r}: expected the longest {what} may take, in seconds "
                         f"(a number; 0 or unset: no limit)")
    return limit or None


def plugin_timeout() -> float | None:
    """The plugin-call limit in seconds from :data:`TIMEOUT_ENV`; None for no limit; ValueError for a
    value that is not a number >= 0."""
    return _seconds(TIMEOUT_ENV, "a plugin call")


def build_timeout() -> float | None:
    """The limit on building a plugin's component, from :data:`BUILD_TIMEOUT_ENV`, as :func:`plugin_timeout`."""
    return _seconds(BUILD_TIMEOUT_ENV, "building a plugin")


def thread_state() -> Callable[[], contextlib.AbstractContextManager]:
    """What the task's thread has set that a new thread does not inherit: torch's grad and inference
    modes and its current CUDA device. Returns a context manager factory that sets them there."""
    torch = sys.modules.get("torch")
    if torch is None:
        return contextlib.nullcontext
    grad, inference = torch.is_grad_enabled(), torch.is_inference_mode_enabled()
    device = torch.cuda.current_device() if torch.cuda.is_initialized() else None

    @contextlib.contextmanager
    def entered():
        if device is not None:
            torch.cuda.set_device(device)
        with torch.inference_mode(inference), torch.set_grad_enabled(grad):
            yield

    return entered



def within(limit: float, fn: Callable[[], Any], name: str) -> tuple[bool, dict[str, Any]]:
    """``fn()`` in a daemon thread called ``name``, with this thread's context and torch modes, waited for
    ``limit`` seconds: ``(finished, box)``, the box holding ``value`` or ``error``. When not finished, the
    call is abandoned (Python cannot stop a thread): it runs on until the process exits."""
    context, state, box = contextvars.copy_context(), thread_state(), {}

    def work() -> None:
        try:
            with state():
                box["value"] = context.run(fn)
        except BaseException as exc:  # handed to the waiting thread
            box["error"] = exc

    worker = threading.Thread(target=work, name=name, daemon=True)
    worker.start()
    worker.join(limit)
    return not worker.is_alive(), box
