"""The upsample task: the stitched disparity at another resolution, ``upsampled/<key>/disparity``
float32 ``[T,H,W]``, by joint bilateral upsampling guided by the input's RGB read at that size.

key = stitch path + the input's decoded content + target size + the filter's parameters. The
input is read lazily and filtered :data:`UPSAMPLE_CHUNK` frames at a time into a pre-sized array
(the group's record set last), so memory is flat in the video's length.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from depthsync_flows.deferred import NO_CACHE, task
from depthsync_flows.settings import key
from depthsync_flows.tasks import cache
from depthsync_flows.tasks.runlog import log
from depthsync_flows.tasks.store import open_video, stitch_decoded_path
from depthsync_storage import layout

UPSAMPLE_VERSION = "2"  # 2: joint bilateral upsampling (1 was the colour guided filter)
#: frames per chunk of the upsample task, rounded down to whole chunks of the filter (at least one), so that
#: the filter sees the same batches as one call on all frames: the same values, bit for bit
UPSAMPLE_CHUNK = 16


def upsample_key(stitch_path: str, content: str, hw: tuple[int, int], params: dict[str, Any]) -> str:
    return key("upsample", UPSAMPLE_VERSION, stitch_path, content, list(hw), params)


@task(name="upsample", cache_policy=NO_CACHE)
def upsample(store_url: str, video_id: str, stitch_path: str, hw: tuple[int, int],
             params: dict[str, Any] | None = None) -> dict[str, Any]:
    """The stitched disparity upsampled to ``hw`` by joint bilateral upsampling with the input's
    RGB read at that size (``depthsync_tasks.outputs.upsample.upsample_joint_bilateral``; ``params``
    override ``JBU_DEFAULTS``), into ``upsampled/<key>``; cached under its key. The caller holds the
    video's lock (``depthsync_flows.export.writing``), so no run or prune of the video overlaps it."""
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.outputs import exports as X
    from depthsync_tasks.outputs.upsample import JBU_DEFAULTS, upsample_joint_bilateral

    p = {k: v for k, v in {**JBU_DEFAULTS, **(params or {})}.items() if k != "chunk"}
    v = open_video(store_url, video_id)
    fattrs = v.read_attrs(stitch_decoded_path(v, stitch_path, layout.FRAMES))
    ref = fattrs.get("ref") or {}
    k = upsample_key(stitch_path, str(ref.get("content")), hw, p)
    path = f"{layout.UPSAMPLED}/{k}"
    if cache.lookup(v, "upsample", path, k) is not None:
        return {"key": k, "path": path, "cached": True}
    t0 = time.perf_counter()
    src = fattrs.get("source") or v.attrs.get("source")
    vi = open_input(src, resolution=tuple(hw), stride=int(fattrs.get("stride") or 1),
                    max_frames=fattrs.get("max_frames"), lazy=True)
    dpath = f"{stitch_path}/disparity"
    n = v.shape(dpath)[0]
    c = int(JBU_DEFAULTS["chunk"])  # the filter's batches; whole ones per read keep its values bit for bit
    step = max(1, int(UPSAMPLE_CHUNK) // c) * c
    attrs = {"task": "upsample", "task_version": UPSAMPLE_VERSION, "stitched": stitch_path,
             "method": "joint bilateral upsampling guided by the input's RGB (Kopf et al. 2007), blended with "
                       "bilinear away from the prediction's depth edges (gate_tau; Chan et al. 2008)",
             "params": p, "resolution": list(hw), "source": src}
    v.create_group(path, cache_key=k, attrs=attrs)
    out = v.create_array(f"{path}/disparity", (n, int(hw[0]), int(hw[1])), np.float32, cache_key=k,
                         attrs={"units": "relative disparity (model space)", "space": "disparity"})
    done = 0
    for a, rgb in X.frame_chunks(vi.frames, n, step):
        done = a + len(rgb)
        out[a:done] = upsample_joint_bilateral(v.read(dpath, slice(a, done)), rgb, chunk=c, **p)
    if done != n:  # the input gave fewer frames than the stitched result has (the whole-video call's error)
        raise ValueError(f"rgb must be [T,H,W,3] with T={n} frames like values, got shape {(done, *hw, 3)}")
    v.finish(path, k, attrs=attrs)
    log().info("%s", f"upsample: {n} frames to {hw[0]}x{hw[1]} in {time.perf_counter() - t0:.1f}s")
    return {"key": k, "path": path, "cached": False}
