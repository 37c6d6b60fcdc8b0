"""Exports of a stored result: mp4, npz, png16, exr, ply, cameras, at the processing resolution or the
input's (joint bilateral upsampling guided by the RGB, cached in the store as its own task), relative or metric.

    export(store, formats=["mp4", "npz"], out="exports/", video=None, output_resolution="native")

Everything a request can get wrong (unknown format, unknown video, a store without a finished
result, an output folder that cannot be written, an input that is gone) is checked before the
first file is written and raises :class:`ExportError` with one line naming it. Files are written
under temporary names and renamed into place (``depthsync_tasks.outputs.exports``).

The stitched result exported is the one ``stitched`` names (a path or key), else the latest
completed one whose configuration equals ``config`` (when given), else the latest completed one.

The ``upsample`` task: ``upsampled/<key>/disparity`` float32 [T,H,W] at the target resolution,
key = stitch key + target size + the input's decoded content + the filter's parameters.

Memory is flat in the video's length: nothing reads a whole video. The upsample task reads the
input lazily and filters :data:`UPSAMPLE_CHUNK` frames at a time into a pre-sized array (the group's
record set last); every export pass reads :data:`EXPORT_CHUNK` frames of the (stored or upsampled)
disparity and of the RGB, converts and writes them (mp4 encoded as it goes, npz members written in
chunks, png16 / exr / ply one file per frame). What needs the whole video comes from passes before
the writing: the disparity's maximum (the relative conversion's floor), the largest depth (png16
scale) and exact order statistics of the depth (``exports.OrderStats``: the mp4's 2nd-98th
percentile range and the fused cloud's voxel from the median, the values ``np.percentile`` /
``np.median`` give on all frames). Metric fits read chunks too: ``--align-to-gt`` is the evaluate
task's streamed global fit (``evaluation.streaming.scan_global`` in chunks of ``EVAL_CHUNK``: the
in-memory least squares up to float rounding, rtol 1e-9); ``--anchors FILE`` reads the anchors'
frames; ``--anchors gt`` draws the pixels it drew before it streamed up to
:data:`ANCHOR_EXACT_PIXELS` valid ones, another uniform draw beyond (``exports.sample_valid``).
The files are the same whatever the chunk sizes (byte for byte; the mp4: the same frames encoded).
Left whole: the PnP pose chain of the ply and cameras exports without ground-truth poses tracks LK points over the
whole video at the processing resolution (``LucasKanadeTracker.track`` carries its live points from
frame to frame and cannot resume, so windows tracked apart would give other poses).

Why this module is long: it is the one place where a stored result becomes files, for five formats,
and the camera path, with the checks before anything is written, the upsample task and the metric conversions
they share.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from typing import Any

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from depthsync_flows.settings import key
from depthsync_storage import DepthStore, StoreError, VideoGroup, dumps, layout

FORMATS = ("mp4", "npz", "png16", "exr", "ply", "cameras")
UPSAMPLED = layout.UPSAMPLED
UPSAMPLE_VERSION = "2"  # 2: joint bilateral upsampling (1 was the colour guided filter)
#: frames per chunk of every pass of an export (memory flat in the video's length; any size gives the same files)
EXPORT_CHUNK = 16
#: frames per chunk of the upsample task, rounded down to whole chunks of the filter (at least one), so that
#: the filter sees the same batches as one call on all frames: the same values, bit for bit
UPSAMPLE_CHUNK = 16
#: ``--anchors gt``: anchors drawn from the ground truth, and the valid pixels up to which they are drawn
#: exactly as before the export streamed (a permutation of all of them: 4 bytes per valid pixel)
GT_ANCHORS = 20000
ANCHOR_EXACT_PIXELS = 1 << 23


class ExportError(ValueError):
    """A bad export request; the message is one line naming what was wrong."""


def _log(msg: str) -> None:
    from depthsync_flows.tasks import log

    log().info("%s", msg)


# ---------------------------------------------------------------------- finding the result
def _dp(v: VideoGroup, stitch_path: str, name: str) -> str:
    """Where decoded array ``name`` of the decode the stitched result was made from lives (its
    record's ``decode``; a result made before decodes were keyed names none: the top-level arrays)."""
    from depthsync_flows.tasks import decoded_path

    return decoded_path(v.read_attrs(stitch_path).get("decode") or None, name)


def find_stitched(v: VideoGroup, stitched: str | None = None, config: dict[str, Any] | None = None) -> str:
    """The path of the stitched result to export (see the module docstring)."""
    keys = v.children(layout.STITCHED)
    done = [(v.record(f"{layout.STITCHED}/{k}"), k) for k in keys]
    done = [(rec, k) for rec, k in done if rec is not None]
    if stitched:
        k = stitched.rstrip("/").rsplit("/", 1)[-1]
        if any(kk == k for _, kk in done):
            return f"{layout.STITCHED}/{k}"
        raise ExportError(f"video {v.video_id!r} in store {v.store_url!r} has no finished stitched result {k!r}")
    if config is not None:
        want = dumps(config)
        done = [(rec, k) for rec, k in done if rec.get("config_json") == want]
        if not done:
            raise ExportError(f"video {v.video_id!r} in store {v.store_url!r} has no finished result for "
                              f"preset {config.get('preset')!r} with these settings; run it first (depthsync run)")
    if not done:
        raise ExportError(f"video {v.video_id!r} in store {v.store_url!r} has no finished stitched result; "
                          "run it to the end first (depthsync run)")
    done.sort(key=lambda rk: str(rk[0].get("completed_at", "")))
    return f"{layout.STITCHED}/{done[-1][1]}"


def _check_out(out: str) -> None:
    try:
        os.makedirs(out, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".depthsync-write-check.", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ExportError(f"output folder {out!r} cannot be written ({exc.strerror or exc})") from None


check_out = _check_out  # the run command checks its --export-dir before the run


def parse_output_resolution(text: str | None) -> str | tuple[int, int]:
    """``native`` (the input's), ``processing`` (the store's) or ``HxW``."""
    import re

    if text is None or text == "native":
        return "native"
    if text == "processing":
        return "processing"
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if m and int(m.group(1)) >= 8 and int(m.group(2)) >= 8:
        return int(m.group(1)), int(m.group(2))
    raise ExportError(f"--output-resolution {text!r}: expected native, processing or HxW (e.g. 480x640)")


def read_anchors(path: str) -> np.ndarray:
    """An anchors file: one ``frame x y depth`` per line (pixels of the input at its own
    resolution, depth in metres; ``#`` comments, commas allowed) -> float64 ``[N,4]``."""
    try:
        with open(path) as f:
            rows = [ln.split("#", 1)[0].replace(",", " ").split() for ln in f]
        a = np.array([r for r in rows if r], dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise ExportError(f"--anchors {path!r}: cannot read ({' '.join(str(exc).split())}); expected lines "
                          "'frame x y depth_in_metres'") from None
    if a.ndim != 2 or a.shape[1] != 4 or len(a) < 2:
        raise ExportError(f"--anchors {path!r}: expected at least 2 lines of 'frame x y depth_in_metres'")
    return a


# ---------------------------------------------------------------------- the upsample task
def upsample_key(stitch_path: str, content: str, hw: tuple[int, int], params: dict[str, Any]) -> str:
    return key("upsample", UPSAMPLE_VERSION, stitch_path, content, list(hw), params)


@task(name="upsample", cache_policy=NO_CACHE)
def upsample(store_url: str, video_id: str, stitch_path: str, hw: tuple[int, int],
             params: dict[str, Any] | None = None) -> dict[str, Any]:
    """The stitched disparity upsampled to ``hw`` by joint bilateral upsampling with the input's
    RGB read at that size (``depthsync_tasks.outputs.upsample.upsample_joint_bilateral``; ``params``
    override ``JBU_DEFAULTS``), into ``upsampled/<key>``; cached under its key."""
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.outputs import exports as X
    from depthsync_tasks.outputs.upsample import JBU_DEFAULTS, upsample_joint_bilateral

    p = {k: v for k, v in {**JBU_DEFAULTS, **(params or {})}.items() if k != "chunk"}
    v = DepthStore.open(store_url).video(video_id)
    fattrs = v.read_attrs(_dp(v, stitch_path, layout.FRAMES))
    ref = fattrs.get("ref") or {}
    k = upsample_key(stitch_path, str(ref.get("content")), hw, p)
    path = f"{UPSAMPLED}/{k}"
    if v.is_complete(path, k):
        _log(f"cached: upsample {k}")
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
    _log(f"upsample: {n} frames to {hw[0]}x{hw[1]} in {time.perf_counter() - t0:.1f}s")
    return {"key": k, "path": path, "cached": False}


def upsample_to(store_url: str, video: str, stitched: str | None,
                output_resolution: str | tuple[int, int]) -> dict[str, Any]:
    """The stitched disparity upsampled into the store (the ``upsample`` task) without writing
    files (``depthsync run --output-resolution`` without ``--export``): the task's reference
    plus ``resolution``; at the processing resolution nothing is computed."""
    store, _ = _plan(store_url, video, ["npz"], ".")
    v = DepthStore.open(store.url).video(video)
    path = find_stitched(v, stitched)
    if v.node(f"{path}/disparity") is None:
        raise ExportError(f"video {video!r}: the stitched result holds no disparity to upsample")
    _, h, w = v.shape(f"{path}/disparity")
    if output_resolution == "processing":
        hw = (h, w)
    elif output_resolution == "native":
        hw = _native_hw(v, path)
    else:
        hw = tuple(output_resolution)
    if tuple(hw) == (h, w):
        return {"path": path, "cached": True, "resolution": [h, w]}
    return {**upsample.fn(v.store_url, v.video_id, path, tuple(hw)), "resolution": list(hw)}


# ---------------------------------------------------------------------- export
def _plan(store_url: str, video: str | None, formats: list[str], out: str) -> tuple[DepthStore, list[str]]:
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ExportError(f"format {', '.join(repr(b) for b in bad) or 'none given'}: expected one of {', '.join(FORMATS)}")
    try:
        store = DepthStore.open(store_url, mode="r")
    except StoreError as exc:
        raise ExportError(str(exc)) from None
    ids = store.video_ids()
    if video is not None and video not in ids:
        raise ExportError(f"store {store_url!r} has no video {video!r}; it has {', '.join(ids) or 'none'}")
    if not ids:
        raise ExportError(f"store {store_url!r} holds no video; run one first (depthsync run)")
    return store, [video] if video is not None else ids


def export(store_url: str, formats: list[str], out: str, video: str | None = None, *, stitched: str | None = None,
           config: dict[str, Any] | None = None, output_resolution: str | tuple[int, int] = "native",
           align_to_gt: bool = False, anchors: str | None = None, ply_every: int = 10) -> list[dict[str, Any]]:
    """Export every requested format of one video (or of each video in the store) into ``out``.
    Returns one record per video: files written, what the values are, the resolution; with every video
    asked for, one without a finished result is passed over (``{"video", "skipped": why, "files": {}}``)."""
    formats = list(dict.fromkeys(formats))
    store, ids = _plan(store_url, video, formats, out)
    if isinstance(output_resolution, str) and output_resolution not in ("native", "processing"):
        output_resolution = parse_output_resolution(output_resolution)
    jobs, skipped = [], []
    for vid in ids:  # everything checked before the first file is written
        v = DepthStore.open(store.url).video(vid)
        try:
            path = find_stitched(v, stitched, config)
        except ExportError as exc:  # a failed or unfinished run in a collection's store: passed over
            if video is not None or stitched is not None or config is not None:
                raise
            skipped.append({"video": vid, "skipped": str(exc), "files": {}})
            continue
        if align_to_gt and v.node(_dp(v, path, layout.GT_DEPTH)) is None:
            raise ExportError(f"--align-to-gt: video {vid!r} has no ground-truth depth in the store")
        if output_resolution == "native" or anchors not in (None, "gt"):
            src = (v.read_attrs(_dp(v, path, layout.FRAMES)).get("source") or v.attrs.get("source"))
            if "://" not in str(src) and not os.path.exists(str(src)):
                raise ExportError(f"video {vid!r}: its input {src!r} is gone; the input's resolution needs its frames "
                                  "(use --output-resolution processing)")
        jobs.append((v, path))
    if not jobs:
        why = "; ".join(r["skipped"] for r in skipped)
        raise ExportError(f"store {store_url!r}: no video has a finished stitched result ({why})")
    anchor_rows = read_anchors(anchors) if anchors not in (None, "gt") else None
    _check_out(out)
    return [_export_one(v, path, formats, out, output_resolution, align_to_gt, anchors, anchor_rows, ply_every)
            for v, path in jobs] + skipped


def _native_hw(v: VideoGroup, stitch_path: str) -> tuple[int, int]:
    from depthsync_tasks.inputs import open_input

    src = v.read_attrs(_dp(v, stitch_path, layout.FRAMES)).get("source") or v.attrs.get("source")
    return tuple(open_input(src, max_frames=1).frames.shape[1:3])


class _Video:
    """The video being exported, read :data:`EXPORT_CHUNK` frames at a time: the disparity at the
    output resolution (``disp_path``: stored or upsampled), the depth and disparity the files hold
    (``convert``, set once the conversion is known) and the RGB (``rgb``: lazy frames or an array)."""

    def __init__(self, v: VideoGroup, disp_path: str, T: int, rgb, src: Any):
        self.v, self.disp_path, self.T, self.rgb, self.src = v, disp_path, T, rgb, src
        self.convert = None

    def disparity(self, a: int, b: int) -> np.ndarray:
        return np.asarray(self.v.read(self.disp_path, slice(a, b)), np.float32)

    def chunks(self, rgb: bool = False):
        """``(start, depth [t,H,W] float32, disparity [t,H,W] float32, rgb uint8 [t,H,W,3] or None)``."""
        from depthsync_tasks.outputs import exports as X

        n = int(EXPORT_CHUNK)
        walk = X.frame_chunks(self.rgb, self.T, n) if rgb else ((a, None) for a in range(0, self.T, n))
        end = 0
        for a, frames in walk:
            end = a + (len(frames) if frames is not None else min(n, self.T - a))
            depth, disparity = self.convert(self.disparity(a, end))
            yield a, depth, disparity, frames
        if end != self.T:
            raise ExportError(f"video {self.v.video_id!r}: its input {self.src!r} gave {end} frames, expected "
                              f"{self.T} like the stitched result")

    def depth(self):
        return (d for _, d, _, _ in self.chunks())


def _ranges(T: int, n: int):
    return ((a, min(T, a + n)) for a in range(0, T, n))


def _file_anchors(v: VideoGroup, disp_path: str, T: int, h: int, w: int, nh: int, nw: int,
                  a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An anchors file's rows in frames ``[0:T]``: the processing-resolution disparity at their
    pixels (scaled from the input's ``nh x nw``) and their depth, reading only their frames."""
    a = a[(a[:, 0] >= 0) & (a[:, 0] < T)]
    xs = np.clip(np.round((a[:, 1] + 0.5) * w / nw - 0.5), 0, w - 1).astype(int)
    ys = np.clip(np.round((a[:, 2] + 0.5) * h / nh - 0.5), 0, h - 1).astype(int)
    fr = a[:, 0].astype(int)
    x = np.empty(len(a), np.float32)
    for s, e in _ranges(T, EXPORT_CHUNK):
        sel = np.flatnonzero((fr >= s) & (fr < e))
        if sel.size:
            x[sel] = v.read(disp_path, slice(s, e))[fr[sel] - s, ys[sel], xs[sel]]
    return x, a[:, 3]


def _export_one(v: VideoGroup, stitch_path: str, formats, out, output_resolution, align_to_gt, anchors, anchor_rows,
                ply_every) -> dict[str, Any]:
    from depthsync_tasks.geometry.camera import scale_intrinsics
    from depthsync_tasks.inputs.lazy import LazyFrames
    from depthsync_tasks.outputs import exports as X

    t0 = time.perf_counter()
    srec = v.read_attrs(stitch_path)
    disp_p_path = f"{stitch_path}/disparity"  # [T,h,w] processing resolution
    T, h, w = v.shape(disp_p_path)
    read_disp, gt_path = (lambda a, b: v.read(disp_p_path, slice(a, b))), _dp(v, stitch_path, layout.GT_DEPTH)
    fpath = _dp(v, stitch_path, layout.FRAMES)
    K_p = v.read(_dp(v, stitch_path, layout.INTRINSICS))
    fattrs = v.read_attrs(fpath)
    fps = float((fattrs.get("ref") or {}).get("fps") or 0.0) or 30.0
    src = fattrs.get("source") or v.attrs.get("source")
    if output_resolution == "processing":
        hw = (h, w)
    elif output_resolution == "native":
        hw = _native_hw(v, stitch_path)
    else:
        hw = tuple(output_resolution)
    if hw == (h, w):
        rgb = LazyFrames(T, (h, w, 3), np.uint8, lambda a, b: v.read(fpath, slice(a, b)))
        video, resampling = _Video(v, disp_p_path, T, rgb, src), "none (processing resolution)"
    else:
        from depthsync_tasks.inputs import open_input

        ref = upsample.fn(v.store_url, v.video_id, stitch_path, hw)
        rgb = open_input(src, resolution=tuple(hw), stride=int(fattrs.get("stride") or 1),
                         max_frames=fattrs.get("max_frames"), lazy=True).frames
        video = _Video(v, f"{ref['path']}/disparity", T, rgb, src)
        resampling = f"joint bilateral upsampling ({ref['path']}) from {h}x{w}"
    K = scale_intrinsics(K_p, (h, w), hw)
    conv = srec.get("conversion") or {}
    shift, min_disp = float(conv.get("shift", 0.0)), float(conv.get("min_disparity", 0.01))
    # relative, or metric from a scale and shift in disparity space
    fit = None
    if align_to_gt:
        from depthsync_flows.tasks.evaluate import EVAL_CHUNK
        from depthsync_tasks.evaluation.streaming import scan_global

        st = scan_global(read_disp, lambda a, b: v.read(gt_path, slice(a, b)), T, "disparity", EVAL_CHUNK)
        if st.error is not None:
            raise st.error
        fit = {"scale": st.scale, "shift": st.shift, "max_depth": st.max_depth}
        meaning = "metric (aligned to the ground truth: evaluation only, not available for a new video)"
    elif anchors is not None:
        if anchors == "gt":
            x, z = X.sample_valid(lambda a, b: v.read(gt_path, slice(a, b)), read_disp, T, GT_ANCHORS,
                                  ANCHOR_EXACT_PIXELS, EXPORT_CHUNK)
            what = "the input's depth/ (sparse metric anchors)"
        else:
            x, z = _file_anchors(v, disp_p_path, T, h, w, *_native_hw(v, stitch_path), anchor_rows)
            what = f"anchors file {anchors}"
        try:
            r = X.fit_anchors(x, z)
        except ValueError as exc:
            raise ExportError(f"--anchors: {exc}") from None
        fit = {"scale": r["scale"], "shift": r["shift"], "max_depth": float(np.max(z)) * 2.0, **r}
        meaning = f"metric (scale and shift fitted robustly to {r['inliers']} of {r['anchors']} anchors from {what})"
    if fit is not None:
        video.convert = X.metric_depth(fit)
        metric, unit = True, "m"
        conversion = {"formula": "depth = 1 / clip(scale * disparity + shift, 1/max_depth)", **fit}
    else:
        dmax = None  # the maximum over all frames, NaN once any chunk has one (as disparity.max())
        for a, b in _ranges(T, EXPORT_CHUNK):
            m = float(np.max(video.disparity(a, b)))
            dmax = m if dmax is None or m != m or m > dmax else dmax
        video.convert = X.relative_depth(float("nan") if dmax is None else dmax, shift, min_disp)
        metric, unit = False, "rel."
        meaning = "relative (affine-invariant: depth up to an unknown scale, from disparity up to scale and shift)"
        conversion = {"formula": "depth = 1 / max(disparity + shift, min_disparity * max(disparity))", "shift": shift,
                      "min_disparity": min_disp}
    meta = {"values": "metric" if metric else "relative", "meaning": meaning,
            "units": "metres" if metric else "relative depth (1 / disparity units)", "conversion": conversion,
            "video": v.video_id, "store": v.store_url, "stitched": stitch_path, "resolution": list(hw),
            "resampling": resampling, "fps": fps, "depth": "z-depth along the camera's forward axis",
            "preset": json.loads(srec.get("config_json", "{}")).get("preset")}
    # what needs the whole video: the largest depth (png16), its order statistics (mp4 range, ply voxel)
    stats, top = X.OrderStats(), None
    if {"mp4", "ply", "png16"} & set(formats):
        for d in video.depth():
            m = float(np.max(np.where(np.isfinite(d), d, 0.0))) if d.size else 0.0
            top = m if top is None else max(top, m)
            stats.add(d)
        if stats.want(percentiles=(2.0, 98.0) if "mp4" in formats else (), median="ply" in formats):
            for d in video.depth():
                stats.refine(d)
    files: dict[str, str] = {}
    base = os.path.join(out, v.video_id)
    cams: list[tuple[np.ndarray, str]] = []  # the camera path, computed once for ply and cameras

    def camera_path() -> tuple[np.ndarray, str]:
        if not cams:
            cams.append(_poses(v, stitch_path, video, metric, T))
        return cams[0]

    for fmt in formats:
        t = time.perf_counter()
        if fmt == "mp4":
            from depthsync_tasks.outputs.visualize import VideoWriter

            vmin, vmax = stats.robust_range()
            meta_mp4 = {**meta, **X.colour_info(vmin, vmax)}
            dst = f"{base}_depth.mp4"
            with X.atomic_file(dst) as tmp, VideoWriter(tmp, fps=fps) as mp4:
                for _, d, _, frames in video.chunks(rgb=True):
                    mp4.write(X.depth_colour_frames(d, frames, vmin, vmax, unit))
            with X.atomic_file(f"{base}_depth.mp4.json") as tmp:
                tmp.write_text(json.dumps(meta_mp4, indent=2, sort_keys=True, default=str) + "\n")
        elif fmt == "npz":
            dst = str(X.write_npz_frames(f"{base}_depth.npz", (T, *hw), video.depth(),
                                         (p for _, _, p, _ in video.chunks()), K, fps, meta))
        elif fmt == "png16":
            dst = str(X.write_png16_frames(f"{base}_png16", video.depth(), X.png16_scale_for_max(top or 0.0, metric),
                                           {**meta, "quantity": "depth"}))
        elif fmt == "exr":
            dst = str(X.write_exr_frames(f"{base}_exr", video.depth(), {**meta, "quantity": "depth"}))
        elif fmt == "cameras":
            from depthsync_tasks.outputs.cameras import write_cameras

            poses, pose_src = camera_path()
            dst = f"{base}_cameras"
            units = "metres" if metric else "the exported depth's relative units"
            with X.atomic_folder(dst) as tmp:
                write_cameras(tmp, poses, K, hw, fps, {**meta, "poses": pose_src, "translation_units": units})
        else:
            voxel = float(stats.median()) * 0.01 if stats.n else 0.0
            dst = _write_ply(base, video, K, meta, ply_every, T, voxel, *camera_path())
        files[fmt] = dst
        _log(f"export: {fmt} -> {dst} in {time.perf_counter() - t:.1f}s")
    return {"video": v.video_id, "files": files, "values": meta["values"], "meaning": meaning,
            "resolution": list(hw), "stitched": stitch_path, "seconds": round(time.perf_counter() - t0, 2)}


def _pnp_poses(v: VideoGroup, stitch_path: str, depth_p: np.ndarray) -> np.ndarray:
    """Camera-to-world poses from the exported depth (processing resolution) and LK tracks on the
    stored frames: PnP-RANSAC per adjacent pair, chained (as the evaluation does)."""
    import torch

    from depthsync_tasks.geometry import chain_relative_poses, relative_poses_pnp
    from depthsync_tasks.tracking import LucasKanadeTracker

    T = depth_p.shape[0]
    frames = v.read(_dp(v, stitch_path, layout.FRAMES), slice(0, T))
    rgb = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
    tracks = LucasKanadeTracker().track(rgb)
    rel, ok = relative_poses_pnp(depth_p, tracks, v.read(_dp(v, stitch_path, layout.INTRINSICS)), 2.0, 100, 8)
    rel = np.asarray(rel)
    rel[~np.asarray(ok, bool)] = np.eye(4)
    return np.asarray(chain_relative_poses(rel))


def _poses(v: VideoGroup, stitch_path: str, video: _Video, metric: bool, T: int) -> tuple[np.ndarray, str]:
    """The camera path of an export (camera-to-world [T,4,4]) and where it comes from: the input's
    ground-truth poses when the depth is metric and the input has them, else a PnP chain on the
    exported depth, so that the path's scale is the depth's."""
    have_gt = v.node(_dp(v, stitch_path, layout.GT_POSES)) is not None
    if have_gt and metric:
        return v.read(_dp(v, stitch_path, layout.GT_POSES), slice(0, T)), "ground-truth poses"
    # poses at the depth's own scale: PnP on the processing-resolution depth (whole: see the module docstring)
    import cv2

    h, w = v.shape(_dp(v, stitch_path, layout.FRAMES))[1:3]
    depth_p = np.empty((T, h, w), np.float32)
    for a, d, _, _ in video.chunks():
        depth_p[a:a + len(d)] = [cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in d]
    poses = _pnp_poses(v, stitch_path, depth_p)
    return poses, ("PnP-RANSAC chain on LK tracks and the exported depth"
                   + (" (ground-truth poses are metric; this depth is relative)" if have_gt else ""))


def _write_ply(base, video: _Video, K, meta, every, T, voxel, poses, pose_src) -> str:
    """Per-frame clouds and the fused one (every ``every``-th frame, voxel ``voxel``), frame by frame."""
    from depthsync_tasks.outputs import exports as X

    folder = f"{base}_ply"
    comments = [f"depthsync {meta['video']}: {meta['values']} depth, units {meta['units']}",
                "camera axes x right, y down, z forward"]
    step = max(1, int(every))
    with X.atomic_folder(folder) as tmp:
        cloud = X.FusedCloud(voxel)
        for a, depth, _, rgb in video.chunks(rgb=True):
            for i in range(len(depth)):
                p, c = X.frame_points(depth[i], rgb[i], K)
                X.write_ply(tmp / f"{a + i:06d}.ply", p, c, comments + [f"frame {a + i}, camera coordinates"])
                if (a + i) % step == 0:
                    cloud.add(depth[i], rgb[i], K, poses[a + i])
        pts, cols = cloud.result()
        X.write_ply(tmp / "fused.ply", pts, cols,
                    comments + [f"world coordinates, every {every}th frame, voxel {voxel:.4g}, poses: {pose_src}"])
        np.savetxt(tmp / "poses.txt", np.asarray(poses).reshape(T, 16), fmt="%.9g",
                   header=f"camera-to-world, row-major 4x4 per line; {pose_src}")
        np.savetxt(tmp / "intrinsics.txt", K.reshape(1, 9), fmt="%.9g", header="3x3 row-major, pixels")
    return folder
