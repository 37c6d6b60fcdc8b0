"""Evaluation with memory flat in video length: the numbers of ``metrics`` from frame readers.

``metrics.evaluate_depth``, ``consistency``, ``mfc`` and the evaluate task's PnP poses take whole
``[T,H,W]`` arrays. :func:`evaluate_streaming` gives the same result (up to float rounding) from
``read_pred(a, b)`` / ``read_gt(a, b)`` (frames ``[a:b]``), holding one chunk or one window at a time:

1. **scan** (chunks): the valid pixels (``alignment.valid_mask``), the largest valid GT and the
   centred moments of (disparity, 1/GT), merged chunk to chunk: the global least-squares scale and
   shift of ``alignment.align_disparity_global`` (``lstsq_scale_shift``'s closed form and checks, the
   same error messages), and what ``metrics.consistency``'s constant-prediction fallback needs.
2. **aligned pass** (chunks): each chunk's aligned depth (``alignment.aligned_depth``); AbsRel /
   delta1 as sums (``metrics.ErrorSums``), ``metrics.frame_scales`` and ``metrics.frame_correlation``
   per frame, and MFC pairs (``metrics.mfc_pair_sums`` under GT poses; the last frames are carried
   to the next chunk).
3. **windows**: each window read once: the per-window alignment (``metrics.fit_window`` into a
   ``metrics.WindowTally``, as ``evaluate_depth`` does) and PnP-RANSAC on the globally aligned window
   depth (``geometry.relative_poses_pnp``), chained into poses for ATE / RPE (``evaluation.poses``).

The results are assembled by the same functions as the in-memory ones (``metrics.depth_summary``,
``consistency_summary``, ``mfc_summary``), so only the order of float64 additions differs.
Readers may return any array-like (numpy, torch, zarr slices).
"""
from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch

from depthsync_tasks.evaluation.alignment import aligned_depth, as_float64, constant_depth, to_disparity, valid_mask
from depthsync_tasks.evaluation.metrics import (
    ErrorSums,
    WindowTally,
    check_windows,
    consistency_summary,
    depth_summary,
    fit_window,
    frame_correlation,
    frame_scales,
    mfc_pair_sums,
    mfc_poses,
    mfc_summary,
)
from depthsync_tasks.evaluation.poses import ate, rpe
from depthsync_tasks.geometry import chain_relative_poses, relative_pose, relative_poses_pnp
from depthsync_tasks.protocols import Tracks

__all__ = ["GlobalScan", "consistency_streaming", "evaluate_streaming", "scan_global"]

#: ``read(a, b)`` -> frames ``[a:b]`` as ``[b-a,H,W]``
Reader = Callable[[int, int], Any]


def _chunks(T: int, chunk: int) -> Iterator[tuple[int, int]]:
    if int(chunk) < 1:
        raise ValueError(f"chunk must be >= 1 frame, got {chunk}")
    for a in range(0, T, int(chunk)):
        yield a, min(a + int(chunk), T)


def _read_pair(read_pred: Reader, read_gt: Reader, a: int, b: int, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames ``[a:b]`` of prediction and GT as float64 ``[b-a,H,W]``, ``alignment.check_pair``'s errors."""
    p = as_float64(read_pred(a, b), "pred", 3, "[T,H,W]")
    g = as_float64(read_gt(a, b), "gt_depth", 3, "[T,H,W]")
    for name, x in (("pred", p), ("gt_depth", g)):
        if x.shape[0] != b - a:
            raise ValueError(f"{name}: frames [{a}:{b}] of {T} read as {x.shape[0]} frames, expected {b - a}")
    if p.shape != g.shape:
        shapes = f"pred {(T,) + p.shape[1:]} and gt_depth {(T,) + g.shape[1:]}"
        raise ValueError(f"{shapes} must have the same shape [T,H,W]")
    return p, g


class _Moments:
    """Count, means and centred second moments of pairs ``(x, y)``, merged batch by batch (Chan et
    al.'s parallel update, stable however the mean sits against the spread), on values shifted by
    the first pair seen (so that a constant ``x`` has variance exactly 0), and ``sum x^2``."""

    def __init__(self) -> None:
        self.n = 0
        self.kx = self.ky = None
        self.mx = self.my = self.sxx = self.sxy = self.sqx = 0.0

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        k = int(x.size)
        if k == 0:
            return
        if self.kx is None:
            self.kx, self.ky = float(x[0]), float(y[0])
        self.sqx += float((x * x).sum())
        x, y = x - self.kx, y - self.ky
        mx, my = float(x.mean()), float(y.mean())
        xc, yc = x - mx, y - my
        n = self.n + k
        dx, dy = mx - self.mx, my - self.my
        w = self.n * k / n
        self.sxx += float((xc * xc).sum()) + dx * dx * w
        self.sxy += float((xc * yc).sum()) + dx * dy * w
        self.mx += dx * k / n
        self.my += dy * k / n
        self.n = n

    @property
    def means(self) -> tuple[float, float]:
        return self.kx + self.mx, self.ky + self.my


class GlobalScan:
    """What one pass over the video gives: ``valid_pixels``, ``max_depth`` (largest valid GT),
    ``scale``/``shift`` of the global disparity alignment or the ``error`` that
    ``align_disparity_global`` would raise, and for ``consistency``'s constant-prediction fallback
    ``level`` (mean of 1/GT over the valid pixels) and ``disp_range`` (max - min of the predicted
    disparity over them; NaN propagates as in ``np.ptp``)."""

    def __init__(self) -> None:
        self.valid_pixels, self.level_sum, self.moments = 0, 0.0, _Moments()
        self.max_depth = self.scale = self.shift = self.dmin = self.dmax = None
        self.error: ValueError | None = None  # what align_disparity_global would raise
        self.space_error: ValueError | None = None  # to_disparity's (raised after the count check)

    @property
    def level(self) -> float:
        return self.level_sum / self.valid_pixels

    @property
    def disp_range(self) -> float:
        return float(self.dmax - self.dmin) if self.dmin is not None else float("nan")

    def align(self, p: np.ndarray, valid: np.ndarray, pred_space: str) -> np.ndarray:
        """Aligned depth ``[t,H,W]`` float64 of prediction frames ``p``, formed as
        ``align_disparity_global`` forms it from its scale, shift and ``max_depth``."""
        return aligned_depth(to_disparity(p, valid, pred_space), self.scale, self.shift, self.max_depth)


def scan_global(read_pred: Reader, read_gt: Reader, T: int, pred_space: str = "disparity",
                chunk: int = 64) -> GlobalScan:
    """Pass 1 (see the module docstring): the global alignment of frames ``[0:T]`` in chunks."""
    st = GlobalScan()
    for a, b in _chunks(T, chunk):
        p, g = _read_pair(read_pred, read_gt, a, b, T)
        valid = valid_mask(g, p, None, None)
        k = int(valid.sum())
        st.valid_pixels += k
        if k:
            gv = g[valid]
            top = float(gv.max())
            st.max_depth = top if st.max_depth is None else max(st.max_depth, top)
            st.level_sum += float((1.0 / gv).sum())
        if st.space_error is not None:
            continue
        try:
            disp = to_disparity(p, valid, pred_space)
        except ValueError as exc:  # raised after the count check, as align_disparity_global does
            st.space_error = exc
            continue
        if k:
            dv = disp[valid]
            lo, hi = np.min(dv), np.max(dv)
            st.dmin = lo if st.dmin is None else np.minimum(st.dmin, lo)
            st.dmax = hi if st.dmax is None else np.maximum(st.dmax, hi)
        target = 1.0 / np.where(valid, g, 1.0)
        sel = valid & np.isfinite(disp) & np.isfinite(target)  # lstsq_scale_shift's selection
        st.moments.add(disp[sel], target[sel])
    try:
        st.scale, st.shift = _fit(st)
    except ValueError as exc:
        st.error = exc
    return st


def _fit(st: GlobalScan) -> tuple[float, float]:
    """``align_disparity_global``'s checks and ``lstsq_scale_shift``'s closed form from the moments."""
    n = st.valid_pixels
    if n < 2:
        raise ValueError(f"align_disparity_global: needs at least 2 valid ground-truth pixels, got {n}")
    if st.space_error is not None:
        raise st.space_error
    m = st.moments
    if m.n < 2:
        raise ValueError(f"align_disparity_global: lstsq_scale_shift: needs at least 2 valid pixels, got {m.n}")
    var, ref = m.sxx / m.n, m.sqx / m.n
    if var <= 1e-12 * max(ref, 1e-300):
        raise ValueError(
            f"align_disparity_global: lstsq_scale_shift: pred is constant over the {m.n} valid pixels "
            f"(variance {var:.3g}); a scale and shift cannot be fitted"
        )
    s = (m.sxy / m.n) / var
    mx, my = m.means
    return float(s), float(my - s * mx)


# ---------------------------------------------------------------------- accumulators of pass 2
class _Depth(ErrorSums):
    """AbsRel and delta1 of the globally aligned depth, chunk by chunk."""

    def add(self, a: int, p: np.ndarray, g: np.ndarray, valid: np.ndarray, aligned: np.ndarray) -> None:
        super().add(aligned[valid], g[valid])


class _Consistency:
    """``metrics.consistency`` frame by frame: ``frame_scales`` and the disparity correlation."""

    def __init__(self, pred_space: str, sign: float) -> None:
        self.pred_space, self.sign = pred_space, sign
        self.scales: list[np.ndarray] = []
        self.rs: list[float] = []
        self.flat = 0

    def add(self, a: int, p: np.ndarray, g: np.ndarray, valid: np.ndarray, aligned: np.ndarray) -> None:
        self.scales.append(frame_scales(aligned, g, valid))
        disp = to_disparity(p, valid, self.pred_space) * self.sign
        for i in range(p.shape[0]):
            r = frame_correlation(disp[i], g[i], valid[i])
            if r is not None:
                self.rs.append(r[0])
                self.flat += int(r[1])

    def result(self) -> dict[str, Any]:
        return consistency_summary(np.concatenate(self.scales) if self.scales else np.zeros(0), self.rs, self.flat)


class _MFC:
    """``metrics.mfc`` over chunks: pairs ``(j - g, j)`` of each chunk's frames ``j``, the last
    ``max_gap`` frames carried from the previous chunk. A ``ValueError`` is kept and raised by
    :meth:`result` (the other metrics go on)."""

    def __init__(self, poses: Any, K: Any, T: int, max_gap: int = 1) -> None:
        self.K, self.T, self.max_gap = K, T, int(max_gap)
        self.rel, self.abs, self.count, self.pairs = 0.0, 0.0, 0, 0
        self.carry: torch.Tensor | None = None  # the last max_gap frames read
        self.error: ValueError | None = None
        try:
            self.P = mfc_poses(poses, T, self.max_gap)
        except ValueError as exc:
            self.error = exc

    def add(self, a: int, p: np.ndarray, g: np.ndarray, valid: np.ndarray, aligned: np.ndarray) -> None:
        """Frames ``[a : a + len(aligned)]`` of the aligned depth, as float32 (the evaluate task
        hands ``mfc`` the aligned depth as float32)."""
        if self.error is not None:
            return
        d = torch.as_tensor(as_float64(aligned.astype(np.float32), "depth_pred_aligned", 3, "[T,H,W]"))
        if not bool((d > 0).all()):
            self.error = ValueError("depth_pred_aligned must be positive everywhere (align and clip it first)")
            return
        buf = d if self.carry is None else torch.cat([self.carry, d])
        off = a - (0 if self.carry is None else self.carry.shape[0])  # frame index of buf[0]
        b = a + d.shape[0]
        for gap in range(1, min(self.max_gap, self.T - 1) + 1):
            if max(a, gap) >= b:
                continue
            jj = torch.arange(max(a, gap), b)
            ii = jj - gap
            r, s, n = mfc_pair_sums(buf[jj - off], buf[ii - off], relative_pose(self.P[jj], self.P[ii]), self.K)
            self.rel += r
            self.abs += s
            self.count += n
            self.pairs += int(jj.numel())
        self.carry = buf[-self.max_gap:].clone()

    def result(self) -> dict[str, Any]:
        if self.error is not None:
            raise self.error
        return mfc_summary(self.rel, self.abs, self.count, self.max_gap, self.pairs)


def _aligned_pass(read_pred: Reader, read_gt: Reader, T: int, chunk: int, st: GlobalScan, align: Callable,
                  parts: Sequence[Any]) -> None:
    """Pass 2: every chunk's frames, validity (``max_depth`` applied) and aligned depth to ``parts``."""
    for a, b in _chunks(T, chunk):
        p, g = _read_pair(read_pred, read_gt, a, b, T)
        valid = valid_mask(g, p, None, st.max_depth)
        aligned = align(p, valid)
        for part in parts:
            part.add(a, p, g, valid, aligned)


def _error(exc: ValueError) -> dict[str, str]:
    return {"error": " ".join(str(exc).split())}


def consistency_streaming(read_pred: Reader, read_gt: Reader, T: int, *, pred_space: str = "disparity",
                          chunk: int = 64) -> dict[str, Any]:
    """``metrics.consistency(pred, gt, pred_space)`` of frames ``[0:T]`` read in chunks, with its
    fallback for a constant prediction (aligned to the constant ``1 / mean(1 / GT)``)."""
    st = scan_global(read_pred, read_gt, T, pred_space, chunk)
    sign = 1.0
    align = lambda p, valid: st.align(p, valid, pred_space)  # noqa: E731
    if st.error is not None:
        if st.valid_pixels >= 2 and st.space_error is not None:
            raise st.space_error
        if st.valid_pixels < 2 or st.disp_range > 0:
            raise st.error
        md = st.max_depth
        level = constant_depth(st.level, md)
        align = lambda p, valid: np.full(p.shape, level)  # noqa: E731
    elif st.scale < 0:
        sign = -1.0
    cons = _Consistency(pred_space, sign)
    _aligned_pass(read_pred, read_gt, T, chunk, st, align, [cons])
    return cons.result()


def evaluate_streaming(
    read_pred: Reader, read_gt: Reader, T: int, *, pred_space: str = "disparity",
    windows: Sequence[tuple[int, int]] | None = None, chunk: int = 64, poses_gt: Any = None, K: Any = None,
    read_tracks: Callable[[int], Tracks] | None = None, pnp: tuple[float, int, int] = (2.0, 200, 12),
    mfc_max_gap: int = 1,
) -> dict[str, Any]:
    """The evaluate task's metrics of frames ``[0:T]``, read in chunks of ``chunk`` frames.

    Args:
        read_pred: ``read_pred(a, b)`` -> prediction frames ``[a:b]``, ``[b-a,H,W]`` (``pred_space``).
        read_gt: ``read_gt(a, b)`` -> ground-truth depth frames ``[a:b]``, ``[b-a,H,W]``.
        T: frames to evaluate (the prediction's frame count).
        windows: ``[(start, end), ...]`` half-open ranges for the per-window alignment (and PnP).
        poses_gt: camera-to-world ``[T,4,4]``; with it (and ``T >= 3``) the ``video`` part: MFC
            of the globally aligned depth.
        K: ``[3,3]`` intrinsics (needed with ``poses_gt``).
        read_tracks: ``read_tracks(i)`` -> window ``i``'s :class:`Tracks` ``[N,end-start,2]``; with
            it (and ``poses_gt``) poses from PnP-RANSAC per adjacent pair inside each window (the
            first window holding a pair gives it), chained, and their ATE / RPE.
        pnp: ``(reprojection_error, iterations, min_points)`` of ``relative_poses_pnp``.
        mfc_max_gap: ``metrics.mfc``'s ``max_gap`` (the task's: 1, consecutive pairs).

    Returns:
        ``{"depth": evaluate_depth(...), "consistency": consistency(...) or {"error"}, "video":
        {"mfc", "poses", "ate", "rpe"}}`` (``video`` only with poses and ``T >= 3``, its parts
        ``{"error"}`` where they cannot be computed): the in-memory functions' values on the whole
        arrays, up to float rounding.

    Raises:
        ValueError: as ``metrics.evaluate_depth`` (no valid pixels, a constant prediction, bad
            windows, shapes), or ``K`` missing with ``poses_gt``.
    """
    T = int(T)
    st = scan_global(read_pred, read_gt, T, pred_space, chunk)
    if st.error is not None:
        raise st.error
    wins = check_windows(windows, T) if windows is not None else None  # after the fit, as evaluate_depth
    video = poses_gt is not None and T >= 3
    if video and K is None:
        raise ValueError("K (intrinsics [3,3]) is needed with poses_gt")
    align = lambda p, valid: st.align(p, valid, pred_space)  # noqa: E731
    depth, cons = _Depth(), _Consistency(pred_space, 1.0 if st.scale >= 0 else -1.0)
    mfc = _MFC(poses_gt, K, T, mfc_max_gap) if video else None
    _aligned_pass(read_pred, read_gt, T, chunk, st, align, [depth, cons] + ([mfc] if mfc else []))
    params = {"scale": st.scale, "shift": st.shift, "max_depth": st.max_depth, "valid_pixels": st.valid_pixels}
    result: dict[str, Any] = {"depth": depth_summary(pred_space, depth.abs_rel, depth.delta1, params)}
    poses = _windows_pass(read_pred, read_gt, T, st, pred_space, wins, result["depth"],
                          read_tracks if video else None, K, pnp)
    try:  # consistency a flat prediction cannot win (MFC can be won by one), beside MFC
        result["consistency"] = cons.result()
    except ValueError as exc:  # degenerate input: recorded, the video still completes
        result["consistency"] = _error(exc)
    if video:
        out: dict[str, Any] = {}
        try:
            out["mfc"] = mfc.result()
        except ValueError as exc:  # degenerate input: recorded, the video still completes
            out["mfc"] = _error(exc)
        if poses is not None:
            est, found = poses
            out["poses"] = {"source": "PnP-RANSAC on tracks and the globally aligned predicted depth, chained",
                            "pairs_found": found, "pairs": int(T - 1)}
            for name, fn in (("ate", ate), ("rpe", rpe)):
                try:
                    out[name] = fn(est, poses_gt)
                except ValueError as exc:  # e.g. no pose found: the trajectory is a point
                    out[name] = _error(exc)
        result["video"] = out
    return result


def _windows_pass(read_pred: Reader, read_gt: Reader, T: int, st: GlobalScan, pred_space: str,
                  wins: list[tuple[int, int]] | None, depth: dict[str, Any], read_tracks: Callable | None,
                  K: Any, pnp: tuple[float, int, int]) -> tuple[np.ndarray, int] | None:
    """Pass 3: ``evaluate_depth``'s per-window alignment into ``depth["per_window"]`` and, with
    ``read_tracks``, the chained PnP poses ``([T,4,4], pairs found)``, one read of each window."""
    md = st.max_depth
    tally = WindowTally()
    rel = np.tile(np.eye(4), (max(T - 1, 0), 1, 1))
    have = np.zeros(max(T - 1, 0), bool)
    for i, (s, e) in enumerate(wins or []):
        p, g = _read_pair(read_pred, read_gt, s, e, T)
        vw = valid_mask(g, p, None, md)
        tally.add(fit_window(p, g, vw, pred_space, md), g, vw)
        if read_tracks is not None and e - s >= 2:
            aligned = st.align(p, vw, pred_space).astype(np.float32)
            r_, ok = relative_poses_pnp(aligned, read_tracks(i), K, *pnp)
            r_, ok = np.asarray(r_), np.asarray(ok, bool)
            for j in range(e - s - 1):
                if not have[s + j] and ok[j]:
                    rel[s + j], have[s + j] = r_[j], True
    if wins is not None:
        depth["per_window"] = tally.result(wins)
    if read_tracks is None:
        return None
    return np.asarray(chain_relative_poses(rel)), int(have.sum())
