"""Thin Prefect tasks: read from the store, call one pure function, write to the store, return a
small reference (a dict of keys and sizes).

The Zarr completion record is the cache (Prefect's own cache policy includes the run id and is
switched off here): each task computes its cache key (``depthsync_flows.settings``), and when the
store already holds a complete result under that key it logs ``cached: <task> <key>`` and
returns at once. Every task can be called without Prefect as ``task.fn(...)``.

Modules: ``_common`` (logging, provenance, probe mode), ``decode``, ``normals``, ``tracks``,
``windows`` (window and stitch), ``evaluate``; every name is re-exported here
(``from depthsync_flows import tasks; tasks.denoise``).
"""
from depthsync_flows.tasks._common import (
    NORMALS_BATCH,
    NotCached,
    log,
    open_video,
    probe,
    provenance,
    rgb_float,
)
from depthsync_flows.tasks.decode import decode_frames, decode_key
from depthsync_flows.tasks.evaluate import evaluate, evaluate_key, flatten_metrics, video_metrics
from depthsync_flows.tasks.normals import estimate_normals, normals_key
from depthsync_flows.tasks.tracks import track_window, tracks_key
from depthsync_flows.tasks.windows import denoise, stitch, stitch_key, uses_geometry, window_key, windows_key

__all__ = [
    "NORMALS_BATCH", "NotCached", "decode_frames", "decode_key", "denoise", "estimate_normals", "evaluate",
    "evaluate_key", "flatten_metrics", "log", "normals_key", "open_video", "probe", "provenance", "rgb_float",
    "stitch", "stitch_key", "track_window", "tracks_key", "uses_geometry", "video_metrics", "window_key",
    "windows_key",
]
