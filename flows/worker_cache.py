"""What a worker process keeps between the videos it runs, and how often it loaded a model.

Components (base models, trackers, normal estimators) are built once per process by
:func:`depthsync_flows.components.load` and reused by every later task in that process; on a
long-lived Dask worker that means once per worker for the whole collection. This module counts
it: :func:`running` wraps one video and reports how many base models were built while it ran
(0 once the worker has loaded the model for an earlier video) together with the process's
running totals, and :func:`current` answers, from any thread, which video the process is on
(``Client.run(current)`` asks every worker of a cluster).
"""
from __future__ import annotations

import contextlib
import os
import socket
import threading
from typing import Any, Iterator

from depthsync_flows import components

_LOCK = threading.Lock()
_STATE: dict[str, Any] = {"videos": 0, "model_loads": 0, "current": []}


def _model_keys() -> set[tuple[str, str, str]]:
    """The keys of the base models this process has built and keeps (``components.load``)."""
    return components.built("model")


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except Exception:  # not on a Dask worker
        return ""


def identity() -> dict[str, Any]:
    """Host, pid and (on a Dask worker) the worker's address."""
    return {"host": socket.gethostname(), "pid": os.getpid(), "address": _worker_address()}


def current() -> dict[str, Any]:
    """The process's identity, the videos it is running now and its totals so far."""
    with _LOCK:
        return {**identity(), "running": list(_STATE["current"]), "videos": _STATE["videos"],
                "model_loads": _STATE["model_loads"]}


@contextlib.contextmanager
def running(video_id: str) -> Iterator[dict[str, Any]]:
    """Around one video: yields a dict that is filled, on exit, with ``model_loads`` (base models
    built during this video), ``process_model_loads`` and ``process_videos`` (this process's
    totals, this video included) and the process's identity."""
    info: dict[str, Any] = identity()
    before = _model_keys()
    with _LOCK:
        _STATE["current"].append(video_id)
    try:
        yield info
    finally:
        loads = len(_model_keys() - before)
        with _LOCK:
            _STATE["current"].remove(video_id)
            _STATE["videos"] += 1
            _STATE["model_loads"] += loads
            info.update({"model_loads": loads, "process_model_loads": _STATE["model_loads"],
                         "process_videos": _STATE["videos"]})


def loads_per_worker(rows: list[dict[str, Any]]) -> dict[str, dict[str, int]]:
    """From a collection's rows: per worker (address, else host:pid) the videos it finished and
    the base models it loaded."""
    out: dict[str, dict[str, int]] = {}
    for r in rows:
        w = r.get("worker") or {}
        if "model_loads" not in w:
            continue
        name = w.get("address") or f"{w.get('host')}:{w.get('pid')}"
        e = out.setdefault(name, {"videos": 0, "model_loads": 0})
        e["videos"] += 1
        e["model_loads"] += int(w["model_loads"])
    return out
