"""Sparse structure from known cameras: triangulated point tracks and per-frame anchoring of
affine-invariant disparity to them.

* :func:`triangulate_tracks` -- linear (DLT) triangulation of every track over all the frames it is
  visible in, given world-to-camera poses, kept only where it is well conditioned (enough views,
  enough parallax, in front of every camera, small reprojection error).
* :func:`anchor_values` -- fits each frame's predicted disparity (or depth) to the inverse depths
  (depths) of the triangulated points it sees (one scale and shift per frame, robust to outliers,
  optionally smoothed over neighbouring frames), so that all frames share the reconstruction's one
  scale.

This is how the drift *inside* a window can be measured against what known cameras give
(``benchmarks/studies/small_model_diagnose/``): the points' inverse depths are consistent
across frames up to one global scale, whatever the depth model predicts. Conventions as in
:mod:`depthsync_tasks.geometry`: pixels (x, y) with centres at integers, ``K [3,3]``, poses here
**world-to-camera** ``[T,4,4]``.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from depthsync_tasks.geometry.alignment import lstsq_scale_shift
from depthsync_tasks.geometry.camera import sample_bilinear

__all__ = ["triangulate_tracks", "anchor_values", "parallax_ratio"]


def check_tracks(points: Any, visible: Any, T: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=np.float64)
    vis = np.asarray(visible, dtype=bool)
    if pts.ndim != 3 or pts.shape[2] != 2:
        raise ValueError(f"points must be [N,T,2] pixel coordinates, got shape {pts.shape}")
    if vis.shape != pts.shape[:2]:
        raise ValueError(f"visible must be [N,T] = {pts.shape[:2]} (as points), got shape {vis.shape}")
    if T is not None and pts.shape[1] != T:
        raise ValueError(f"points must have T={T} frames (as the poses / disparity), got {pts.shape[1]}")
    return pts, vis & np.isfinite(pts).all(axis=2)


def check_intrinsics(K: Any) -> np.ndarray:
    Kn = np.asarray(K, dtype=np.float64)
    if Kn.shape != (3, 3) or not np.isfinite(Kn).all() or Kn[0, 0] <= 0 or Kn[1, 1] <= 0:
        raise ValueError(f"K (intrinsics) must be a finite [3,3] matrix with positive focal lengths, got {Kn.tolist()}")
    return Kn


def triangulate_tracks(
    points: Any,
    visible: Any,
    K: Any,
    w2c: Any,
    min_views: int = 3,
    min_parallax_deg: float = 2.0,
    max_reprojection: float = 1.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate point tracks with known cameras.

    Args:
        points: ``[N,T,2]`` tracked pixels (x, y).
        visible: ``[N,T]`` bool.
        K: ``[3,3]`` intrinsics.
        w2c: ``[T,4,4]`` world-to-camera poses (any world frame and scale).
        min_views: fewest frames a track must be visible in.
        min_parallax_deg: smallest angle between the rays of the track's first and last views.
        max_reprojection: largest reprojection error (pixels) allowed in any visible view.

    Returns:
        (X ``[N,3]`` world points, ok ``[N]`` bool: triangulated and kept). ``X`` is 0 where not ok.
    """
    P = np.asarray(w2c, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or not np.isfinite(P).all():
        raise ValueError(f"w2c must be finite [T,4,4] world-to-camera poses, got shape {P.shape}")
    T = P.shape[0]
    pts, vis = check_tracks(points, visible, T)
    Kn = check_intrinsics(K)
    if min_views < 2:
        raise ValueError(f"min_views must be >= 2 (a point needs two rays), got {min_views}")
    N = pts.shape[0]
    X = np.zeros((N, 3))
    ok = np.zeros(N, dtype=bool)
    if N == 0:
        return X, ok
    # normalised image coordinates, so the DLT system is well conditioned
    xn = (pts - Kn[:2, 2]) / np.array([Kn[0, 0], Kn[1, 1]])
    Rt = P[:, :3, :]  # [T,3,4]
    w = vis.astype(np.float64)[..., None]  # rows of invisible views are zero: no effect on the null space
    A = np.concatenate([
        (xn[..., 0:1] * Rt[None, :, 2, :] - Rt[None, :, 0, :]) * w,
        (xn[..., 1:2] * Rt[None, :, 2, :] - Rt[None, :, 1, :]) * w,
    ], axis=1)  # [N,2T,4]
    enough = vis.sum(1) >= min_views
    if not enough.any():
        return X, ok
    _, _, Vt = np.linalg.svd(A[enough], full_matrices=False)
    Xh = Vt[:, -1, :]
    good_h = np.abs(Xh[:, 3]) > 1e-12
    Xw = np.zeros((len(Xh), 3))
    Xw[good_h] = Xh[good_h, :3] / Xh[good_h, 3:4]
    idx = np.nonzero(enough)[0]
    # checks in every visible view: in front, reprojection error
    Xc = np.einsum("tij,nj->nti", P[:, :3, :3], Xw) + P[None, :, :3, 3]  # [n,T,3]
    v = vis[idx]
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([Kn[0, 0] * Xc[..., 0] / z + Kn[0, 2], Kn[1, 1] * Xc[..., 1] / z + Kn[1, 2]], -1)
        err = np.linalg.norm(uv - pts[idx], axis=-1)
    front = np.where(v, z > 1e-9, True).all(1)
    small = np.where(v, err <= max_reprojection, True).all(1)
    # parallax between the first and last views' rays
    first = np.argmax(v, axis=1)
    last = v.shape[1] - 1 - np.argmax(v[:, ::-1], axis=1)
    centres = -np.einsum("tji,tj->ti", P[:, :3, :3], P[:, :3, 3])  # camera centres in the world
    r1 = Xw - centres[first]
    r2 = Xw - centres[last]
    cosang = (r1 * r2).sum(1) / np.maximum(np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1), 1e-300)
    parallax = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    keep = good_h & front & small & (parallax >= min_parallax_deg) & np.isfinite(Xw).all(1)
    X[idx[keep]] = Xw[keep]
    ok[idx[keep]] = True
    return X, ok


def _fit_toward(p: np.ndarray, y: np.ndarray, prior: tuple[float, float], prior_points: float) -> tuple[float, float]:
    """Least squares ``a p + b ~ y`` (the minimum-norm solution where ``p`` is constant), pulled toward
    ``prior`` by ``prior_points`` pseudo points on it at the 10th, 50th and 90th percentiles of ``p``."""
    A = np.stack([p, np.ones_like(p)], 1)
    rhs = y
    if prior_points > 0:
        q = np.percentile(p, [10, 50, 90])
        sw = np.sqrt(prior_points / 3.0)
        A = np.concatenate([A, sw * np.stack([q, np.ones(3)], 1)])
        rhs = np.concatenate([y, sw * (prior[0] * q + prior[1])])
    (a, b), *_ = np.linalg.lstsq(A, rhs, rcond=None)
    return float(a), float(b)


def parallax_ratio(w2c: Any, X: Any, ok: Any, visible: Any) -> tuple[float, dict[str, float]]:
    """How much a window's cameras move against how much they turn: the path length of the camera
    centres over the median depth of the triangulated points (the translation's parallax, in radians),
    divided by the cameras' total rotation (radians, frame to frame). Scale-free, so it reads the same
    for the input's poses and for an odometry's. A camera that only turns scores 0, one that only moves
    ``inf``.

    Args:
        w2c: ``[T,4,4]`` world-to-camera poses; rows with a non-finite entry are frames without a pose
            (steps are taken between consecutive posed frames).
        X, ok: :func:`triangulate_tracks`' result (``[N,3]``, ``[N]``).
        visible: ``[N,T]`` bool, which frames see which track.

    Returns:
        (the ratio, info: ``path`` (in the poses' units), ``rotation_deg``, ``median_depth``); NaN when
        fewer than two frames are posed or no triangulated point is in front of a posed camera.
    """
    P = np.asarray(w2c, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"w2c must be [T,4,4] world-to-camera poses, got shape {P.shape}")
    Xw = np.asarray(X, dtype=np.float64)
    okv = np.asarray(ok, dtype=bool)
    vis = np.asarray(visible, dtype=bool)
    if Xw.ndim != 2 or Xw.shape[1] != 3 or okv.shape != (Xw.shape[0],) or vis.shape != (Xw.shape[0], P.shape[0]):
        raise ValueError(f"X must be [N,3], ok [N] and visible [N,T] with T={P.shape[0]}, got {Xw.shape}, "
                         f"{okv.shape} and {vis.shape}")
    posed = np.nonzero(np.isfinite(P).all(axis=(1, 2)))[0]
    nan = (float("nan"), {"path": float("nan"), "rotation_deg": float("nan"), "median_depth": float("nan")})
    if len(posed) < 2:
        return nan
    R, t = P[posed, :3, :3], P[posed, :3, 3]
    centres = -np.einsum("tji,tj->ti", R, t)  # c = -R^T t
    path = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum())
    rel = np.einsum("tij,tkj->tik", R[1:], R[:-1])  # R_{t+1} R_t^T
    rotation = float(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)).sum())
    z = [(Xw[okv & vis[:, t]] @ P[t, :3, :3].T + P[t, :3, 3])[:, 2] for t in posed]
    z = np.concatenate(z) if z else np.zeros(0)
    z = z[z > 0]
    if z.size == 0:
        return nan
    zm = float(np.median(z))
    ratio = (path / zm) / rotation if rotation > 0 else float("inf")
    return float(ratio), {"path": path, "rotation_deg": float(np.degrees(rotation)), "median_depth": zm}


def anchor_values(
    disparity: Any,
    points: Any,
    visible: Any,
    K: Any,
    w2c: Any,
    X: Any,
    ok: Any,
    min_points: int = 8,
    prior_points: float = 0.0,
    space: str = "disparity",
    smooth_frames: float = 0.0,
    edge_frames: int = 0,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Fit each frame's disparity (depth) to the inverse depths (depths) of the triangulated points
    it sees.

    Args:
        disparity: ``[T,H,W]`` predicted (affine-invariant) disparity, or depth for ``space="depth"``.
        points, visible: the tracks (``[N,T,2]``, ``[N,T]``) that were triangulated.
        K, w2c: the cameras the tracks were triangulated with.
        X, ok: :func:`triangulate_tracks`' result.
        min_points: a frame seeing fewer points takes its scale and shift by linear interpolation
            between the nearest anchored frames.
        prior_points: weight (in points) pulling every frame's fit toward the window's single fit.
        space: ``"disparity"`` (targets ``1 / z``) or ``"depth"`` (targets ``z``).
        smooth_frames: each frame's scale and shift become the mean of the fitted frames' around it,
            weighted by their points and a Gaussian of this many frames (standard deviation); 0: each
            frame's own fit.
        edge_frames: frames before the first fitted frame (after the last) take one fit pooled over the
            points of the first (last) this many fitted frames, instead of the edge frame's own; 0: the
            edge frame's (smoothed) fit.

    Returns:
        (anchored ``[T,H,W]`` float64: ``a_t * disparity_t + b_t`` in the reconstruction's inverse
        depth (depth) units, info: ``scale [T]``, ``shift [T]``, ``points [T]``, ``anchored_frames``,
        ``window_fit`` (one fit over every frame's points), ``ends`` (with ``edge_frames``, the two
        pooled ``(scale, shift)`` fits, first then last; else empty)). Raises ``ValueError`` when no
        frame sees ``min_points`` triangulated points.
    """
    if space not in ("disparity", "depth"):
        raise ValueError(f"space must be 'disparity' or 'depth', got {space!r}")
    d = np.asarray(disparity, dtype=np.float64)
    if d.ndim != 3 or not np.isfinite(d).all():
        raise ValueError(f"disparity must be a finite [T,H,W] array, got shape {d.shape}")
    T = d.shape[0]
    pts, vis = check_tracks(points, visible, T)
    P = np.asarray(w2c, dtype=np.float64)
    if P.shape != (T, 4, 4):
        raise ValueError(f"w2c must be [T,4,4] with T={T}, got shape {P.shape}")
    Xw = np.asarray(X, dtype=np.float64)
    okv = np.asarray(ok, dtype=bool)
    if Xw.shape != (pts.shape[0], 3) or okv.shape != (pts.shape[0],):
        raise ValueError(f"X must be [N,3] and ok [N] with N={pts.shape[0]} (the tracks), "
                         f"got {Xw.shape} and {okv.shape}")
    check_intrinsics(K)
    samples: list[tuple[np.ndarray, np.ndarray] | None] = []
    for t in range(T):
        sel = okv & vis[:, t]
        if not sel.any():
            samples.append(None)
            continue
        z = (Xw[sel] @ P[t, :3, :3].T + P[t, :3, 3])[:, 2]
        front = z > 1e-9
        if not front.any():
            samples.append(None)
            continue
        zf = z[front]
        p = sample_bilinear(torch.from_numpy(d[t : t + 1]), torch.from_numpy(pts[sel, t][front])[None])[0].numpy()
        samples.append((p, 1.0 / zf if space == "disparity" else zf))
    have = [s for s in samples if s is not None]
    if not have:
        raise ValueError("no frame sees a triangulated point: nothing to anchor the disparity to")
    if max(len(s[0]) for s in have) < min_points:
        raise ValueError(f"no frame sees {min_points} triangulated points (at most {max(len(s[0]) for s in have)}): "
                         "too few to anchor the disparity to")
    gp = np.concatenate([s[0] for s in have])
    gy = np.concatenate([s[1] for s in have])
    g = lstsq_scale_shift(gp, gy)  # ValueError when the disparity is constant over every point
    counts = np.array([0 if s is None else len(s[0]) for s in samples])
    scale, shift = np.full(T, np.nan), np.full(T, np.nan)
    for t, s in enumerate(samples):
        if s is None or len(s[0]) < min_points:
            continue
        p, y = s
        keep = np.ones(len(p), bool)
        for _ in range(2):  # fit, drop the frame's outliers against its fit, fit again
            a, b = _fit_toward(p[keep], y[keep], g, prior_points)
            res = a * p + b - y
            med = np.median(res)
            inl = np.abs(res - med) <= 3.0 * 1.4826 * (np.median(np.abs(res - med)) + 1e-12)
            if inl.sum() < min_points:
                break
            keep = inl
        scale[t], shift[t] = a, b
    anchored = np.isfinite(scale)  # at least one frame: one sees min_points (checked above)
    idx = np.arange(T)
    if smooth_frames > 0:  # Gaussian-weighted mean of the fitted frames' parameters, by their points
        w = np.exp(-0.5 * ((idx[:, None] - idx[None, anchored]) / smooth_frames) ** 2) * counts[anchored]
        w /= w.sum(1, keepdims=True)
        sm_scale, sm_shift = w @ scale[anchored], w @ shift[anchored]
        scale[anchored], shift[anchored] = sm_scale[anchored], sm_shift[anchored]
    ends: list[tuple[float, float]] = []
    if edge_frames > 0:  # the pooled fits of the first and of the last edge_frames fitted frames
        fitted = np.nonzero(anchored)[0]
        for side in (fitted[:edge_frames], fitted[-edge_frames:]):
            ends.append(_fit_toward(np.concatenate([samples[t][0] for t in side]),
                                    np.concatenate([samples[t][1] for t in side]), g, prior_points))
    scale = np.interp(idx, idx[anchored], scale[anchored])
    shift = np.interp(idx, idx[anchored], shift[anchored])
    if ends:
        f0, f1 = np.nonzero(anchored)[0][[0, -1]]
        scale[:f0], shift[:f0] = ends[0]
        scale[f1 + 1:], shift[f1 + 1:] = ends[1]
    out = scale[:, None, None] * d + shift[:, None, None]
    return out, {"scale": scale, "shift": shift, "points": counts, "anchored_frames": int(anchored.sum()),
                 "window_fit": g, "ends": ends}
