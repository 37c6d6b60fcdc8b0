"""Thin Prefect tasks: read from the store, call one pure function, write to the store, return a
small reference (a dict of keys and sizes).

The Zarr completion record is the cache (Prefect's own cache policy includes the run id and is
switched off here): each task computes its cache key (``depthsync_flows.settings``), and when the
store already holds a complete result under that key it logs ``cached: <task> <key>`` and
returns at once. Every task can be called without Prefect as ``task.fn(...)``.

Modules: one per task, ``decode``, ``cameras``, ``normals``, ``tracks``, ``windows`` (window and stitch),
``evaluate``, ``upsampling`` (the exports' upsample task); and what they share: ``cache``
(answering from the store, probe mode), ``store`` (the video's group, decoded paths, provenance)
and ``runlog`` (the logger). Every name is re-exported here (``from depthsync_flows import tasks;
tasks.denoise``). The tasks are ``depthsync_flows.deferred`` tasks: importing them imports neither Prefect
nor torch, so a process that answers finished videos from the store starts in a fraction of the time.
"""
import sys

from depthsync_flows.tasks.cache import NotCached, probe  # noqa: F401  (re-exported)
from depthsync_flows.tasks.cameras import cameras_key, cameras_summary, default_cameras, estimate_cameras  # noqa: F401
from depthsync_flows.tasks.decode import decode_frames, decode_key, decode_request_key  # noqa: F401
from depthsync_flows.tasks.evaluate import evaluate, evaluate_key, flatten_metrics, video_metrics  # noqa: F401
from depthsync_flows.tasks.normals import NORMALS_BATCH, estimate_normals, normals_key  # noqa: F401
from depthsync_flows.tasks.runlog import log  # noqa: F401
from depthsync_flows.tasks.store import decoded_path, made_from, open_video, provenance, rgb_float  # noqa: F401
from depthsync_flows.tasks.tracks import track_window, tracks_key  # noqa: F401
from depthsync_flows.tasks.upsampling import upsample, upsample_key  # noqa: F401
from depthsync_flows.tasks.windows import (  # noqa: F401
    anchor_poses_missing,
    denoise,
    stitch,
    stitch_key,
    uses_cameras,
    uses_geometry,
    window_key,
    windows_key,
)

#: every task and key function imported above
__all__ = sorted(n for n, v in dict(globals()).items() if not n.startswith("_") and not isinstance(v, type(sys)))
