"""Is a task's result in the store already? The completion record is the cache: a result is
answered from the store when the record at its path was written under the task's cache key.

:func:`lookup` is the check every task starts with (a hit logs ``cached: <task> <key>``); it reads
the node's chunks back against the checksums its record carries, and a record whose data fails them
(a chunk deleted, damaged or rewritten) is a miss, said in one line (``recomputing: <task> <key>: the
record at '<path>' fails verification: ...``), so the task computes the node again. The probe mode
(:func:`probe`) makes the tasks answer only from the store, a miss raising :class:`NotCached` instead
of computing; it reads in a read snapshot (``depthsync_storage.snapshot``), so a node that several
tasks' lookups ask for is read from the store, and its checksums checked, once.
"""
from __future__ import annotations

import contextlib
import contextvars
from typing import Any

from depthsync_flows.tasks.runlog import log
from depthsync_storage import VideoGroup
from depthsync_storage.snapshot import read_snapshot

#: set by :func:`probe`: the cache hits seen so far (the tasks then compute nothing)
_PROBE: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar("depthsync_probe", default=None)


class NotCached(Exception):
    """Raised in :func:`probe` mode by the first task whose result is not in the store."""

    def __init__(self, task_name: str, cache_key: str):
        super().__init__(f"{task_name} {cache_key} is not in the store")
        self.task_name, self.cache_key = task_name, cache_key


@contextlib.contextmanager
def probe():
    """Within this context tasks only answer from the store: a task whose result is not there
    raises :class:`NotCached` instead of computing. Yields the list of "cached: ..." lines."""
    lines: list[str] = []
    token = _PROBE.set(lines)
    try:
        with read_snapshot():  # nothing is written: each node, record and checksum pass is read once
            yield lines
    finally:
        _PROBE.reset(token)


def hit(name: str, cache_key: str, what: str = "") -> None:
    """Say that task ``name`` answered ``cache_key`` from the store: the line
    ``cached: <name> <key> (<what>)`` in the run's log, or in the probe's list in probe mode."""
    line = f"cached: {name} {cache_key}{f' ({what})' if what else ''}"
    probing = _PROBE.get()
    if probing is not None:
        probing.append(line)
    else:
        log().info("%s", line)


def miss(name: str, cache_key: str) -> None:
    """Task ``name`` is about to compute ``cache_key``: in probe mode, raise :class:`NotCached`."""
    if _PROBE.get() is not None:
        raise NotCached(name, cache_key)


def lookup(v: VideoGroup, name: str, path: str, cache_key: str, what: str = "") -> dict[str, Any] | None:
    """The completion record of ``path`` when it was written under ``cache_key`` and its data bears out
    its checksums (a :func:`hit` of task ``name``), else None (a :func:`miss`: the task computes; in
    probe mode it raises)."""
    rec = v.record(path)
    if rec is not None and rec.get("cache_key") == cache_key:
        problems = v.verify(path)  # None: a record from before checksums, trusted as before
        if not problems:
            hit(name, cache_key, what)
            return rec
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        log().warning("recomputing: %s %s: the record at %r fails verification: %s%s", name, cache_key, path,
                      problems[0], more)
    miss(name, cache_key)
    return None
