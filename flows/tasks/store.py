"""Where a task reads and writes: the video's group, the arrays of the decode a result is made
from, what a result requires to stay valid, the provenance attributes recorded beside it, and the
stored frames as a model's input.
"""
from __future__ import annotations

from typing import Any

from typing import TYPE_CHECKING

import numpy as np

from depthsync_flows.settings import TASK_VERSIONS, RunSettings
from depthsync_storage import DepthStore, VideoGroup, dumps, layout

if TYPE_CHECKING:  # torch is imported where frames become a tensor, not to answer from the store
    import torch
from depthsync_storage.redact import redact_options
from depthsync_tasks import __version__ as TASKS_VERSION


def open_video(store_url: str, video_id: str) -> VideoGroup:
    return DepthStore.open(store_url).video(video_id)


def rgb_float(frames: np.ndarray) -> torch.Tensor:
    """uint8 ``[T,H,W,3]`` (storage) -> float32 ``[T,3,H,W]`` in ``[0,1]``."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)


def provenance(task_name: str, settings: RunSettings, uses: tuple[str, ...], config_hash: str | None) -> dict[str, Any]:
    """Attributes recorded beside every result: task, plugins (name, version, package, options)
    and the effective configuration with the hash of the part the task reads."""
    plugins = {}
    for kind in uses:
        spec = settings.spec(kind)
        ident = spec.identity()  # recorded beside the result: credentials in its options masked
        plugins[kind] = {**ident, "options": redact_options(ident.get("options") or {}), "package": spec.package()}
    out: dict[str, Any] = {"task": task_name, "task_version": TASK_VERSIONS[task_name], "plugins": plugins,
                           "depthsync_version": TASKS_VERSION}
    if config_hash is not None:
        out["config_hash"] = config_hash
        out["config_json"] = dumps(settings.config)
        out["run_settings"] = {"resolution": settings.resolution, "stride": settings.stride,
                               "max_frames": settings.max_frames}
    return out


def decoded_path(frames_ref: dict[str, Any] | str | None, name: str) -> str:
    """Where array ``name`` (``layout.FRAMES``, ``INTRINSICS``, ``GT_DEPTH``, ``GT_POSES``) of one
    decode lives: ``decoded/<decode key>/<name>``. ``frames_ref`` is the decode task's answer (its
    ``path``) or that path itself; a reference without a path (a store written before decodes were
    keyed) names the video's top-level arrays."""
    base = frames_ref.get("path") if isinstance(frames_ref, dict) else frames_ref
    return f"{base}/{name}" if base else name


def stitch_decoded_path(v: VideoGroup, stitch_path: str, name: str) -> str:
    """Where decoded array ``name`` of the decode the stitched result at ``stitch_path`` was made
    from lives (its record's ``decode``; a result made before decodes were keyed names none: the
    top-level arrays)."""
    return decoded_path(v.read_attrs(stitch_path).get("decode") or None, name)


def made_from(frames_ref: dict[str, Any]) -> dict[str, str]:
    """The ``requires`` of a result computed from the decode ``frames_ref``: its frames' record, so
    that the result is answered from the store only while that decode is there."""
    if not frames_ref.get("path"):
        return {}
    return {decoded_path(frames_ref, layout.FRAMES): frames_ref["key"]}
