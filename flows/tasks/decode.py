"""The decode task: the input at processing resolution into ``frames``, ``intrinsics`` and ``gt/*``.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from depthsync_flows import components
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, fingerprint, key, resolve_resolution
from depthsync_flows.tasks._common import _cached, _miss, log, open_video
from depthsync_storage import layout


# ---------------------------------------------------------------------- decode
def decode_key(settings: RunSettings, source: str) -> str:
    # the model's identity stands for its default resolution and resolution multiple, so that a
    # cached decode does not need to build the model
    return key("decode", TASK_VERSIONS["decode"], fingerprint(source), settings.resolution,
               settings.spec("model").identity(), settings.stride, settings.max_frames)


@task(name="decode", cache_policy=NO_CACHE)
def decode_frames(settings: dict[str, Any], source: str, video_id: str) -> dict[str, Any]:
    """Decode the input at processing resolution into ``frames``, ``intrinsics`` and ``gt/*``.

    Processing resolution: the settings' ``[H, W]`` or ``[None, W]`` (keeping the aspect ratio),
    else the model's ``default_resolution``, rounded to the model's ``resolution_multiple``.
    """
    from depthsync_tasks.geometry import default_intrinsics
    from depthsync_tasks.inputs import open_input

    s = RunSettings.from_dict(settings)
    v = open_video(s.store, video_id)
    k = decode_key(s, source)
    rec = v.record(layout.FRAMES)
    if rec is not None and rec.get("cache_key") == k:
        _cached("decode", k, video_id)
        return {**rec["ref"], "cached": True}
    _miss("decode", k)
    t0 = time.perf_counter()
    model = components.load(s.spec("model"))
    model_default, multiple = tuple(model.default_resolution), int(model.resolution_multiple)
    native = None
    if s.resolution is not None and s.resolution[0] is None:
        probe = open_input(source, max_frames=1)
        native = tuple(probe.frames.shape[1:3])
    hw = resolve_resolution(s.resolution, native or model_default, model_default, multiple)
    vi = open_input(source, resolution=hw, stride=s.stride, max_frames=s.max_frames)
    frames = np.asarray(vi.frames, dtype=np.uint8)  # [T,H,W,3]
    T, H, W = frames.shape[:3]
    input_hash = vi.content_hash()
    if vi.intrinsics is not None:
        K = np.asarray(vi.intrinsics, np.float64)
        k_source = "input"
    else:
        K = np.asarray(default_intrinsics(H, W), np.float64)
        k_source = "default: f = (w + h) / 2, principal point (w/2, h/2)"
    v.write_array(layout.INTRINSICS, K, cache_key=k, attrs={"intrinsics_source": k_source})
    has_gt = vi.gt_depth is not None
    if has_gt:
        v.write_array(layout.GT_DEPTH, np.asarray(vi.gt_depth, np.float32), cache_key=k,
                      attrs={"units": "metres", "space": "depth", "invariance": "metric"})
    if vi.gt_poses is not None:
        v.write_array(layout.GT_POSES, np.asarray(vi.gt_poses, np.float64), cache_key=k)
    # what every later key is made of: the decoded content, not the file's fingerprint
    content = key(input_hash, T, H, W, s.stride, s.max_frames)
    ref = {"key": k, "content": content, "input_hash": input_hash, "frames": T, "height": H, "width": W, "has_gt": has_gt,
           "has_gt_poses": vi.gt_poses is not None, "kind": vi.kind, "fps": float(vi.fps or 0.0)}
    attrs = {"source": source, "input_kind": vi.kind, "input_hash": input_hash, "stride": s.stride,
             "max_frames": s.max_frames, "resolution_request": s.resolution, "ref": ref,
             "task": "decode", "task_version": TASK_VERSIONS["decode"]}
    arr = v.create_array(layout.FRAMES, frames.shape, np.uint8, cache_key=k, attrs=attrs)
    arr[...] = frames
    # the frames' record stands for the whole decode: complete only while its other arrays are
    v.finish(layout.FRAMES, k, requires=[layout.INTRINSICS] + ([layout.GT_DEPTH] if has_gt else [])
             + ([layout.GT_POSES] if vi.gt_poses is not None else []))
    log().info("decode: %s, %d frames at %dx%d (%s) in %.2fs", video_id, T, H, W, vi.kind, time.perf_counter() - t0)
    return {**ref, "cached": False}
