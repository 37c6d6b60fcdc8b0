"""Camera poses from predicted depth, and how far a trajectory is from the ground truth, in evo's
manner: the alignment is a named step, and every result says which one it used and its units.

* :func:`poses_from_depth`: PnP-RANSAC per adjacent pair on tracks, chained.
* :func:`ate`: camera-position error after Umeyama Sim(3) alignment of the estimate to GT.
* :func:`rpe`: relative pose error over ``delta`` frames, translation after scaling the estimate
  by the Sim(3) scale of the same Umeyama alignment, rotation in degrees.
"""
from __future__ import annotations

from enum import Enum
from typing import Any

import numpy as np

from depthsync_tasks.evaluation.alignment import as_float64
from depthsync_tasks.geometry import chain_relative_poses, relative_pose, relative_poses_pnp
from depthsync_tasks.geometry.alignment import umeyama
from depthsync_tasks.protocols import Tracks

__all__ = ["Statistic", "ate", "poses_from_depth", "rpe"]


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
    e = as_float64(est, "est", 3, "[T,4,4]")
    g = as_float64(gt, "gt", 3, "[T,4,4]")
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
