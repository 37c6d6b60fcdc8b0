"""Rigid poses: inversion, relative poses, chaining, pair poses within a gap, and relative poses by
PnP-RANSAC on point tracks and depth (OpenCV; not differentiable). Conventions as in ``camera``:
camera-to-world ``[T,4,4]``; ``T_i_to_j`` maps points in camera ``i`` to camera ``j``. numpy or torch in,
the same kind out.
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch

from depthsync_tasks.geometry.camera import check_tensor, inside_image, pixels_to_points, sample_bilinear
from depthsync_tasks.protocols import Tracks


# ---------------------------------------------------------------------- poses
def _to_torch64(x: Any, name: str) -> tuple[torch.Tensor, bool]:
    if isinstance(x, torch.Tensor):
        t, was_numpy = x, False
    else:
        t, was_numpy = torch.as_tensor(np.asarray(x, dtype=np.float64)), True
    if t.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape [...,4,4], got {tuple(t.shape)}")
    return t, was_numpy


def _back(t: torch.Tensor, was_numpy: bool) -> Any:
    return t.detach().cpu().numpy() if was_numpy else t


def invert_pose(T: Any) -> Any:
    """Inverse of rigid transforms ``[...,4,4]`` (``R^T``, ``-R^T t``); numpy or torch in, same out."""
    t, was_numpy = _to_torch64(T, "T")
    R, tr = t[..., :3, :3], t[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ tr], dim=-1)
    bottom = torch.zeros_like(t[..., 3:, :])
    bottom[..., 0, 3] = 1.0
    return _back(torch.cat([top, bottom], dim=-2), was_numpy)


def relative_pose(c2w_i: Any, c2w_j: Any) -> Any:
    """``T_i_to_j = inv(c2w_j) @ c2w_i`` from camera-to-world poses ``[...,4,4]``."""
    a, was_numpy = _to_torch64(c2w_i, "c2w_i")
    b, _ = _to_torch64(c2w_j, "c2w_j")
    b = b.to(a)
    return _back(invert_pose(b) @ a, was_numpy)


def relative_poses_from_c2w(c2w: Any) -> Any:
    """Adjacent relative poses ``[T-1,4,4]`` (``T_i_to_(i+1)``) from camera-to-world ``[T,4,4]``."""
    t, was_numpy = _to_torch64(c2w, "c2w")
    if t.ndim != 3 or t.shape[0] < 2:
        raise ValueError(f"c2w must have shape [T,4,4] with T >= 2, got {tuple(t.shape)}")
    return _back(invert_pose(t[1:]) @ t[:-1], was_numpy)


def chain_relative_poses(rel: Any) -> Any:
    """Camera-to-world poses ``[T,4,4]`` (frame 0 = identity) from adjacent ``rel [T-1,4,4]``.

    ``rel[i] = T_i_to_(i+1)``, so ``c2w[i+1] = c2w[i] @ inv(rel[i])``.
    """
    t, was_numpy = _to_torch64(rel, "rel")
    if t.ndim != 3:
        raise ValueError(f"rel must have shape [T-1,4,4], got {tuple(t.shape)}")
    poses = [torch.eye(4, dtype=t.dtype, device=t.device)]
    inv = invert_pose(t)
    for k in range(t.shape[0]):
        poses.append(poses[-1] @ inv[k])
    return _back(torch.stack(poses), was_numpy)


def compose_pair_poses(rel: Any, ok: Any, max_gap: int) -> dict[tuple[int, int], Any]:
    """Relative poses of all ordered frame pairs ``(i, j)`` with ``0 < |i - j| <= max_gap``.

    Composes adjacent poses ``rel [T-1,4,4]`` (``T_k_to_(k+1)``): ``T_i_to_j = rel[j-1] @ ... @
    rel[i]`` for ``i < j`` and its inverse for ``i > j``. A pair is left out when any adjacent pose
    on its chain has ``ok[k] == False``. Returns ``{(i, j): T_i_to_j [4,4]}`` (same kind as rel).
    """
    t, was_numpy = _to_torch64(rel, "rel")
    okn = np.asarray(ok.detach().cpu() if isinstance(ok, torch.Tensor) else ok, dtype=bool).reshape(-1)
    if t.ndim != 3 or okn.shape[0] != t.shape[0]:
        raise ValueError(f"rel must be [T-1,4,4] and ok [T-1]; got {tuple(t.shape)} and {okn.shape}")
    if max_gap < 1:
        raise ValueError(f"max_gap must be >= 1, got {max_gap}")
    num_frames = t.shape[0] + 1
    out: dict[tuple[int, int], Any] = {}
    for i in range(num_frames):
        acc = torch.eye(4, dtype=t.dtype, device=t.device)
        for j in range(i + 1, min(i + max_gap, num_frames - 1) + 1):
            if not okn[j - 1]:
                break
            acc = t[j - 1] @ acc
            out[(i, j)] = _back(acc, was_numpy)
            out[(j, i)] = _back(invert_pose(acc), was_numpy)
    return dict(sorted(out.items()))


def relative_poses_pnp(
    depth: Any,
    tracks: Tracks,
    K: Any,
    reprojection_error: float = 2.0,
    iterations: int = 200,
    min_points: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """Adjacent relative poses from depth and point tracks with ``cv2.solvePnPRansac``.

    For each adjacent pair ``(i, i+1)``: tracks visible in both frames and inside frame ``i``
    give 3D points (``depth[i]`` sampled bilinearly at the tracked pixel, back-projected with
    ``K``) and their 2D pixels in frame ``i+1``; PnP-RANSAC (iterative refinement on the
    inliers, OpenCV's default) gives the pose of camera ``i+1`` relative to camera ``i``.

    Args:
        depth: ``[T,H,W]`` z-depth (tensor or array; detached, not differentiated).
        tracks: :class:`Tracks` with points ``[N,T,2]`` and ``visible [N,T]``.
        K: ``[3,3]``.
        reprojection_error: RANSAC inlier threshold in pixels.
        iterations: RANSAC iterations.
        min_points: fewest correspondences (and RANSAC inliers) for a pose to count as found.

    Returns:
        (rel ``[T-1,4,4]`` float64, ``rel[i] = T_i_to_(i+1)``; identity where not found,
        ok ``[T-1]`` bool).
    """
    d = depth.detach().cpu().to(torch.float64) if isinstance(depth, torch.Tensor) else torch.as_tensor(
        np.asarray(depth, dtype=np.float64)
    )
    check_tensor("depth", d, 3, "[T,H,W]")
    if not isinstance(tracks, Tracks):
        raise ValueError(f"tracks must be a Tracks instance, got {type(tracks).__name__}")
    T, H, W = d.shape
    if tracks.points.shape[1] != T:
        raise ValueError(
            f"tracks.points must be [N,T,2] with T={T} (the depth's frames), got {tracks.points.shape}"
        )
    Kn = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
    if Kn.shape != (3, 3):
        raise ValueError(f"K (intrinsics) must have shape [3,3], got {Kn.shape}")
    if min_points < 4:
        raise ValueError(f"min_points must be >= 4 (PnP needs 4 points), got {min_points}")
    pts = torch.as_tensor(np.asarray(tracks.points, dtype=np.float64))
    vis = np.asarray(tracks.visible, dtype=bool)
    rel = np.tile(np.eye(4), (max(T - 1, 0), 1, 1))
    ok = np.zeros(max(T - 1, 0), dtype=bool)
    for i in range(T - 1):
        xy_i, xy_j = pts[:, i], pts[:, i + 1]
        sel = vis[:, i] & vis[:, i + 1] & inside_image(xy_i, H, W).numpy()
        sel &= np.isfinite(xy_j.numpy()).all(axis=1)
        if sel.sum() < min_points:
            continue
        xy_sel = xy_i[torch.as_tensor(sel)]
        z = sample_bilinear(d[i : i + 1], xy_sel[None])[0]
        good = (z > 0) & torch.isfinite(z)
        if int(good.sum()) < min_points:
            continue
        obj = pixels_to_points(xy_sel[good], z[good], Kn).numpy()
        img = xy_j[torch.as_tensor(sel)][good].numpy()
        try:
            found, rvec, tvec, inliers = cv2.solvePnPRansac(
                obj.reshape(-1, 1, 3),
                img.reshape(-1, 1, 2),
                Kn,
                None,
                iterationsCount=int(iterations),
                reprojectionError=float(reprojection_error),
                flags=cv2.SOLVEPNP_ITERATIVE,
            )
        except cv2.error:
            continue
        if not found or inliers is None or len(inliers) < min_points:
            continue
        R, _ = cv2.Rodrigues(rvec)
        rel[i, :3, :3] = R
        rel[i, :3, 3] = tvec.reshape(3)
        ok[i] = bool(np.isfinite(rel[i]).all())
        if not ok[i]:
            rel[i] = np.eye(4)
    return rel, ok
