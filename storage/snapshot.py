"""A read snapshot: within ``with read_snapshot():`` what a store's reads find (nodes, completion records,
checksum passes, opened stores) is remembered, so a reader that asks for the same node again (a task's
lookup, then the lookups of the tasks that require it) reads it from the store once.

For readers that write nothing, such as the probe that answers a finished video from the store
(``depthsync_flows.tasks.probe``). A write inside the snapshot forgets everything remembered (every write
of a :class:`~depthsync_storage.video.VideoGroup` checks its lease first, and that check clears it), and a
writer's own re-reads (``_same_writer``) always go to the store.
"""
from __future__ import annotations

import copy
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any, Callable, Iterator

_SNAPSHOT: ContextVar[dict[tuple[Any, ...], Any] | None] = ContextVar("depthsync_read_snapshot", default=None)

#: what ``remembered`` stores for a read that found nothing
_ABSENT = object()


@contextmanager
def read_snapshot() -> Iterator[None]:
    """Remember the store's reads until the block ends (nested: the outer snapshot goes on)."""
    if _SNAPSHOT.get() is not None:
        yield
        return
    token = _SNAPSHOT.set({})
    try:
        yield
    finally:
        _SNAPSHOT.reset(token)


def active() -> bool:
    return _SNAPSHOT.get() is not None


def remembered(key: tuple[Any, ...], read: Callable[[], Any], copied: bool = False) -> Any:
    """``read()``, or what it returned for ``key`` earlier in the snapshot (no snapshot: ``read()``).

    ``copied``: the value is a mutable record a caller may change: each caller gets its own deep copy."""
    memo = _SNAPSHOT.get()
    if memo is None:
        return read()
    found = memo.get(key, _ABSENT)
    if found is _ABSENT:
        found = read()
        memo[key] = found
    return copy.deepcopy(found) if copied else found


def forget() -> None:
    """Drop everything the snapshot remembers (a write is about to change the store)."""
    memo = _SNAPSHOT.get()
    if memo is not None:
        memo.clear()
