"""Evaluation metrics (``docs/CONTRACTS.md``, Evaluation protocol), in evo's manner: alignment is a separate, named step, and
every result says which alignment it used and what its units are.

Depth (DepthCrafter's benchmark protocol):

* :func:`align_disparity_global`: one least-squares scale and shift per video, all frames jointly,
  in disparity space (prediction to ``1 / GT``); depth = ``1 / aligned disparity`` clipped to
  ``[1e-3, max_depth]``.
* :func:`abs_rel`, :func:`delta1`; :func:`evaluate_depth` reports the global-alignment values
  and, given windows, the per-window-alignment variant (the paper's Fig. 3) with its scales.

Consistency and poses:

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
* :func:`poses_from_depth`: PnP-RANSAC per adjacent pair on tracks, chained.
* :func:`ate`: camera-position error after Umeyama Sim(3) alignment of the estimate to GT.
* :func:`rpe`: relative pose error over ``delta`` frames, translation after scaling the estimate
  by the Sim(3) scale of the same Umeyama alignment, rotation in degrees.

Why this module is long: it is the whole evaluation protocol of ``docs/CONTRACTS.md``, Evaluation protocol in one place, every
metric beside the alignment and validity rules it shares with the others (``_valid_mask``,
``align_disparity_global``), so that ``eval``, the benchmark and the tests read one definition.
"""
from __future__ import annotations

from enum import Enum
from typing import Any, Sequence

import numpy as np
import torch

from depthsync_tasks.geometry import chain_relative_poses, relative_pose, relative_poses_pnp, warp_depth
from depthsync_tasks.geometry.alignment import lstsq_scale_shift, umeyama
from depthsync_tasks.protocols import Tracks

__all__ = [
    "Statistic",
    "align_disparity_global",
    "abs_rel",
    "delta1",
    "evaluate_depth",
    "mfc",
    "consistency",
    "frame_scales",
    "poses_from_depth",
    "ate",
    "rpe",
]

#: lower clip of aligned depth (DepthCrafter's benchmark)
MIN_DEPTH = 1e-3


class Statistic(str, Enum):
    """How per-item errors are summarised (evo's ``StatisticsType``)."""

    RMSE = "rmse"
    MEAN = "mean"
    MEDIAN = "median"
    MAX = "max"


def _stat(values: np.ndarray, statistic: Statistic | str) -> float:
    st = Statistic(statistic)
    if st is Statistic.RMSE:
        return float(np.sqrt(np.mean(values**2)))
    if st is Statistic.MEAN:
        return float(np.mean(values))
    if st is Statistic.MEDIAN:
        return float(np.median(values))
    return float(np.max(values))


def _np(x: Any, name: str, ndim: int | None = None, shape_text: str = "") -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    a = a.astype(np.float64)
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must have shape {shape_text}, got {a.shape}")
    return a


def _valid_mask(gt: np.ndarray, pred: np.ndarray, mask: Any, max_depth: float | None) -> np.ndarray:
    valid = np.isfinite(gt) & (gt > 0) & np.isfinite(pred)
    if max_depth is not None:
        valid &= gt <= max_depth
    if mask is not None:
        m = np.asarray(mask.detach().cpu() if isinstance(mask, torch.Tensor) else mask, dtype=bool)
        if m.shape != gt.shape:
            raise ValueError(f"mask must have shape {gt.shape}, got {m.shape}")
        valid &= m
    return valid


def _check_pair(pred: Any, gt_depth: Any) -> tuple[np.ndarray, np.ndarray]:
    p = _np(pred, "pred", 3, "[T,H,W]")
    g = _np(gt_depth, "gt_depth", 3, "[T,H,W]")
    if p.shape != g.shape:
        raise ValueError(f"pred {p.shape} and gt_depth {g.shape} must have the same shape [T,H,W]")
    return p, g


def _to_disparity(p: np.ndarray, valid: np.ndarray, pred_space: str) -> np.ndarray:
    if pred_space == "disparity":
        return p
    if pred_space == "depth":
        if (p[valid] <= 0).any():
            raise ValueError("pred_space='depth' needs pred > 0 on valid pixels, found values <= 0")
        with np.errstate(divide="ignore"):
            return np.where(p > 0, 1.0 / np.where(p > 0, p, 1.0), np.nan)
    raise ValueError(f"pred_space must be 'disparity' or 'depth', got {pred_space!r}")


def align_disparity_global(
    pred: Any,
    gt_depth: Any,
    mask: Any = None,
    pred_space: str = "disparity",
    max_depth: float | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Global alignment: one least-squares scale and shift per video, in disparity space.

    The prediction (inverted first when ``pred_space == "depth"``) is fitted to ``1 / gt_depth``
    over the valid pixels of all frames jointly; depth is ``1 / aligned disparity`` clipped to
    ``[1e-3, max_depth]``.

    Args:
        pred: ``[T,H,W]`` prediction (affine-invariant disparity, or depth).
        gt_depth: ``[T,H,W]`` ground-truth depth; pixels ``<= 0`` or non-finite are invalid.
        mask: optional bool ``[T,H,W]`` of pixels to use.
        pred_space: ``"disparity"`` or ``"depth"``.
        max_depth: clip and validity limit (GT above it is invalid); default the largest valid GT.

    Returns:
        (aligned depth ``[T,H,W]`` float64, params ``{"alignment", "scale", "shift", "max_depth",
        "valid_pixels"}``).

    Raises:
        ValueError: shapes, no valid pixels, or a constant prediction.
    """
    p, g = _check_pair(pred, gt_depth)
    valid = _valid_mask(g, p, mask, max_depth)
    n = int(valid.sum())
    if n < 2:
        raise ValueError(f"align_disparity_global: needs at least 2 valid ground-truth pixels, got {n}")
    md = float(g[valid].max()) if max_depth is None else float(max_depth)
    disp = _to_disparity(p, valid, pred_space)
    try:
        s, b = lstsq_scale_shift(disp, 1.0 / np.where(valid, g, 1.0), valid)
    except ValueError as exc:
        raise ValueError(f"align_disparity_global: {exc}") from exc
    aligned = s * disp + b
    aligned = np.where(np.isfinite(aligned), aligned, 1.0 / md)
    depth = 1.0 / np.maximum(aligned, 1.0 / md)
    depth = np.clip(depth, MIN_DEPTH, md)
    params = {
        "alignment": "global_disparity_lstsq",
        "scale": s,
        "shift": b,
        "max_depth": md,
        "valid_pixels": n,
    }
    return depth, params


def _pixelwise_inputs(pred_depth: Any, gt_depth: Any, mask: Any, fn: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(pred, gt, valid)`` of a per-pixel depth metric ``fn``; raises where no pixel is valid."""
    p = _np(pred_depth, "pred_depth")
    g = _np(gt_depth, "gt_depth")
    if p.shape != g.shape:
        raise ValueError(f"pred_depth {p.shape} and gt_depth {g.shape} must have the same shape")
    valid = _valid_mask(g, p, mask, None)
    if not valid.any():
        raise ValueError(f"{fn}: no valid ground-truth pixels (gt > 0 and finite)")
    return p, g, valid


def abs_rel(pred_depth: Any, gt_depth: Any, mask: Any = None) -> float:
    """Mean absolute relative error ``mean(|pred - gt| / gt)`` over valid pixels (gt > 0, finite)."""
    p, g, valid = _pixelwise_inputs(pred_depth, gt_depth, mask, "abs_rel")
    return float(np.mean(np.abs(p[valid] - g[valid]) / g[valid]))


def delta1(pred_depth: Any, gt_depth: Any, mask: Any = None, threshold: float = 1.25) -> float:
    """Fraction of valid pixels with ``max(pred / gt, gt / pred) < threshold`` (1.25)."""
    p, g, valid = _pixelwise_inputs(pred_depth, gt_depth, mask, "delta1")
    pv, gv = p[valid], g[valid]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(pv / gv, gv / np.where(pv > 0, pv, np.nan))
    return float(np.mean(np.nan_to_num(ratio, nan=np.inf) < threshold))


DEPTH_UNITS = {
    "abs_rel": "ratio (mean |pred - gt| / gt)",
    "delta1": "fraction of valid pixels with max(pred/gt, gt/pred) < 1.25",
    "max_depth": "ground-truth depth units (metres for real data)",
}


class WindowTally:
    """The per-window part of :func:`evaluate_depth`: each window's AbsRel, delta1, scale and
    shift after its own alignment, and the pooled values over every window's valid pixels."""

    def __init__(self) -> None:
        self.each_abs: list[float | None] = []
        self.each_d1: list[float | None] = []
        self.scales: list[float | None] = []
        self.shifts: list[float | None] = []
        self.err_sum, self.good_sum, self.count = 0.0, 0.0, 0

    def add(self, fitted: tuple[np.ndarray, dict[str, Any]] | None, gt: np.ndarray, valid: np.ndarray) -> None:
        """One window: ``fitted`` is ``align_disparity_global``'s answer on it (None: no fit)."""
        if fitted is None:
            for lst in (self.each_abs, self.each_d1, self.scales, self.shifts):
                lst.append(None)
            return
        aligned, params = fitted
        pv, gv = aligned[valid], gt[valid]
        rel = np.abs(pv - gv) / gv
        good = np.maximum(pv / gv, gv / pv) < 1.25
        self.each_abs.append(float(rel.mean()))
        self.each_d1.append(float(good.mean()))
        self.scales.append(params["scale"])
        self.shifts.append(params["shift"])
        self.err_sum += float(rel.sum())
        self.good_sum += float(good.sum())
        self.count += int(valid.sum())

    def result(self, windows: Sequence[tuple[int, int]]) -> dict[str, Any]:
        n = self.count
        return {
            "alignment": "per_window_disparity_lstsq",
            "windows": [[int(a), int(b)] for a, b in windows],
            "abs_rel": self.err_sum / n if n else None,
            "delta1": self.good_sum / n if n else None,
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
    p, g = _check_pair(pred, gt_depth)
    aligned, params = align_disparity_global(p, g, mask, pred_space, max_depth)
    md = params["max_depth"]
    valid = _valid_mask(g, p, mask, md)
    result: dict[str, Any] = {
        "alignment": params["alignment"],
        "alignment_description": "one least-squares scale and shift per video over all frames, in disparity "
        "space (prediction to 1/GT); depth = 1/aligned disparity clipped to [1e-3, max_depth]",
        "pred_space": pred_space,
        "abs_rel": abs_rel(aligned, g, valid),
        "delta1": delta1(aligned, g, valid),
        "scale": params["scale"],
        "shift": params["shift"],
        "max_depth": md,
        "valid_pixels": params["valid_pixels"],
        "units": dict(DEPTH_UNITS),
    }
    if windows is not None:
        T = p.shape[0]
        tally = WindowTally()
        for w in windows:
            s, e = int(w[0]), int(w[1])
            if not 0 <= s < e <= T:
                raise ValueError(f"windows: ({s}, {e}) is not a half-open range inside 0..{T}")
            vw = valid[s:e]
            fitted = None
            if vw.sum() >= 2:
                try:
                    fitted = align_disparity_global(p[s:e], g[s:e], vw, pred_space, md)
                except ValueError:
                    pass
            tally.add(fitted, g[s:e], vw)
        result["per_window"] = tally.result(windows)
    return result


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
    d = torch.as_tensor(_np(depth_pred_aligned, "depth_pred_aligned", 3, "[T,H,W]"))
    T = d.shape[0]
    P = torch.as_tensor(_np(gt_poses, "gt_poses", 3, "[T,4,4]"))
    if tuple(P.shape) != (T, 4, 4):
        raise ValueError(f"gt_poses must have shape [T,4,4] = {(T, 4, 4)}, got {tuple(P.shape)}")
    if T < 2:
        raise ValueError(f"mfc needs at least 2 frames, got {T}")
    if max_gap < 1:
        raise ValueError(f"max_gap must be >= 1, got {max_gap}")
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
        T_j_to_i = relative_pose(P[jj], P[ii])
        warped, valid = warp_depth(d[jj], d[ii], T_j_to_i, K)
        if m is not None:
            valid = valid & m[jj]
        diff = (d[jj] - warped).abs()[valid]
        rel_sum += float((diff / d[jj][valid]).sum())
        abs_sum += float(diff.sum())
        count += int(valid.sum())
        pairs += int(jj.numel())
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


def frame_scales(aligned_depth: Any, gt_depth: Any, mask: Any = None, min_pixels: int = 2) -> np.ndarray:
    """Per-frame scale of the ground truth against an (already globally aligned) prediction.

    For frame ``i`` with aligned disparity ``a = 1 / aligned_depth`` and true disparity
    ``g = 1 / gt_depth`` over its valid pixels (gt finite and > 0, prediction finite and > 0,
    ``mask``): ``s_i = sum(a g) / sum(a^2)``, the least-squares scale (no shift) that maps the
    frame onto the truth. ``NaN`` for a frame with fewer than ``min_pixels`` valid pixels.

    Returns ``[T]`` float64.
    """
    p, g = _check_pair(aligned_depth, gt_depth)
    valid = _valid_mask(g, p, mask, None) & (p > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(valid, 1.0 / np.where(valid, p, 1.0), 0.0)
        gd = np.where(valid, 1.0 / np.where(valid, g, 1.0), 0.0)
    num = (a * gd).sum(axis=(1, 2))
    den = (a * a).sum(axis=(1, 2))
    n = valid.sum(axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where((n >= min_pixels) & (den > 0), num / np.where(den > 0, den, 1.0), np.nan)
    return s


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
    p, g = _check_pair(pred, gt_depth)
    try:
        aligned, params = align_disparity_global(p, g, mask, pred_space, max_depth)
    except ValueError:
        valid = _valid_mask(g, p, mask, max_depth)
        disp = _to_disparity(p, valid, pred_space)[valid] if valid.sum() >= 2 else np.zeros(0)
        if disp.size < 2 or np.ptp(disp) > 0:
            raise
        # a constant prediction: every (scale, shift) with scale * c + shift = mean(1/GT) fits
        # best; the aligned prediction is that constant (scale 0)
        md = float(g[valid].max()) if max_depth is None else float(max_depth)
        level = float(np.mean(1.0 / g[valid]))
        aligned = np.full(g.shape, np.clip(1.0 / max(level, 1.0 / md), MIN_DEPTH, md))
        params = {"scale": 0.0, "max_depth": md}
    valid = _valid_mask(g, p, mask, params["max_depth"])
    scales = frame_scales(aligned, g, valid)
    ok = np.isfinite(scales) & (scales > 0)
    spread = float(np.std(np.log(scales[ok]))) if ok.sum() >= 2 else None
    disp = _to_disparity(p, valid, pred_space) * (1.0 if params["scale"] >= 0 else -1.0)
    rs: list[float] = []
    flat = 0
    for i in range(p.shape[0]):
        v = valid[i] & np.isfinite(disp[i])
        if v.sum() < 2:
            continue
        x = disp[i][v]
        y = 1.0 / g[i][v]
        y = y - y.mean()
        if not np.sqrt(np.mean(y * y)) > 1e-9 * max(float(np.abs(1.0 / g[i][v]).mean()), 1e-300):
            continue  # the truth is constant: no correlation to measure
        x = x - x.mean()
        sx = np.sqrt(np.mean(x * x))
        if not sx > 1e-9 * max(float(np.abs(disp[i][v]).mean()), 1e-300):
            rs.append(0.0)
            flat += 1
            continue
        rs.append(float(np.mean(x * y) / (sx * np.sqrt(np.mean(y * y)))))
    return {
        "frame_scale_spread": spread,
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


def poses_from_depth(
    depth: Any,
    tracks: Tracks,
    K: Any,
    reprojection_error: float = 2.0,
    iterations: int = 200,
    min_points: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world poses ``[T,4,4]`` (frame 0 = identity) from depth ``[T,H,W]`` and tracks.

    PnP-RANSAC per adjacent pair (``geometry.relative_poses_pnp``), chained
    (``geometry.chain_relative_poses``); a pair whose pose is not found contributes the identity.
    Returns ``(c2w [T,4,4] float64, ok [T-1] bool)``.
    """
    rel, ok = relative_poses_pnp(depth, tracks, K, reprojection_error, iterations, min_points)
    return chain_relative_poses(rel), ok


def _check_poses(est: Any, gt: Any, fn: str) -> tuple[np.ndarray, np.ndarray]:
    e = _np(est, "est", 3, "[T,4,4]")
    g = _np(gt, "gt", 3, "[T,4,4]")
    if e.shape[1:] != (4, 4) or e.shape != g.shape:
        raise ValueError(f"{fn}: est {e.shape} and gt {g.shape} must both be [T,4,4] with the same T")
    if e.shape[0] < 3:
        raise ValueError(f"{fn}: needs at least 3 poses for a similarity alignment, got {e.shape[0]}")
    if not (np.isfinite(e).all() and np.isfinite(g).all()):
        raise ValueError(f"{fn}: poses must be finite")
    return e, g


def _sim3(e: np.ndarray, g: np.ndarray, fn: str) -> tuple[float, np.ndarray, np.ndarray]:
    try:
        return umeyama(e[:, :3, 3], g[:, :3, 3], with_scale=True)
    except ValueError as exc:
        raise ValueError(f"{fn}: {exc} (estimated camera positions)") from exc


def ate(est: Any, gt: Any, statistic: Statistic | str = Statistic.RMSE) -> dict[str, Any]:
    """Absolute trajectory error of camera positions after Umeyama Sim(3) alignment (est to GT).

    Args:
        est, gt: camera-to-world ``[T,4,4]``, ``T >= 3``.
        statistic: summary of the per-frame position errors (default RMSE).

    Returns:
        ``{"ate", "statistic", "alignment": "sim3_umeyama", "scale", "units", "num_poses"}``.
    """
    e, g = _check_poses(est, gt, "ate")
    s, R, t = _sim3(e, g, "ate")
    aligned = (s * (R @ e[:, :3, 3].T)).T + t
    err = np.linalg.norm(g[:, :3, 3] - aligned, axis=1)
    return {
        "ate": _stat(err, statistic),
        "statistic": Statistic(statistic).value,
        "alignment": "sim3_umeyama",
        "scale": float(s),
        "units": "ground-truth position units (metres for real data)",
        "num_poses": int(e.shape[0]),
    }


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def rpe(
    est: Any,
    gt: Any,
    delta: int = 1,
    statistic: Statistic | str = Statistic.RMSE,
) -> dict[str, Any]:
    """Relative pose error over ``delta`` frames.

    Relative motions ``E_i = inv(est_i) est_{i+delta}`` and ``G_i = inv(gt_i) gt_{i+delta}``; the
    estimate's translations are first multiplied by the scale of the Umeyama Sim(3) alignment of
    its camera positions to GT (a rigid part does not change relative motions). Errors
    ``inv(G_i) E_i``: translation norm (GT units) and rotation angle (degrees).

    Returns:
        ``{"rpe_trans", "rpe_rot_deg", "statistic", "delta", "alignment": "sim3_umeyama_scale",
        "scale", "units", "num_pairs"}``.
    """
    e, g = _check_poses(est, gt, "rpe")
    if not 1 <= int(delta) < e.shape[0]:
        raise ValueError(f"rpe: delta must be in 1..{e.shape[0] - 1}, got {delta}")
    s, _, _ = _sim3(e, g, "rpe")
    es = e.copy()
    es[:, :3, 3] *= s
    E = relative_pose(es[delta:], es[:-delta])  # inv(est_i) @ est_{i+delta}
    G = relative_pose(g[delta:], g[:-delta])
    err = relative_pose(E, G)  # inv(G) @ E
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = _rotation_angle_deg(err[:, :3, :3])
    return {
        "rpe_trans": _stat(trans, statistic),
        "rpe_rot_deg": _stat(rot, statistic),
        "statistic": Statistic(statistic).value,
        "delta": int(delta),
        "alignment": "sim3_umeyama_scale",
        "scale": float(s),
        "units": {"rpe_trans": "ground-truth position units", "rpe_rot_deg": "degrees"},
        "num_pairs": int(err.shape[0]),
    }
