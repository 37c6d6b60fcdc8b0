"""The normals task: surface normals of every frame with the configured estimator.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from depthsync_flows import components, validate
from depthsync_flows.deferred import NO_CACHE, task
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, key
from depthsync_flows.tasks import cache, incremental
from depthsync_flows.tasks.runlog import log
from depthsync_flows.tasks.store import decoded_path, made_from, open_video, provenance, rgb_float
from depthsync_storage import layout

#: normal maps are estimated this many frames at a time (bounded memory on long videos)
NORMALS_BATCH = 32


# ---------------------------------------------------------------------- normals
def normals_key(settings: RunSettings, frames_ref: dict[str, Any]) -> str:
    return key("normals", TASK_VERSIONS["normals"], frames_ref["content"], settings.spec("normals").identity())


@task(name="normals", cache_policy=NO_CACHE)
def estimate_normals(settings: dict[str, Any], video_id: str, frames_ref: dict[str, Any]) -> dict[str, Any]:
    """Surface normals of every frame with the configured estimator into ``normals/<key>``."""
    s = RunSettings.from_dict(settings)
    v = open_video(s.store, video_id)
    k = normals_key(s, frames_ref)
    path = f"{layout.NORMALS}/{k}"
    rec = cache.lookup(v, "normals", path, k, s.normals["name"])
    if rec is not None:
        return {"key": k, "path": path, "available": bool(rec.get("available")), "cached": True}
    t0 = time.perf_counter()
    est = components.load(s.spec("normals"))
    T, H, W = frames_ref["frames"], frames_ref["height"], frames_ref["width"]
    attrs = provenance("normals", s, ("normals",), None)
    frames_path = decoded_path(frames_ref, layout.FRAMES)
    arr = None
    reuse, first = None, 0
    if incremental.is_incremental(frames_ref):  # a decode with frame digests: an earlier one's first frames
        ident = key(s.spec("normals").identity())
        attrs["incremental"] = {"identity": ident, "static": frames_ref["static"], "decode": frames_ref["path"]}
        reuse = incremental.normals_reuse(v, frames_ref, ident, NORMALS_BATCH)
    if reuse is not None:
        first = min(reuse[1], T)
        attrs["reused"] = {"from": reuse[0], "frames": first}
        arr = v.create_array(path, (T, 3, H, W), np.float32, cache_key=k, attrs={**attrs, "available": True})
        incremental.copy_frames(v, reuse[0], arr, first, NORMALS_BATCH)
    for start in range(first, T, NORMALS_BATCH):
        end = min(T, start + NORMALS_BATCH)
        n = validate.call(s.spec("normals"), video_id, est.estimate, rgb_float(v.read(frames_path, slice(start, end))))
        if n is None:
            if arr is not None:
                raise RuntimeError(f"normal estimator {s.normals['name']!r} returned None after returning normals")
            v.write_group(path, {}, cache_key=k, attrs={**attrs, "available": False}, requires=made_from(frames_ref))
            log().info("normals: %s gives none (normal loss off)", s.normals["name"])
            return {"key": k, "path": path, "available": False, "cached": False}
        n = validate.normals(s.spec("normals"), video_id, n, (end - start, H, W))  # [t,3,H,W] float32, checked
        if arr is None:
            arr = v.create_array(path, (T, 3, H, W), np.float32, cache_key=k, attrs={**attrs, "available": True})
        arr[start:end] = n
    v.finish(path, k, requires=made_from(frames_ref))
    log().info("normals: %s in %.2fs%s", s.normals["name"], time.perf_counter() - t0,
               f" ({first} frames from {reuse[0]})" if reuse is not None else "")
    return {"key": k, "path": path, "available": True, "cached": False}
