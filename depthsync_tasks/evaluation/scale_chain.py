"""How well a window's overlap with the previous window tells their relative scale, against the
ground truth: the figures behind "why scale guidance does or does not remove drift".

For every pair of consecutive windows ``k-1, k`` (their final values, the model's disparity before
stitching):

* the **true** relative scale ``a_k / a_(k-1)``, ``a_k`` the least-squares scale of window ``k``'s
  values to the ground-truth disparity over its frames;
* the scale the overlap gives, fitted as scale guidance fits it (window ``k``'s first overlap frames to
  window ``k-1``'s values of the same frames), by least squares (``lstsq``, the paper's) and by the
  symmetric fit (``symmetric``), and their log errors against the true one;
* the correlation of the two windows' values on the overlap (1: they agree up to an affine map).

Chained over the video the fitted scales multiply: ``*_chain_final`` and ``*_chain_max_abs`` are the
log of the product of fitted over true relative scales (0 for a perfect fit), whose spread is the
drift that chained alignment adds."""
from __future__ import annotations

import numpy as np

from depthsync_tasks.geometry.alignment import fit_scale_shift


def _fit(pred: np.ndarray, target: np.ndarray, method: str) -> tuple[float, float]:
    s, t = fit_scale_shift(pred.astype(np.float64), target.astype(np.float64), method=method)
    return float(s), float(t)


def analyse_windows(windows: list[tuple[int, int, np.ndarray]], gt_depth: np.ndarray) -> dict:
    """``windows``: (start, end, values ``[end-start,H,W]``) in order; ``gt_depth [T,H,W]`` (0: none).
    Returns the per-pair figures and their summary (see the module docstring)."""
    pairs = []
    a_prev = None
    for k, (s, e, v) in enumerate(windows):
        g = gt_depth[s:e]
        valid = g > 0
        a_k, _ = _fit(v[valid], 1.0 / g[valid], "lstsq")
        if k > 0:
            ps, pe, pv = windows[k - 1]
            n = pe - s
            prev_ov, cur_ov = pv[s - ps :], v[:n]
            r = float(np.corrcoef(cur_ov.ravel(), prev_ov.ravel())[0, 1])
            true = a_k / a_prev if a_prev else float("nan")
            row = {"window": k, "overlap": int(n), "corr": r, "true_scale": true, "gt_scale": a_k}
            for m in ("lstsq", "symmetric"):
                fs, _ = _fit(cur_ov.ravel(), prev_ov.ravel(), m)
                row[f"{m}_scale"] = fs
                row[f"{m}_log_error"] = float(np.log(abs(fs) / abs(true))) if fs * true > 0 else float("inf")
            pairs.append(row)
        a_prev = a_k
    out: dict = {"pairs": pairs}
    if pairs:
        corr = np.array([p["corr"] for p in pairs])
        out["corr_median"] = float(np.median(corr))
        out["corr_below_0.5"] = float(np.mean(corr < 0.5))
        out["true_log_scale_std"] = float(np.std(np.log(np.abs([p["gt_scale"] for p in pairs]))))
        for m in ("lstsq", "symmetric"):
            err = np.array([p[f"{m}_log_error"] for p in pairs])
            fin = np.isfinite(err)
            out[f"{m}_median_abs_log_error"] = float(np.median(np.abs(err[fin]))) if fin.any() else float("nan")
            out[f"{m}_sign_flips"] = int((~fin).sum())
            chain = np.cumsum(np.where(fin, err, 0.0))
            out[f"{m}_chain_final"] = float(chain[-1])
            out[f"{m}_chain_max_abs"] = float(np.max(np.abs(chain)))
    return out
