"""What values an export's files hold: the stored (or upsampled) disparity read
:data:`EXPORT_CHUNK` frames at a time with the RGB (:class:`ExportVideo`), and its conversion to
depth (:func:`depth_values`), relative or metric.

Relative: ``depth = 1 / max(disparity + shift, min_disparity * max(disparity))`` with the maximum
over all frames (a pass before the writing). Metric, from a scale and shift in disparity space:
``--align-to-gt`` is the evaluate task's streamed global fit (``evaluation.streaming.scan_global``
in chunks of ``EVAL_CHUNK``: the in-memory least squares up to float rounding, rtol 1e-9);
``--anchors poses`` inverts the ``known-cameras`` anchoring's map (``metric_units``: depth in the
cameras' units, metric when they are in metres, no fit); ``--anchors FILE`` reads the anchors'
frames; ``--anchors gt`` draws the pixels it drew before it streamed up to :data:`ANCHOR_EXACT_PIXELS`
valid ones, another uniform draw beyond (``exports.sample_valid``). The values are the same whatever the chunk size.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from depthsync_flows.export_request import ExportError, native_hw
from depthsync_flows.tasks.store import stitch_decoded_path
from depthsync_storage import VideoGroup, layout

#: frames per chunk of every pass of an export (memory flat in the video's length; any size gives the same files)
EXPORT_CHUNK = 16
#: ``--anchors gt``: anchors drawn from the ground truth, and the valid pixels up to which they are drawn
#: exactly as before the export streamed (a permutation of all of them: 4 bytes per valid pixel)
GT_ANCHORS = 20000
ANCHOR_EXACT_PIXELS = 1 << 23


#: bytes of memory per output pixel of one frame of a chunk: the disparity read, the depth and the
#: disparity converted, the clamp mask and the RGB, float32 each, with headroom for a format's buffer
EXPORT_BYTES_PER_PIXEL = 32
#: bytes on disk per output pixel of one frame, uncompressed, for the formats that hold every pixel
#: (mp4, ply and cameras are far smaller or sampled and are not counted)
EXPORT_DISK_BYTES_PER_PIXEL = {"npz": 4, "exr": 4, "png16": 2}


def check_export_size(video_id: str, T: int, hw: tuple[int, int], processing: tuple[int, int],
                      formats: list[str], out: str) -> None:
    """Refuse, before any allocation, an export whose chunk of :data:`EXPORT_CHUNK` frames at the
    output ``hw`` (and the processing size it is upsampled from) would not fit in the memory
    available, or whose files would not fit on the disk under ``out``: the shapes come from the
    store, so a small crafted store can state a huge video. One line naming the video and the sizes."""
    import os
    import shutil

    from depthsync_flows.resolution import available_memory

    H, W = (int(v) for v in hw)
    h, w = (int(v) for v in processing)
    chunk = min(int(T), EXPORT_CHUNK)
    need = chunk * (H * W + h * w) * EXPORT_BYTES_PER_PIXEL
    have = available_memory()
    if need > have:
        raise ExportError(f"video {video_id!r}: {T} frames of {H}x{W} would need about {need / 2**30:.1f} GiB "
                          f"of memory per chunk of {chunk} frames, and {have / 2**30:.1f} GiB is available; "
                          "expected a smaller --output-resolution (or a store that is not damaged)")
    disk = int(T) * H * W * sum(EXPORT_DISK_BYTES_PER_PIXEL.get(f, 0) for f in formats)
    if disk:
        where = os.path.abspath(out)
        while not os.path.exists(where) and os.path.dirname(where) != where:
            where = os.path.dirname(where)
        free = shutil.disk_usage(where).free
        if disk > free:
            raise ExportError(f"video {video_id!r}: {T} frames of {H}x{W} as {', '.join(formats)} would take up to "
                              f"{disk / 2**30:.1f} GiB on disk, and {free / 2**30:.1f} GiB is free under {where}; "
                              "expected fewer frames, formats or a smaller --output-resolution")


class ExportVideo:
    """The video being exported, read :data:`EXPORT_CHUNK` frames at a time: the disparity at the
    output resolution (``disp_path``: stored or upsampled), the depth and disparity the files hold
    (``convert``, set once the conversion is known) and the RGB (``rgb``: lazy frames or an array).
    ``stitch_path``: the stitched result exported; ``T``: its frames."""

    def __init__(self, v: VideoGroup, stitch_path: str, disp_path: str, T: int, rgb, src: Any):
        self.v, self.stitch_path, self.disp_path, self.T, self.rgb, self.src = v, stitch_path, disp_path, T, rgb, src
        self.convert: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
        self.far: float | None = None  # the conversion's clamp (DepthValues.far), set with convert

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


def frame_ranges(T: int, n: int):
    """``(a, b)`` for frames ``[0:T]`` in pieces of ``n``."""
    return ((a, min(T, a + n)) for a in range(0, T, n))


def file_anchors(v: VideoGroup, disp_path: str, T: int, h: int, w: int, nh: int, nw: int,
                 a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An anchors file's rows in frames ``[0:T]``: the processing-resolution disparity at their
    pixels (scaled from the input's ``nh x nw``) and their depth, reading only their frames."""
    a = a[(a[:, 0] >= 0) & (a[:, 0] < T)]
    xs = np.clip(np.round((a[:, 1] + 0.5) * w / nw - 0.5), 0, w - 1).astype(int)
    ys = np.clip(np.round((a[:, 2] + 0.5) * h / nh - 0.5), 0, h - 1).astype(int)
    fr = a[:, 0].astype(int)
    x = np.empty(len(a), np.float32)
    for s, e in frame_ranges(T, EXPORT_CHUNK):
        sel = np.flatnonzero((fr >= s) & (fr < e))
        if sel.size:
            x[sel] = v.read(disp_path, slice(s, e))[fr[sel] - s, ys[sel], xs[sel]]
    return x, a[:, 3]


@dataclass
class DepthValues:
    """What the files hold: ``convert`` (disparity chunk -> ``(depth, disparity)``), whether it is
    ``metric``, the colour bar's ``unit``, the one-line ``meaning`` and the ``conversion`` record."""

    convert: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    metric: bool
    unit: str
    meaning: str
    conversion: dict[str, Any]
    #: the depth the conversion clamps to (relative: ``1 / (min_disparity * max(disparity))``, where the
    #: disparity is near zero or below the floor; metric: ``max_depth``), None when unknown
    far: float | None = None


def clamped(depth: np.ndarray, far: float | None) -> np.ndarray:
    """The pixels of ``depth`` at the conversion's clamp ``far`` (within float32 rounding): no
    measurement of their own, 30-100x the median depth away; clouds leave them out and the mp4's
    colour range ignores them."""
    if far is None or not np.isfinite(far) or far <= 0:
        return np.zeros(np.shape(depth), bool)
    return np.asarray(depth) >= np.float32(far) * np.float32(1 - 1e-6)


def without_clamped(depth: np.ndarray, far: float | None) -> np.ndarray:
    """``depth`` with the clamped pixels (:func:`clamped`) set to NaN (invalid)."""
    m = clamped(depth, far)
    return np.where(m, np.float32(np.nan), depth).astype(np.float32) if m.any() else depth


def pose_values(video: ExportVideo, srec: dict[str, Any], min_disp: float) -> DepthValues:
    """``--anchors poses``: the stitched disparity in its cameras' units (``metric_units``: the inverse of
    the ``known-cameras`` anchoring's map), metric when the cameras are in metres; the far clamp is the
    relative conversion's (``1 / (min_disparity * max disparity)``, the maximum over all frames)."""
    from depthsync_flows.metric_units import pose_far, pose_metric
    from depthsync_tasks.outputs import exports as X

    v, stitch_path = video.v, video.stitch_path
    pm = pose_metric(v, stitch_path)
    if pm is None:
        raise ExportError(f"--anchors poses: video {v.video_id!r}'s result {stitch_path} is not anchored to cameras "
                          "(no window of it was); expected a result of preset known-cameras")
    if srec.get("space", "disparity") != "disparity":
        raise ExportError(f"--anchors poses: video {v.video_id!r}'s model predicts {srec.get('space')!r}; "
                          "expected a disparity model")
    try:
        far = pose_far(v, stitch_path, pm, min_disp, EXPORT_CHUNK)
    except ValueError as exc:
        raise ExportError(f"--anchors poses: video {v.video_id!r}: {exc}") from None
    fit = {"scale": pm["scale"], "shift": pm["shift"], "max_depth": far}
    kept = f"{pm['anchored_windows']} of {pm['windows']} windows anchored"
    if pm["from_frame"]:
        kept += f"; frames before {pm['from_frame']} are the model's relative range (no window before was anchored)"
    what = "metric" if pm["metric"] else "in the cameras' units"
    meaning = f"{what} ({pm['said']}; anchored to the {pm['cameras']} cameras' tracks, no ground truth; {kept})"
    return DepthValues(X.metric_depth(fit), bool(pm["metric"]), pm["unit"] or "cam.", meaning,
                       {"formula": "depth = 1 / clip(scale * disparity + shift, 1/max_depth)", **fit,
                        "units": pm["said"], "cameras": pm["cameras"]}, far)


def depth_values(video: ExportVideo, align_to_gt: bool, anchors: str | None,
                 anchor_rows: np.ndarray | None) -> DepthValues:
    """The conversion of ``video``'s disparity to the exported depth: metric with ``align_to_gt``
    or ``anchors`` (``"gt"`` or a file, whose rows are ``anchor_rows``), else relative (see the
    module)."""
    from depthsync_tasks.outputs import exports as X

    v, stitch_path, T = video.v, video.stitch_path, video.T
    srec = v.read_attrs(stitch_path)
    disp_p_path = f"{stitch_path}/disparity"  # [T,h,w] processing resolution
    h, w = v.shape(disp_p_path)[1:]

    def read_disp(a: int, b: int) -> np.ndarray:
        return v.read(disp_p_path, slice(a, b))

    gt_path = stitch_decoded_path(v, stitch_path, layout.GT_DEPTH)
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
    elif anchors == "poses":  # the depth in its cameras' units (known-cameras): no fit, the anchoring's map
        return pose_values(video, srec, min_disp)
    elif anchors is not None:
        if anchors == "gt":
            x, z = X.sample_valid(lambda a, b: v.read(gt_path, slice(a, b)), read_disp, T, GT_ANCHORS,
                                  ANCHOR_EXACT_PIXELS, EXPORT_CHUNK)
            what = "the input's depth/ (sparse metric anchors)"
        else:
            x, z = file_anchors(v, disp_p_path, T, h, w, *native_hw(v, stitch_path), anchor_rows)
            what = f"anchors file {anchors}"
        try:
            r = X.fit_anchors(x, z)
        except ValueError as exc:
            raise ExportError(f"--anchors: {exc}") from None
        fit = {"scale": r["scale"], "shift": r["shift"], "max_depth": float(np.max(z)) * 2.0, **r}
        meaning = f"metric (scale and shift fitted robustly to {r['inliers']} of {r['anchors']} anchors from {what})"
    if fit is not None:
        return DepthValues(X.metric_depth(fit), True, "m", meaning,
                           {"formula": "depth = 1 / clip(scale * disparity + shift, 1/max_depth)", **fit},
                           float(fit["max_depth"]))
    dmax = None  # the maximum over all frames, NaN once any chunk has one (as disparity.max())
    for a, b in frame_ranges(T, EXPORT_CHUNK):
        m = float(np.max(video.disparity(a, b)))
        dmax = m if dmax is None or m != m or m > dmax else dmax
    convert = X.relative_depth(float("nan") if dmax is None else dmax, shift, min_disp)
    # the clamp's depth, as the conversion computes it (a disparity far below any floor gives 1 / floor)
    far = float(convert(np.full((1, 1, 1), -np.finfo(np.float32).max, np.float32))[0].max())
    return DepthValues(
        convert, False, "rel.",
        "relative (affine-invariant: depth up to an unknown scale, from disparity up to scale and shift)",
        {"formula": "depth = 1 / max(disparity + shift, min_disparity * max(disparity))", "shift": shift,
         "min_disparity": min_disp, "clamp_depth": far}, far)
