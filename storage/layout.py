"""The names, dimensions, units and chunking of a depthsync store.

One Zarr 3 group per video; inside it (``<key>`` is the cache key of the task that wrote the node,
so results of different settings sit side by side)::

    <video>/                      attrs: name, source, kind, layout_version
        decoded/<key>/            one decode: the input at one processing resolution, stride, cap
            frames                uint8 [T,H,W,3]   (frame, y, x, channel)  processing resolution
            intrinsics            float64 [3,3]     (row, col)              pixels, at processing resolution
            gt/depth              float32 [T,H,W]   metres (z-depth), when the input has it
            gt/poses              float64 [T,4,4]   camera-to-world, when the input has it
            timestamps            float64 [T]       seconds, the input's own times (TUM rgb.txt, a video's
                                                    presentation times, the generic format's timestamps.txt),
                                                    when it has them (decodes made before hold none)
            frame_digests         uint8 [T,16]      sha256 prefix of each decoded frame (pose_digests: of each
                                                    pose), what incremental keys are made of (decodes made
                                                    before hold none)
        decode_requests/<key>     a record: which decode a run's request (resolution request, model,
                                  stride, cap) resolved to
        normals/<key>             float32 [T,3,H,W] unit, camera axes x right, y down, z forward
                                  (a group with ``available: false`` when the estimator gives none)
        tracks/<key>/w000/points  float32 [N,T,2]   pixel (x, y), one group per window
        tracks/<key>/w000/visible bool    [N,T]
        windows/<key>/w000/latents float32 [T,C,h,w]
        windows/<key>/w000/values float32 [T,H,W]   model space (disparity or depth), timing in attrs
        stitched/<key>/disparity  float32 [T,H,W]   (or ``depth`` when the model predicts depth)
        stitched/<key>/depth      float32 [T,H,W]   converted explicitly, conversion in attrs
        upsampled/<key>/disparity float32 [T,H,W]   at the output resolution (guided upsampling)
        metrics/<key>             group, the metrics in attrs

A run with a camera estimator other than ``input`` also writes ``cameras/<key>`` (its group name is the flows'
``depthsync_flows.tasks.cameras.CAMERAS``); the estimator's own files lie outside the store, in
``<store>.cameras/<video>/<key>/``.

Every result computed from a decode records it (``requires``: ``decoded/<key>/frames`` -> key), so
it is answered from the store only while that decode is there. Stores written before decodes were
keyed hold one decode as top-level ``frames``, ``intrinsics``, ``gt/*``; it is left in place and
no longer read (a run decodes again under ``decoded/``; every later result is keyed by the decoded
content, so it is still found).

Every array is chunked per frame (the frame axis is chunked by 1, the others whole), compressed
with zstd, and has ``dimension_names`` so that ``xarray.open_zarr(store, group=...,
consolidated=False)`` names its axes. Metadata is never consolidated (it would go stale while
tasks write).

Completion records: a node is complete when its attributes hold ``complete: true`` and the
``cache_key`` its reader expects, and the store's metadata bears out what the record names (an
array's ``shape``; a group's ``arrays`` name -> shape, each carrying the record's ``writer``; the
results in ``requires``). Writers create the node with ``complete: false``, write all the data,
and set the record last (one atomic rewrite of ``zarr.json``); readers treat anything without a
matching record as absent and overwrite it. The record also carries ``checksums``: for each array
its shape, dtype, number of chunks and a CRC-32 per chunk of the values written; the tasks' cache
checks read a cached node back against them and recompute one that fails (records from before
checksums are trusted). On a local folder the node's files reach the disk before the record (one syncfs of
the filesystem, or an fsync of each file: ``depthsync_storage.flush``), the record before the folders above it.

Writers of one video hold its lock (``<store>.locks/<video>.lock``: a private lock file, never
followed through a link; on S3 a lease object whose fencing token every record written under it
carries as ``fence``; see ``depthsync_storage.lock`` and ``depthsync_storage.lease``).
"""
from __future__ import annotations

import hashlib
import re

#: version of this layout, stored in every video group
LAYOUT_VERSION = "1"

DECODED = "decoded"
DECODE_REQUESTS = "decode_requests"
FRAMES = "frames"
INTRINSICS = "intrinsics"
GT_DEPTH = "gt/depth"
GT_POSES = "gt/poses"
TIMESTAMPS = "timestamps"
NORMALS = "normals"
TRACKS = "tracks"
WINDOWS = "windows"
STITCHED = "stitched"
METRICS = "metrics"
UPSAMPLED = "upsampled"

#: dimension names by array name (the last path component)
DIMS: dict[str, tuple[str, ...]] = {
    "frames": ("frame", "y", "x", "channel"),
    "intrinsics": ("row", "col"),
    "depth": ("frame", "y", "x"),
    "disparity": ("frame", "y", "x"),
    "poses": ("frame", "row4", "col4"),
    "normals": ("frame", "axis", "y", "x"),
    "points": ("track", "frame", "xy"),
    "visible": ("track", "frame"),
    "latents": ("frame", "latent_channel", "latent_y", "latent_x"),
    "values": ("frame", "y", "x"),
    "timestamps": ("frame",),
    "frame_digests": ("frame", "digest_byte"),  # the decode's per-frame sha256 prefixes (flows tasks.incremental)
    "pose_digests": ("frame", "digest_byte"),
}

#: units by array name
UNITS: dict[str, str] = {
    "frames": "8-bit sRGB",
    "intrinsics": "pixels",
    "poses": "metres (camera-to-world)",
    "normals": "unit vector, camera axes x right, y down, z forward",
    "points": "pixels (x, y)",
    "visible": "boolean",
    "latents": "model latent units",
    "timestamps": "seconds (the input's clock)",
}

#: arrays whose axis 0 is not the frame axis, and which axis is the frame axis
FRAME_AXIS: dict[str, int | None] = {"intrinsics": None, "points": 1, "visible": 1}

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def window_name(index: int) -> str:
    """``w000``, ``w001``, ...: the group name of window ``index``."""
    if index < 0:
        raise ValueError(f"window index must be >= 0, got {index}")
    return f"w{index:03d}"


def sanitise_name(name: str, max_len: int = 64) -> str:
    """A group name made from an input name: letters, digits, ``.``, ``_`` and ``-`` only.

    ``"My Video (1).mp4"`` -> ``"My_Video_1"``; a name with nothing usable gives ``"video"``.
    """
    base = name.rstrip("/\\").replace("\\", "/").rsplit("/", 1)[-1]
    for ext in (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".gif"):
        if base.lower().endswith(ext):
            base = base[: -len(ext)]
            break
    safe = _SAFE.sub("_", base).strip("._-")
    return (safe or "video")[:max_len]


def disambiguate(name: str, source: str) -> str:
    """``name`` with a short hash of ``source`` appended: the id of a second input with the same name."""
    return f"{name}-{hashlib.sha1(source.encode()).hexdigest()[:6]}"


def decode_key(record: dict) -> str | None:
    """The key of the decode a result's record is made from (the ``decoded/<key>/frames`` its
    ``requires`` names), None when it names none (a result from before decodes were keyed)."""
    for path in record.get("requires") or {}:
        if path.startswith(f"{DECODED}/"):
            return path.split("/")[1]
    return None


def chunks_for(array_name: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    """Per-frame chunks: the frame axis in chunks of 1, every other axis whole."""
    axis = FRAME_AXIS.get(array_name, 0)
    if axis is None or len(shape) == 0:
        return tuple(max(1, s) for s in shape)
    return tuple(1 if i == axis else max(1, s) for i, s in enumerate(shape))


def legacy_arrays(path: str, record: dict) -> list[str] | None:
    """The arrays a group result written before records listed their arrays (layout 1, depthsync
    0.1 before the concurrency change) must hold, from its place in the layout; None for a path
    this layout does not know (such a record is then treated as absent). Lets stores made before
    that change keep answering from the store, with the same check on read as new records."""
    parts = path.split("/")
    if parts[0] in (TRACKS,) and len(parts) == 3:
        return ["points", "visible"]
    if parts[0] == WINDOWS and len(parts) == 3:
        return ["latents", "values"]
    if parts[0] == STITCHED and len(parts) == 2:
        return ["depth"] + (["disparity"] if record.get("space") == "disparity" else [])
    if parts[0] in (METRICS, NORMALS) and len(parts) == 2:
        return []
    return None

