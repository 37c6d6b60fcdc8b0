"""Depth metrics (``docs/usage.md#evaluation``): every result says which alignment it
used (``evaluation.alignment``) and what its units are. Poses and their ATE / RPE are in
``evaluation.poses``; the same metrics from frame readers, chunk by chunk, in ``evaluation.streaming``,
which is built on the per-pixel terms and summaries below.

* :func:`abs_rel`, :func:`delta1` (per-pixel terms :func:`relative_errors`, :func:`delta_hits`);
  :func:`evaluate_depth` reports them after the global alignment and, given windows, after
  per-window alignment (the paper's Fig. 3) with its scales (:class:`WindowTally`).
* :func:`mfc`: multi-frame consistency. Each frame's aligned depth ``d_i`` is warped into frame
  ``j = i + g`` (``g = 1..max_gap``) with ground-truth poses and intrinsics
  (``geometry.warp_depth``), and compared with ``d_j``: the **relative** difference
  ``|d_j - d_{i->j}| / d_j``, averaged over all valid pixels of all pairs (``mfc``); the mean
  absolute difference in depth units is reported too (``mfc_abs``).
* :func:`consistency`: measures a flat prediction cannot win (MFC rewards one: a constant depth
  warps onto itself). ``frame_scale_spread``: after the global alignment, each frame's own
  least-squares scale of the ground-truth disparity from the aligned disparity, and the standard
  deviation of the logarithms of those scales over the video (0 when every frame sits on the one
  global scale; a constant prediction gets the spread of the frames' true disparity levels).
  ``disparity_corr``: the mean over frames of the Pearson correlation of predicted and true
  disparity on the frame's valid pixels (a constant frame counts as 0).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from depthsync_tasks.evaluation.alignment import (
    ALIGNMENT,
    ALIGNMENT_DESCRIPTION,
    align_disparity_global,
    as_float64,
    check_pair,
    constant_depth,
    to_disparity,
    valid_mask,
)
from depthsync_tasks.geometry import relative_pose, warp_depth

__all__ = [
    "DEPTH_UNITS",
    "ErrorSums",
    "WindowTally",
    "abs_rel",
    "check_windows",
    "consistency",
    "consistency_summary",
    "delta1",
    "delta_hits",
    "depth_summary",
    "evaluate_depth",
    "fit_window",
    "frame_correlation",
    "frame_scales",
    "mfc",
    "mfc_pair_sums",
    "mfc_poses",
    "mfc_summary",
    "relative_errors",
]

DEPTH_UNITS = {
    "abs_rel": "ratio (mean |pred - gt| / gt)",
    "delta1": "fraction of valid pixels with max(pred/gt, gt/pred) < 1.25",
    "max_depth": "ground-truth depth units (metres for real data)",
}


# ---------------------------------------------------------------------- AbsRel and delta1
def relative_errors(pv: np.ndarray, gv: np.ndarray) -> np.ndarray:
    """AbsRel's per-pixel term ``|pred - gt| / gt`` of valid pixels ``pv``, ``gv``."""
    return np.abs(pv - gv) / gv


def delta_hits(pv: np.ndarray, gv: np.ndarray, threshold: float = 1.25) -> np.ndarray:
    """delta1's per-pixel term: ``max(pred / gt, gt / pred) < threshold`` (a prediction <= 0 misses)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(pv / gv, gv / np.where(pv > 0, pv, np.nan))
    return np.nan_to_num(ratio, nan=np.inf) < threshold


def _pixelwise_inputs(pred_depth: Any, gt_depth: Any, mask: Any, fn: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pred, gt, valid)`` of a per-pixel depth metric ``fn``; raises where no pixel is valid."""
    p = as_float64(pred_depth, "pred_depth")
    g = as_float64(gt_depth, "gt_depth")
    if p.shape != g.shape:
        raise ValueError(f"pred_depth {p.shape} and gt_depth {g.shape} must have the same shape")
    valid = valid_mask(g, p, mask, None)
    if not valid.any():
        raise ValueError(f"{fn}: no valid ground-truth pixels (gt > 0 and finite)")
    return p, g, valid


def abs_rel(pred_depth: Any, gt_depth: Any, mask: Any = None) -> float:
    """Mean absolute relative error ``mean(|pred - gt| / gt)`` over valid pixels (gt > 0, finite)."""
    p, g, valid = _pixelwise_inputs(pred_depth, gt_depth, mask, "abs_rel")
    return float(np.mean(relative_errors(p[valid], g[valid])))


def delta1(pred_depth: Any, gt_depth: Any, mask: Any = None, threshold: float = 1.25) -> float:
    """Fraction of valid pixels with ``max(pred / gt, gt / pred) < threshold`` (1.25)."""
    p, g, valid = _pixelwise_inputs(pred_depth, gt_depth, mask, "delta1")
    return float(np.mean(delta_hits(p[valid], g[valid], threshold)))


class ErrorSums:
    """AbsRel and delta1 over pixels added batch by batch: the sums of their per-pixel terms and
    the count (``rel / count``, ``good / count``)."""

    def __init__(self) -> None:
        self.rel, self.good, self.count = 0.0, 0.0, 0

    def add(self, pv: np.ndarray, gv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Valid pixels ``pv`` (aligned prediction) and ``gv`` (GT); returns their per-pixel terms."""
        rel, good = relative_errors(pv, gv), delta_hits(pv, gv)
        self.rel += float(rel.sum())
        self.good += float(good.sum())
        self.count += int(pv.size)
        return rel, good

    @property
    def abs_rel(self) -> float | None:
        return self.rel / self.count if self.count else None

    @property
    def delta1(self) -> float | None:
        return self.good / self.count if self.count else None


def depth_summary(pred_space: str, abs_rel_value: float, delta1_value: float, params: dict[str, Any]) -> dict[str, Any]:
    """The global part of :func:`evaluate_depth`'s result, from the metrics and the alignment's
    ``params`` (``scale``, ``shift``, ``max_depth``, ``valid_pixels``)."""
    return {
        "alignment": ALIGNMENT,
        "alignment_description": ALIGNMENT_DESCRIPTION,
        "pred_space": pred_space,
        "abs_rel": abs_rel_value,
        "delta1": delta1_value,
        "scale": params["scale"],
        "shift": params["shift"],
        "max_depth": params["max_depth"],
        "valid_pixels": params["valid_pixels"],
        "units": dict(DEPTH_UNITS),
    }


# ---------------------------------------------------------------------- per-window alignment
def check_windows(windows: Sequence[tuple[int, int]], T: int) -> list[tuple[int, int]]:
    """``windows`` as ``[(start, end), ...]`` ints, each a half-open range inside ``0..T``, else ``ValueError``."""
    out = [(int(w[0]), int(w[1])) for w in windows]
    for s, e in out:
        if not 0 <= s < e <= T:
            raise ValueError(f"windows: ({s}, {e}) is not a half-open range inside 0..{T}")
    return out


def fit_window(p: np.ndarray, g: np.ndarray, valid: np.ndarray, pred_space: str,
               max_depth: float) -> tuple[np.ndarray, dict[str, Any]] | None:
    """One window's own alignment (``align_disparity_global`` on its frames and ``valid`` pixels,
    clipped at the video's ``max_depth``), or None where it has fewer than 2 valid pixels or
    cannot be fitted."""
    if valid.sum() < 2:
        return None
    try:
        return align_disparity_global(p, g, valid, pred_space, max_depth)
    except ValueError:
        return None


class WindowTally:
    """The per-window part of :func:`evaluate_depth`: each window's AbsRel, delta1, scale and
    shift after its own alignment, and the pooled values over every window's valid pixels."""

    def __init__(self) -> None:
        self.each_abs: list[float | None] = []
        self.each_d1: list[float | None] = []
        self.scales: list[float | None] = []
        self.shifts: list[float | None] = []
        self.sums = ErrorSums()

    def add(self, fitted: tuple[np.ndarray, dict[str, Any]] | None, gt: np.ndarray, valid: np.ndarray) -> None:
        """One window: ``fitted`` is :func:`fit_window`'s answer on it (None: no fit)."""
        if fitted is None:
            for lst in (self.each_abs, self.each_d1, self.scales, self.shifts):
                lst.append(None)
            return
        aligned, params = fitted
        rel, good = self.sums.add(aligned[valid], gt[valid])
        self.each_abs.append(float(rel.mean()))
        self.each_d1.append(float(good.mean()))
        self.scales.append(params["scale"])
        self.shifts.append(params["shift"])

    def result(self, windows: Sequence[tuple[int, int]]) -> dict[str, Any]:
        return {
            "alignment": "per_window_disparity_lstsq",
            "windows": [[int(a), int(b)] for a, b in windows],
            "abs_rel": self.sums.abs_rel,
            "delta1": self.sums.delta1,
            "abs_rel_each": self.each_abs,
            "delta1_each": self.each_d1,
            "scales": self.scales,
            "shifts": self.shifts,
        }


def evaluate_depth(
    pred: Any,
    gt_depth: Any,
    pred_space: str = "disparity",
    windows: Sequence[tuple[int, int]] | None = None,
    max_depth: float | None = None,
    mask: Any = None,
) -> dict[str, Any]:
    """AbsRel and delta1 after the global alignment, and optionally after per-window alignment.

    Args:
        pred: ``[T,H,W]`` prediction (``pred_space``: ``"disparity"`` or ``"depth"``).
        gt_depth: ``[T,H,W]`` ground-truth depth.
        windows: optional ``[(start, end), ...]`` half-open frame ranges: each is aligned on its
            own (one scale and shift per window, disparity space), its metrics computed on its
            frames; the pooled values count every pixel of every window (overlap frames once per
            window that contains them). A window without 2 valid pixels gets ``None``.
        max_depth: clip and validity limit; default the largest valid GT.
        mask: optional bool ``[T,H,W]``.

    Returns:
        json-able dict: ``abs_rel``, ``delta1``, ``scale``, ``shift`` (global), ``alignment``,
        ``pred_space``, ``max_depth``, ``valid_pixels``, ``units``, and with windows
        ``per_window = {alignment, windows, abs_rel, delta1, abs_rel_each, delta1_each, scales,
        shifts}``.
    """
    p, g = check_pair(pred, gt_depth)
    aligned, params = align_disparity_global(p, g, mask, pred_space, max_depth)
    md = params["max_depth"]
    valid = valid_mask(g, p, mask, md)
    result = depth_summary(pred_space, abs_rel(aligned, g, valid), delta1(aligned, g, valid), params)
    if windows is not None:
        wins = check_windows(windows, p.shape[0])
        tally = WindowTally()
        for s, e in wins:
            tally.add(fit_window(p[s:e], g[s:e], valid[s:e], pred_space, md), g[s:e], valid[s:e])
        result["per_window"] = tally.result(wins)
    return result


# ---------------------------------------------------------------------- multi-frame consistency
def mfc_poses(gt_poses: Any, T: int, max_gap: int) -> torch.Tensor:
    """:func:`mfc`'s checks of its poses ``[T,4,4]``, ``T`` and ``max_gap``; the poses as float64 tensor."""
    P = torch.as_tensor(as_float64(gt_poses, "gt_poses", 3, "[T,4,4]"))
    if tuple(P.shape) != (T, 4, 4):
        raise ValueError(f"gt_poses must have shape [T,4,4] = {(T, 4, 4)}, got {tuple(P.shape)}")
    if T < 2:
        raise ValueError(f"mfc needs at least 2 frames, got {T}")
    if max_gap < 1:
        raise ValueError(f"max_gap must be >= 1, got {max_gap}")
    return P


def mfc_pair_sums(dj: torch.Tensor, di: torch.Tensor, T_j_to_i: torch.Tensor, K: Any,
                  mask_j: torch.Tensor | None = None) -> tuple[float, float, int]:
    """Frame pairs ``(i, j)`` (batched ``[N,H,W]``): ``d_i`` warped into ``j`` and compared with
    ``d_j`` at the pixels that land inside ``i`` in front of both cameras (and in ``mask_j``);
    returns the sums of the relative and the absolute differences and the pixel count."""
    warped, valid = warp_depth(dj, di, T_j_to_i, K)
    if mask_j is not None:
        valid = valid & mask_j
    diff = (dj - warped).abs()[valid]
    return float((diff / dj[valid]).sum()), float(diff.sum()), int(valid.sum())


def mfc_summary(rel_sum: float, abs_sum: float, count: int, max_gap: int, pairs: int) -> dict[str, Any]:
    """:func:`mfc`'s result from its sums; ``ValueError`` when no pixel of any pair counted."""
    if count == 0:
        raise ValueError("mfc: no pixel of any frame pair projects into its neighbour (check poses and K)")
    return {
        "mfc": rel_sum / count,
        "mfc_abs": abs_sum / count,
        "units": {"mfc": "relative (|d_j - d_i->j| / d_j)", "mfc_abs": "depth units"},
        "definition": "aligned d_i warped into frame j=i+g with GT poses, compared with d_j; mean over valid pixels",
        "max_gap": int(max_gap),
        "pairs": pairs,
        "valid_pixels": count,
    }


def mfc(
    depth_pred_aligned: Any,
    gt_poses: Any,
    K: Any,
    max_gap: int = 1,
    mask: Any = None,
) -> dict[str, Any]:
    """Multi-frame consistency of aligned depth under ground-truth poses.

    For every pair ``(i, j = i + g)``, ``g = 1..max_gap``: ``d_i`` warped into frame ``j``
    (``geometry.warp_depth(d_j, d_i, T_j_to_i, K)``) is compared with ``d_j`` at the pixels of
    ``j`` that land inside frame ``i`` in front of both cameras (and in ``mask[j]`` if given).

    Args:
        depth_pred_aligned: ``[T,H,W]`` depth after the global alignment (GT units).
        gt_poses: ``[T,4,4]`` camera-to-world ground-truth poses (same units).
        K: ``[3,3]``.
        max_gap: largest frame distance (1: neighbours only).
        mask: optional bool ``[T,H,W]`` of target pixels to use.

    Returns:
        ``{"mfc": mean |d_j - d_{i->j}| / d_j, "mfc_abs": mean |d_j - d_{i->j}|, "units",
        "definition", "max_gap", "pairs", "valid_pixels"}``.
    """
    d = torch.as_tensor(as_float64(depth_pred_aligned, "depth_pred_aligned", 3, "[T,H,W]"))
    T = d.shape[0]
    P = mfc_poses(gt_poses, T, max_gap)
    if not bool((d > 0).all()):
        raise ValueError("depth_pred_aligned must be positive everywhere (align and clip it first)")
    m = None
    if mask is not None:
        m = torch.as_tensor(np.asarray(mask.detach().cpu() if isinstance(mask, torch.Tensor) else mask, dtype=bool))
        if tuple(m.shape) != tuple(d.shape):
            raise ValueError(f"mask must have shape {tuple(d.shape)}, got {tuple(m.shape)}")
    rel_sum = abs_sum = 0.0
    count = pairs = 0
    for g in range(1, min(max_gap, T - 1) + 1):
        jj = torch.arange(g, T)
        ii = jj - g
        r, a, n = mfc_pair_sums(d[jj], d[ii], relative_pose(P[jj], P[ii]), K, None if m is None else m[jj])
        rel_sum += r
        abs_sum += a
        count += n
        pairs += int(jj.numel())
    return mfc_summary(rel_sum, abs_sum, count, max_gap, pairs)


# ---------------------------------------------------------------------- consistency against the truth
def frame_scales(aligned_depth: Any, gt_depth: Any, mask: Any = None, min_pixels: int = 2) -> np.ndarray:
    """Per-frame scale of the ground truth against an (already globally aligned) prediction.

    For frame ``i`` with aligned disparity ``a = 1 / aligned_depth`` and true disparity
    ``g = 1 / gt_depth`` over its valid pixels (gt finite and > 0, prediction finite and > 0,
    ``mask``): ``s_i = sum(a g) / sum(a^2)``, the least-squares scale (no shift) that maps the
    frame onto the truth. ``NaN`` for a frame with fewer than ``min_pixels`` valid pixels.

    Returns ``[T]`` float64.
    """
    p, g = check_pair(aligned_depth, gt_depth)
    valid = valid_mask(g, p, mask, None) & (p > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(valid, 1.0 / np.where(valid, p, 1.0), 0.0)
        gd = np.where(valid, 1.0 / np.where(valid, g, 1.0), 0.0)
    num = (a * gd).sum(axis=(1, 2))
    den = (a * a).sum(axis=(1, 2))
    n = valid.sum(axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where((n >= min_pixels) & (den > 0), num / np.where(den > 0, den, 1.0), np.nan)
    return s


def frame_correlation(disp: np.ndarray, g: np.ndarray, valid: np.ndarray) -> tuple[float, bool] | None:
    """One frame's Pearson r of predicted disparity ``disp`` and true disparity ``1 / g`` over its
    ``valid`` pixels: None where left out (fewer than 2 pixels, constant truth), ``(0.0, True)``
    for a constant predicted frame, else ``(r, False)``."""
    v = valid & np.isfinite(disp)
    if v.sum() < 2:
        return None
    x = disp[v]
    y = 1.0 / g[v]
    y = y - y.mean()
    if not np.sqrt(np.mean(y * y)) > 1e-9 * max(float(np.abs(1.0 / g[v]).mean()), 1e-300):
        return None  # the truth is constant: no correlation to measure
    x = x - x.mean()
    sx = np.sqrt(np.mean(x * x))
    if not sx > 1e-9 * max(float(np.abs(disp[v]).mean()), 1e-300):
        return 0.0, True
    return float(np.mean(x * y) / (sx * np.sqrt(np.mean(y * y)))), False


def consistency_summary(scales: np.ndarray, rs: Sequence[float], flat: int) -> dict[str, Any]:
    """:func:`consistency`'s result from the ``[T]`` frame scales, the per-frame correlations and
    the number of constant predicted frames among them."""
    ok = np.isfinite(scales) & (scales > 0)
    return {
        "frame_scale_spread": float(np.std(np.log(scales[ok]))) if ok.sum() >= 2 else None,
        "frame_scale_frames": int(ok.sum()),
        "frame_scales": [float(x) if np.isfinite(x) else None for x in scales],
        "disparity_corr": float(np.mean(rs)) if rs else None,
        "disparity_corr_min": float(np.min(rs)) if rs else None,
        "disparity_corr_frames": len(rs),
        "disparity_corr_flat_frames": flat,
        "definitions": {
            "frame_scale_spread": "std over frames of log s_i, s_i = sum(a g) / sum(a^2) per frame, a = disparity "
            "after one global scale+shift alignment, g = 1/GT (0: every frame on the one global scale)",
            "disparity_corr": "mean over frames of Pearson r(predicted disparity x sign(global scale), 1/GT) on "
            "valid pixels; a constant predicted frame counts 0, frames with constant GT are left out",
        },
    }


def consistency(
    pred: Any,
    gt_depth: Any,
    pred_space: str = "disparity",
    max_depth: float | None = None,
    mask: Any = None,
) -> dict[str, Any]:
    """Temporal consistency against the ground truth, which a flat prediction cannot win.

    1. ``frame_scale_spread``: the prediction is aligned once per video
       (:func:`align_disparity_global`); for every frame :func:`frame_scales` gives the scale
       ``s_i`` that would move that frame onto the truth; the spread is the population standard
       deviation of ``log s_i`` over the frames that have one. A prediction that is right up to
       the video's one scale and shift has spread 0 however its depth varies in time; scale
       drift or flicker between frames or windows raises it (0.1 is about 10 % relative scale
       error per frame). A constant prediction gets the spread of the frames' mean true
       disparity, however well MFC scores it.
    2. ``disparity_corr``: per frame the Pearson correlation between the prediction's disparity
       (``pred``, or ``1 / pred`` for ``pred_space="depth"``, times the sign of the global scale,
       so a prediction that the alignment has to flip counts as anticorrelated) and the true
       disparity over the frame's valid pixels, then the mean over frames. Frames whose true
       disparity is constant are left out (``r`` undefined, nothing to correlate with); frames
       whose prediction is constant count as ``r = 0`` (``disparity_corr_flat_frames`` of them).
       ``None`` when no frame has a defined value.

    A constant prediction (which the global alignment cannot fit: any scale and shift with
    ``scale * c + shift = mean(1 / GT)`` is optimal) is aligned to that constant.

    Returns a json-able dict: ``frame_scale_spread``, ``frame_scale_frames``, ``frame_scales``
    (``[T]``, ``None`` where undefined), ``disparity_corr``, ``disparity_corr_frames``,
    ``disparity_corr_flat_frames``, ``disparity_corr_min`` and ``definitions``.
    """
    p, g = check_pair(pred, gt_depth)
    try:
        aligned, params = align_disparity_global(p, g, mask, pred_space, max_depth)
    except ValueError:
        valid = valid_mask(g, p, mask, max_depth)
        disp = to_disparity(p, valid, pred_space)[valid] if valid.sum() >= 2 else np.zeros(0)
        if disp.size < 2 or np.ptp(disp) > 0:
            raise
        # a constant prediction: every (scale, shift) with scale * c + shift = mean(1/GT) fits
        # best; the aligned prediction is that constant (scale 0)
        md = float(g[valid].max()) if max_depth is None else float(max_depth)
        aligned = np.full(g.shape, constant_depth(float(np.mean(1.0 / g[valid])), md))
        params = {"scale": 0.0, "max_depth": md}
    valid = valid_mask(g, p, mask, params["max_depth"])
    scales = frame_scales(aligned, g, valid)
    disp = to_disparity(p, valid, pred_space) * (1.0 if params["scale"] >= 0 else -1.0)
    rs: list[float] = []
    flat = 0
    for i in range(p.shape[0]):
        r = frame_correlation(disp[i], g[i], valid[i])
        if r is not None:
            rs.append(r[0])
            flat += int(r[1])
    return consistency_summary(scales, rs, flat)
