"""How close a camera estimator's cameras (``--cameras``) are to the input's ground-truth poses: what
``depthsync eval`` reports beside the depth metrics (``metrics.cameras``) and the camera benchmark's table
(``benchmarks/cameras/``).

Only the registered frames are compared; ATE after one similarity (Umeyama Sim(3)) fitted over them, RPE
between consecutive registered frames with the translation in that fit's scale (``poses.ate``, ``poses.rpe``).
The ground truth's own mean step per frame is given beside the RPE, since an error means little without
the motion it is an error of (a camera that moves millimetres a frame needs millimetre cameras).
"""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["camera_accuracy"]


def camera_accuracy(poses: Any, registered: Any, gt_poses: Any) -> dict[str, Any]:
    """ATE / RPE of ``poses [T,4,4]`` (camera-to-world; only the ``registered [T]`` frames are read)
    against ``gt_poses [T,4,4]``.

    Returns:
        ``{"frames", "registered", "compared", "ate" (RMSE, GT units), "rpe_trans" (RMSE, GT units),
        "rpe_rot_deg" (RMSE), "gt_step" (mean GT translation between the compared consecutive frames),
        "gt_path" (GT path length over them), "scale" (the Sim(3)'s)}``; the error figures are None with
        fewer than 3 registered frames with a finite ground truth (``"why"`` says so).
    """
    from depthsync_tasks.evaluation.poses import ate, rpe

    P = np.asarray(poses, dtype=np.float64)
    G = np.asarray(gt_poses, dtype=np.float64)
    reg = np.asarray(registered, dtype=bool)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or G.shape != P.shape or reg.shape != (P.shape[0],):
        raise ValueError(f"camera_accuracy: poses {P.shape} and gt_poses {G.shape} must both be [T,4,4] and "
                         f"registered [T], got registered {reg.shape}")
    use = reg & np.isfinite(P).all(axis=(1, 2)) & np.isfinite(G).all(axis=(1, 2))
    out: dict[str, Any] = {"frames": int(P.shape[0]), "registered": int(reg.sum()), "compared": int(use.sum()),
                           "ate": None, "rpe_trans": None, "rpe_rot_deg": None, "gt_step": None, "gt_path": None,
                           "scale": None}
    if use.sum() < 3:
        out["why"] = f"{int(use.sum())} registered frames with a ground-truth pose (at least 3 are needed)"
        return out
    e, g = P[use], G[use]
    try:
        a = ate(e, g)
        r = rpe(e, g, delta=1)
    except ValueError as exc:  # e.g. every registered camera at one place: no similarity to fit
        out["why"] = " ".join(str(exc).split())
        return out
    steps = np.linalg.norm(np.diff(g[:, :3, 3], axis=0), axis=1)
    out.update({"ate": float(a["ate"]), "rpe_trans": float(r["rpe_trans"]), "rpe_rot_deg": float(r["rpe_rot_deg"]),
                "gt_step": float(steps.mean()), "gt_path": float(steps.sum()), "scale": float(a["scale"])})
    return out
