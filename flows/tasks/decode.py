"""The decode task: the input at processing resolution into ``decoded/<key>/`` (``frames``,
``intrinsics``, ``gt/depth``, ``gt/poses``), streamed in chunks so that no input is ever whole in
memory.

A decode is keyed by what determines it: the input on disk (``settings.fingerprint``), the
processing resolution ``H x W``, the stride and the frame cap. Decodes at two resolutions sit side
by side; switching the model, tracker or preset at one resolution finds the same decode. What a
run asks for (the resolution request, which the model's default resolution and multiple resolve)
is mapped to its decode by a record under ``decode_requests/<request key>``, so that a run whose
request was seen before finds its decode without building the model.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from depthsync_flows import components
from depthsync_flows.deferred import NO_CACHE, task
from depthsync_flows.resolution import resolve_resolution
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, fingerprint, key
from depthsync_flows.tasks import cache, incremental
from depthsync_flows.tasks.runlog import log
from depthsync_flows.tasks.store import decoded_path, open_video
from depthsync_storage import VideoGroup, layout

#: frames decoded, resized and written at a time (bounded memory whatever the input's length)
DECODE_CHUNK = 32


def decode_request_key(settings: RunSettings, source: str, source_fingerprint: str | None = None) -> str:
    """The key of what a run asks for: the input, the resolution request, the model (whose
    default resolution and multiple resolve the request), stride and frame cap
    (``source_fingerprint``: ``fingerprint(source)`` when the caller has it already)."""
    fp = fingerprint(source) if source_fingerprint is None else source_fingerprint
    return key("decode-request", TASK_VERSIONS["decode"], fp, settings.resolution,
               settings.spec("model").identity(), settings.stride, settings.max_frames)


def decode_key(source_fingerprint: str, hw: tuple[int, int], stride: int, max_frames: int | None) -> str:
    """The key of one decode: the input on disk, the processing ``(H, W)``, stride and frame cap."""
    return key("decode", TASK_VERSIONS["decode"], source_fingerprint, [int(hw[0]), int(hw[1])], stride, max_frames)


def _request_path(request_key: str) -> str:
    return f"{layout.DECODE_REQUESTS}/{request_key}"


def _complete_decode(v: VideoGroup, dkey: str) -> dict[str, Any] | None:
    """The decode task's answer for decode ``dkey`` when it is complete in the store, else None."""
    path = f"{layout.DECODED}/{dkey}"
    rec = v.record(decoded_path(path, layout.FRAMES))
    if rec is None or rec.get("cache_key") != dkey or "ref" not in rec:
        return None
    for name in (layout.FRAMES, layout.INTRINSICS, layout.GT_DEPTH, layout.GT_POSES, layout.TIMESTAMPS):
        # every decoded array's data against its record's checksums, as cache.lookup checks the other tasks'
        problems = v.verify(f"{path}/{name}") if v.record(f"{path}/{name}") is not None else None
        if problems:
            log().warning("recomputing: decode %s: the record at %r fails verification: %s", dkey,
                          f"{path}/{name}", problems[0])
            return None
    return {**rec["ref"], "key": dkey, "path": path}


@task(name="decode", cache_policy=NO_CACHE)
def decode_frames(settings: dict[str, Any], source: str, video_id: str) -> dict[str, Any]:
    """Decode the input at processing resolution into ``decoded/<key>/`` (see the module).

    Processing resolution: the settings' ``[H, W]`` or ``[None, W]`` (keeping the aspect ratio),
    else the model's ``default_resolution`` (at its height with the input's aspect ratio for an input
    wider than it, ``resolution.resolve_resolution``), rounded to the model's ``resolution_multiple``.
    Returns the decode's reference (``key``, ``path``, ``content``, ``frames``, ``height``,
    ``width``, ``has_gt``, ...) that every later task reads its inputs through.
    """
    s = RunSettings.from_dict(settings)
    v = open_video(s.store, video_id)
    fp = fingerprint(source)  # one walk over the input's files, for both keys
    rk = decode_request_key(s, source, fp)
    req = v.record(_request_path(rk))
    if req is not None and req.get("cache_key") == rk:
        ref = _complete_decode(v, str(req.get("decode")))
        if ref is not None:
            cache.hit("decode", ref["key"], video_id)
            return {**ref, "cached": True}
    cache.miss("decode", rk)
    t0 = time.perf_counter()
    hw = _resolve(s, source)
    dk = decode_key(fp, hw, s.stride, s.max_frames)
    ref = _complete_decode(v, dk)
    cached = ref is not None
    if cached:  # another request (model, tracker, preset) made this decode already
        cache.hit("decode", dk, video_id)
    else:
        ref = _decode(v, s, source, dk, hw)
        log().info("decode: %s, %d frames at %dx%d (%s) in %.2fs", video_id, ref["frames"], ref["height"],
                   ref["width"], ref["kind"], time.perf_counter() - t0)
    frames_path = decoded_path(ref, layout.FRAMES)
    v.write_group(_request_path(rk), {}, cache_key=rk, attrs={"decode": dk, "source": source},
                  requires={frames_path: dk})
    return {**ref, "cached": cached}


def _resolve(s: RunSettings, source: str) -> tuple[int, int]:
    from depthsync_tasks.inputs import open_input

    model = components.load(s.spec("model"))
    model_default, multiple = tuple(model.default_resolution), int(model.resolution_multiple)
    native = None
    if s.resolution is None or s.resolution[0] is None:  # the default follows a wide input's aspect ratio
        native = tuple(int(v) for v in open_input(source, max_frames=1).frames.shape[1:3])
    return resolve_resolution(s.resolution, native, model_default, multiple)


def _decode(v: VideoGroup, s: RunSettings, source: str, dk: str, hw: tuple[int, int]) -> dict[str, Any]:
    """Stream the input into ``decoded/<dk>/``, ``DECODE_CHUNK`` frames at a time, into pre-sized
    per-frame-chunked arrays; the frames' record (set last) stands for the whole decode."""
    from depthsync_tasks.geometry import default_intrinsics
    from depthsync_tasks.inputs import open_input

    base = f"{layout.DECODED}/{dk}"
    vi = open_input(source, resolution=hw, stride=s.stride, max_frames=s.max_frames, lazy=True)
    T, H, W = (int(x) for x in vi.frames.shape[:3])
    input_hash = vi.content_hash()  # reads the files once, a block at a time
    if vi.intrinsics is not None:
        K, k_source = np.asarray(vi.intrinsics, np.float64), "input"
    else:
        K = np.asarray(default_intrinsics(H, W), np.float64)
        k_source = "default: f = (w + h) / 2, principal point (w/2, h/2)"
    v.write_array(decoded_path(base, layout.INTRINSICS), K, cache_key=dk, attrs={"intrinsics_source": k_source})
    frames = v.create_array(decoded_path(base, layout.FRAMES), (T, H, W, 3), np.uint8, cache_key=dk,
                            attrs={"task": "decode", "task_version": TASK_VERSIONS["decode"]})
    has_gt = vi.gt_depth is not None
    gt = None
    if has_gt:
        gt = v.create_array(decoded_path(base, layout.GT_DEPTH), (T, H, W), np.float32, cache_key=dk,
                            attrs={"units": "metres", "space": "depth", "invariance": "metric",
                                   "invalid": "0 (no measurement; every valid depth is > 0)"})
    n = 0
    digest_parts = []  # one digest per decoded frame: what the incremental keys are made of (tasks.incremental)
    for a, chunk in vi.frames.chunks(DECODE_CHUNK):
        if a + len(chunk) > T:  # a video holding more frames than its packets said (grow)
            frames.resize((a + len(chunk), H, W, 3))
        frames[a:a + len(chunk)] = chunk
        digest_parts.append(incremental.digests(np.asarray(chunk, np.uint8)))
        if gt is not None:
            gt[a:a + len(chunk)] = np.asarray(vi.gt_depth[a:a + len(chunk)], np.float32)
        n = a + len(chunk)
    if n != T:  # a video that decoded to fewer frames than its container holds packets
        frames.resize((n, H, W, 3))
        T = n
    requires = [decoded_path(base, layout.INTRINSICS)]
    if gt is not None:
        v.finish(decoded_path(base, layout.GT_DEPTH), dk)
        requires.append(decoded_path(base, layout.GT_DEPTH))
    if vi.gt_poses is not None:
        v.write_array(decoded_path(base, layout.GT_POSES), np.asarray(vi.gt_poses, np.float64)[:T], cache_key=dk)
        requires.append(decoded_path(base, layout.GT_POSES))
    frame_digests = np.concatenate(digest_parts)[:T] if digest_parts else np.zeros((0, incremental.DIGEST_BYTES),
                                                                                   np.uint8)
    v.write_array(decoded_path(base, incremental.FRAME_DIGESTS), frame_digests, cache_key=dk,
                  attrs={"what": "sha256 (first 16 bytes) of each decoded frame's pixels"})
    requires.append(decoded_path(base, incremental.FRAME_DIGESTS))
    if vi.gt_poses is not None:
        v.write_array(decoded_path(base, incremental.POSE_DIGESTS),
                      incremental.digests(np.asarray(vi.gt_poses, np.float64)[:T]), cache_key=dk,
                      attrs={"what": "sha256 (first 16 bytes) of each frame's camera pose (float64)"})
        requires.append(decoded_path(base, incremental.POSE_DIGESTS))
    times = input_times(vi, T)
    if times is not None:  # the input's own clock, for every export with a time axis
        v.write_array(decoded_path(base, layout.TIMESTAMPS), times, cache_key=dk,
                      attrs={"units": "seconds", "from": f"the {vi.kind} input's own timestamps"})
        requires.append(decoded_path(base, layout.TIMESTAMPS))
    # what every later key is made of: the decoded content, not the file's fingerprint
    content = key(input_hash, T, H, W, s.stride, s.max_frames)
    ref = {"key": dk, "path": base, "content": content, "input_hash": input_hash, "frames": T, "height": H,
           "width": W, "has_gt": has_gt, "has_gt_poses": vi.gt_poses is not None, "kind": vi.kind,
           "fps": float(vi.fps or 0.0), "has_timestamps": times is not None,
           "static": incremental.static_key(H, W, K)}
    attrs = {"source": source, "input_kind": vi.kind, "input_hash": input_hash, "stride": s.stride,
             "max_frames": s.max_frames, "resolution_request": s.resolution, "ref": ref}
    v.finish(decoded_path(base, layout.FRAMES), dk, attrs=attrs, requires=requires)
    return ref


def input_times(vi: Any, T: int) -> np.ndarray | None:
    """The input's timestamps of its ``T`` decoded frames (float64 seconds, increasing), or None when
    it has none or they do not fit (fewer than ``T``, not finite, not increasing)."""
    if vi.timestamps is None:
        return None
    t = np.asarray(vi.timestamps, np.float64).reshape(-1)[:T]
    if len(t) != T or not np.isfinite(t).all() or (T > 1 and not (np.diff(t) > 0).all()):
        return None
    return t
