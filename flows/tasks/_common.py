"""What every task shares: the logger, opening the video group, the RGB conversion, provenance
attributes, and the probe mode (answer only from the store).
"""
from __future__ import annotations

import contextlib
import contextvars
import logging
from typing import Any

import numpy as np
import torch
from prefect.exceptions import MissingContextError
from prefect.logging import get_run_logger

from depthsync_flows.settings import TASK_VERSIONS, RunSettings
from depthsync_storage import DepthStore, VideoGroup, dumps, layout
from depthsync_tasks import __version__ as TASKS_VERSION

_fallback_log = logging.getLogger("depthsync.flows")


#: normal maps are estimated this many frames at a time (bounded memory on long videos)
NORMALS_BATCH = 32


def log() -> logging.Logger | logging.LoggerAdapter:
    """Prefect's run logger inside a run, the ``depthsync.flows`` logger outside (``task.fn()``)."""
    try:
        return get_run_logger()
    except MissingContextError:
        return _fallback_log


def open_video(store_url: str, video_id: str) -> VideoGroup:
    return DepthStore.open(store_url).video(video_id)


def rgb_float(frames: np.ndarray) -> torch.Tensor:
    """uint8 ``[T,H,W,3]`` (storage) -> float32 ``[T,3,H,W]`` in ``[0,1]``."""
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)


def provenance(task_name: str, settings: RunSettings, uses: tuple[str, ...], config_hash: str | None) -> dict[str, Any]:
    """Attributes recorded beside every result: task, plugins (name, version, package, options)
    and the effective configuration with the hash of the part the task reads."""
    plugins = {}
    for kind in uses:
        spec = settings.spec(kind)
        plugins[kind] = {**spec.identity(), "package": spec.package()}
    out: dict[str, Any] = {"task": task_name, "task_version": TASK_VERSIONS[task_name], "plugins": plugins,
                           "depthsync_version": TASKS_VERSION}
    if config_hash is not None:
        out["config_hash"] = config_hash
        out["config_json"] = dumps(settings.config)
        out["run_settings"] = {"resolution": settings.resolution, "stride": settings.stride,
                               "max_frames": settings.max_frames}
    return out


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
        yield lines
    finally:
        _PROBE.reset(token)


def _cached(name: str, cache_key: str, what: str = "") -> None:
    line = f"cached: {name} {cache_key}{f' ({what})' if what else ''}"
    probing = _PROBE.get()
    if probing is not None:
        probing.append(line)
    else:
        log().info("%s", line)


def _miss(name: str, cache_key: str) -> None:
    if _PROBE.get() is not None:
        raise NotCached(name, cache_key)


def decoded_path(frames_ref: dict[str, Any] | str | None, name: str) -> str:
    """Where array ``name`` (``layout.FRAMES``, ``INTRINSICS``, ``GT_DEPTH``, ``GT_POSES``) of one
    decode lives: ``decoded/<decode key>/<name>``. ``frames_ref`` is the decode task's answer (its
    ``path``) or that path itself; a reference without a path (a store written before decodes were
    keyed) names the video's top-level arrays."""
    base = frames_ref.get("path") if isinstance(frames_ref, dict) else frames_ref
    return f"{base}/{name}" if base else name


def made_from(frames_ref: dict[str, Any]) -> dict[str, str]:
    """The ``requires`` of a result computed from the decode ``frames_ref``: its frames' record, so
    that the result is answered from the store only while that decode is there."""
    if not frames_ref.get("path"):
        return {}
    return {decoded_path(frames_ref, layout.FRAMES): frames_ref["key"]}
