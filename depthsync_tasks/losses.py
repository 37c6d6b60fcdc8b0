"""Geometry-guidance losses (the paper's supplement, "Loss Terms in Geometry Guidance") and the
depth optimisation that geometry guidance runs on a decoded window.

All losses act on z-depth ``[T,H,W]`` (not disparity: the caller converts with
``alignment.depth_from_disparity`` / ``disparity_from_depth``) and are differentiable.

* ``reprojection_loss``  ``L_d``: L1 between ``d_i`` and ``d_{j->i}`` over ordered pairs
  ``0 < |i-j| <= max_gap`` (both directions), mean over each pair's valid pixels, then mean over
  pairs. ``d_{j->i}`` is ``d_j`` at the pixel where ``d_i`` projects into ``j``, lifted to 3D and
  expressed as a z-depth in camera ``i`` (``geometry.warp_depth``).
* ``tracking_loss``      ``L_t``: Euclidean distance between the 3D point of a track in frame ``i``
  and its point in frame ``i+1`` moved into camera ``i``; adjacent pairs only; mean over the
  pair's tracks visible in both frames, then mean over pairs.
* ``normal_loss``        ``L_n``: mean of ``1 - cos(n_pre, n(depth))``.
* ``smoothness_loss``    ``L_s``: ``mean |dx d| exp(-|dx I|) + mean |dy d| exp(-|dy I|)``.

Depth positivity in :func:`optimize_depth`: the optimised variable is depth itself (as the paper
says: AdamW on the decoded depth); after every step it is clamped to ``min_depth`` (default
``0.1 * min(input depth)``).
"""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from .config import GeometryGuidanceConfig
from .geometry import (
    _inside,
    compose_pair_poses,
    invert_pose,
    normals_from_depth,
    pixels_to_points,
    relative_poses_pnp,
    sample_bilinear,
    transform_points,
    warp_depth,
)
from .protocols import Tracks

__all__ = [
    "reprojection_loss",
    "tracking_loss",
    "normal_loss",
    "smoothness_loss",
    "geometry_loss",
    "optimize_depth",
]

def _check_depth(depth: Any) -> torch.Tensor:
    if not isinstance(depth, torch.Tensor) or depth.ndim != 3:
        shape = tuple(depth.shape) if hasattr(depth, "shape") else type(depth).__name__
        raise ValueError(f"depth must be a torch.Tensor [T,H,W], got {shape}")
    return depth


def _zero(depth: torch.Tensor) -> torch.Tensor:
    """A zero connected to ``depth``'s graph (so ``backward`` works when a term has no data)."""
    return depth.sum() * 0.0


def _pair_list(pair_poses: Any, num_frames: int, max_gap: int) -> list[tuple[int, int, Any]]:
    items = pair_poses.items() if isinstance(pair_poses, dict) else ((i, j, T) for i, j, T in pair_poses)
    out = []
    for entry in items:
        if isinstance(pair_poses, dict):
            (i, j), T = entry
        else:
            i, j, T = entry
        i, j = int(i), int(j)
        if not (0 <= i < num_frames and 0 <= j < num_frames):
            raise ValueError(f"pair_poses: pair ({i}, {j}) is outside frames 0..{num_frames - 1}")
        if i != j and abs(i - j) <= max_gap:
            out.append((i, j, T))
    return out


def reprojection_loss(
    depth: torch.Tensor,
    K: Any,
    pair_poses: Any,
    max_gap: int = 3,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Depth reprojection loss ``L_d`` (supplement, eq. ``L_d^{i,j} = |d_i - d_{j->i}|``).

    Args:
        depth: ``[T,H,W]`` z-depth.
        K: ``[3,3]``.
        pair_poses: ``{(i, j): T_i_to_j [4,4]}`` or an iterable of ``(i, j, T_i_to_j)``; pairs
            with ``|i - j| > max_gap`` are ignored (``geometry.compose_pair_poses`` builds them
            from adjacent PnP poses).
        max_gap: largest frame distance used (the paper: 3).
        mask: optional bool ``[T,H,W]``: pixels of ``d_i`` that take part (e.g. static ones).

    Returns:
        0-dim tensor: mean over pairs of the mean absolute difference over that pair's valid
        pixels (target pixel projects inside frame ``j``, in front of both cameras). Zero (still
        attached to ``depth``) when no pair has a valid pixel.
    """
    _check_depth(depth)
    T, H, W = depth.shape
    pairs = _pair_list(pair_poses, T, max_gap)
    if mask is not None and tuple(mask.shape) != (T, H, W):
        raise ValueError(f"mask must have shape [T,H,W] = {(T, H, W)}, got {tuple(mask.shape)}")
    if not pairs:
        return _zero(depth)
    ii = torch.tensor([p[0] for p in pairs], device=depth.device)
    jj = torch.tensor([p[1] for p in pairs], device=depth.device)
    poses = torch.stack(
        [torch.as_tensor(np.asarray(p[2]) if not isinstance(p[2], torch.Tensor) else p[2]) for p in pairs]
    ).to(dtype=depth.dtype, device=depth.device)
    warped, valid = warp_depth(depth[ii], depth[jj], poses, K)
    if mask is not None:
        valid = valid & mask.to(device=depth.device).bool()[ii]
    w = valid.to(depth.dtype)
    count = w.sum(dim=(1, 2))
    err = ((depth[ii] - warped).abs() * w).sum(dim=(1, 2))
    has = count > 0
    if not bool(has.any()):
        return _zero(depth)
    return (err[has] / count[has]).mean()


def _tracks_tensor(tracks: Tracks, T: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(tracks, Tracks):
        raise ValueError(f"tracks must be a Tracks instance, got {type(tracks).__name__}")
    if tracks.points.shape[1] != T:
        raise ValueError(f"tracks.points must be [N,T,2] with T={T} (the depth's frames), got {tracks.points.shape}")
    xy = torch.as_tensor(np.asarray(tracks.points)).to(dtype=like.dtype, device=like.device).transpose(0, 1)
    vis = torch.as_tensor(np.asarray(tracks.visible, dtype=bool), device=like.device).transpose(0, 1)
    return xy, vis  # [T,N,2], [T,N]


def tracking_loss(
    depth: torch.Tensor,
    tracks: Tracks,
    K: Any,
    rel: Any,
    ok: Any = None,
    eps: float = 1e-12,
) -> torch.Tensor:
    """3D tracking loss ``L_t`` (supplement, ``L_t^{i,j} = ||P_i - P_{j->i}||_2``), adjacent pairs.

    Args:
        depth: ``[T,H,W]`` z-depth.
        tracks: :class:`Tracks` (points ``[N,T,2]`` pixel (x, y), ``visible [N,T]``).
        K: ``[3,3]``.
        rel: ``[T-1,4,4]`` adjacent relative poses ``T_i_to_(i+1)`` (tensor or array).
        ok: optional ``[T-1]`` bool; pairs with ``ok == False`` are left out.
        eps: inside the square root, ``sqrt(|.|^2 + eps)``, so the gradient exists at 0.

    Returns:
        0-dim tensor: mean over pairs of the mean Euclidean distance over the tracks visible and
        inside the image in both frames. Zero (attached) when there are none.
    """
    _check_depth(depth)
    T, H, W = depth.shape
    if T < 2:
        return _zero(depth)
    relt = torch.as_tensor(np.asarray(rel) if not isinstance(rel, torch.Tensor) else rel).to(depth)
    if tuple(relt.shape) != (T - 1, 4, 4):
        raise ValueError(f"rel must have shape [T-1,4,4] = {(T - 1, 4, 4)}, got {tuple(relt.shape)}")
    okt = torch.ones(T - 1, dtype=torch.bool, device=depth.device)
    if ok is not None:
        okt = torch.as_tensor(np.asarray(ok, dtype=bool) if not isinstance(ok, torch.Tensor) else ok).bool()
        okt = okt.to(depth.device).reshape(-1)
        if okt.shape[0] != T - 1:
            raise ValueError(f"ok must have shape [T-1] = [{T - 1}], got {tuple(okt.shape)}")
    xy, vis = _tracks_tensor(tracks, T, depth)
    if xy.shape[1] == 0:
        return _zero(depth)
    inside = _inside(xy, H, W) & torch.isfinite(xy).all(dim=-1)
    xy_safe = torch.where(inside[..., None], xy, torch.zeros_like(xy))
    z = sample_bilinear(depth, xy_safe)  # [T,N]
    pts = pixels_to_points(xy_safe, z, K)  # [T,N,3]
    back = transform_points(invert_pose(relt), pts[1:])  # points of i+1 in camera i, [T-1,N,3]
    dist = torch.sqrt(((pts[:-1] - back) ** 2).sum(dim=-1) + eps)
    valid = vis[:-1] & vis[1:] & inside[:-1] & inside[1:] & okt[:, None]
    w = valid.to(depth.dtype)
    count = w.sum(dim=1)
    has = count > 0
    if not bool(has.any()):
        return _zero(depth)
    return ((dist * w).sum(dim=1)[has] / count[has]).mean()


def normal_loss(depth: torch.Tensor, K: Any, normals_pre: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Surface-normal loss ``L_n = mean(1 - cos(n_pre, n(depth)))``.

    Args:
        depth: ``[T,H,W]`` z-depth; its normals come from ``geometry.normals_from_depth``.
        K: ``[3,3]``.
        normals_pre: ``[T,3,H,W]`` estimated normals (camera axes x right, y down, z forward);
            pixels whose vector is shorter than 0.5 or not finite are left out.
        mask: optional bool ``[T,H,W]``.
    """
    _check_depth(depth)
    T, H, W = depth.shape
    if not isinstance(normals_pre, torch.Tensor) or tuple(normals_pre.shape) != (T, 3, H, W):
        shape = tuple(normals_pre.shape) if hasattr(normals_pre, "shape") else type(normals_pre).__name__
        raise ValueError(f"normals_pre must be a torch.Tensor [T,3,H,W] = {(T, 3, H, W)}, got {shape}")
    n_pre = normals_pre.to(depth)
    length = torch.sqrt((n_pre * n_pre).sum(dim=1))
    valid = torch.isfinite(length) & (length > 0.5)
    if mask is not None:
        valid = valid & mask.to(device=depth.device).bool()
    count = valid.sum()
    if int(count) == 0:
        return _zero(depth)
    n = normals_from_depth(depth, K)
    # unit estimate where valid, zero elsewhere (so the excluded pixels carry no NaN)
    unit_pre = torch.where(valid[:, None], n_pre / torch.where(valid, length, torch.ones_like(length))[:, None], 0.0)
    cos = (n * unit_pre).sum(dim=1)
    return ((1.0 - cos) * valid.to(depth.dtype)).sum() / count.to(depth.dtype)


def smoothness_loss(depth: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness ``L_s = mean|dx d| e^{-|dx I|} + mean|dy d| e^{-|dy I|}``.

    Forward differences; ``|dx I|`` is the mean over the colour channels of the absolute
    difference (Monodepth2's convention). Each mean is over its own ``T*H*(W-1)`` or
    ``T*(H-1)*W`` pixel differences.

    Args:
        depth: ``[T,H,W]``.
        rgb: ``[T,3,H,W]`` float in ``[0,1]``.
    """
    _check_depth(depth)
    T, H, W = depth.shape
    if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4 or rgb.shape[0] != T or tuple(rgb.shape[2:]) != (H, W):
        shape = tuple(rgb.shape) if hasattr(rgb, "shape") else type(rgb).__name__
        raise ValueError(f"rgb must be a torch.Tensor [T,C,H,W] with T,H,W = {(T, H, W)}, got {shape}")
    img = rgb.to(depth)
    dx_d = (depth[:, :, 1:] - depth[:, :, :-1]).abs()
    dy_d = (depth[:, 1:, :] - depth[:, :-1, :]).abs()
    dx_i = (img[:, :, :, 1:] - img[:, :, :, :-1]).abs().mean(dim=1)
    dy_i = (img[:, :, 1:, :] - img[:, :, :-1, :]).abs().mean(dim=1)
    terms = []
    if W > 1:
        terms.append((dx_d * torch.exp(-dx_i)).mean())
    if H > 1:
        terms.append((dy_d * torch.exp(-dy_i)).mean())
    if not terms:
        return _zero(depth)
    return sum(terms)


def geometry_loss(
    depth: torch.Tensor,
    rgb: torch.Tensor | None,
    K: Any,
    cfg: GeometryGuidanceConfig,
    pair_poses: Any = None,
    tracks: Tracks | None = None,
    rel: Any = None,
    ok: Any = None,
    normals: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``L = w_reprojection L_d + w_tracking L_t + w_normal L_n + w_smoothness L_s`` (weights from cfg).

    A term is left out (absent from the returned dict) when its inputs are missing: ``L_d``
    without ``pair_poses`` (or with none), ``L_t`` without ``tracks`` and ``rel``, ``L_n``
    without ``normals``, ``L_s`` without ``rgb``; also when its weight is 0.

    Returns:
        (total 0-dim tensor, ``{"reprojection"|"tracking"|"normal"|"smoothness": 0-dim tensor}``
        unweighted terms).
    """
    _check_depth(depth)
    terms: dict[str, torch.Tensor] = {}
    if pair_poses is not None and len(pair_poses) > 0 and cfg.w_reprojection != 0:
        terms["reprojection"] = reprojection_loss(depth, K, pair_poses, max_gap=cfg.reprojection_max_gap)
    if tracks is not None and rel is not None and cfg.w_tracking != 0:
        if ok is None or bool(np.asarray(ok).any()):
            terms["tracking"] = tracking_loss(depth, tracks, K, rel, ok)
    if normals is not None and cfg.w_normal != 0:
        terms["normal"] = normal_loss(depth, K, normals)
    if rgb is not None and cfg.w_smoothness != 0:
        terms["smoothness"] = smoothness_loss(depth, rgb)
    weights = {
        "reprojection": cfg.w_reprojection,
        "tracking": cfg.w_tracking,
        "normal": cfg.w_normal,
        "smoothness": cfg.w_smoothness,
    }
    total = _zero(depth)
    for name, value in terms.items():
        total = total + weights[name] * value
    return total, terms


def optimize_depth(
    depth: torch.Tensor,
    rgb: torch.Tensor,
    K: Any,
    tracks: Tracks | None,
    normals: torch.Tensor | None,
    cfg: GeometryGuidanceConfig,
    lr: float,
    iters: int | None = None,
    *,
    min_depth: float | None = None,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Optimise a window's depth under the geometry losses (the backward geometry guidance).

    1. Poses: ``geometry.relative_poses_pnp`` on ``tracks`` with the input depth (detached, once
       per call), composed into all pairs ``|i-j| <= cfg.reprojection_max_gap``.
    2. AdamW (``cfg.betas``, ``cfg.weight_decay``) on the depth tensor itself, learning rate
       ``lr`` with CosineAnnealingLR(``T_max = iters``, ``eta_min = lr * cfg.eta_min_factor``),
       ``iters`` (default ``cfg.iters``) steps of :func:`geometry_loss`.
    3. Positivity: after every step depth is clamped to ``min_depth`` (default ``0.1 * min`` of
       the input depth).

    Reprojection and tracking terms need poses: they are skipped when ``tracks`` is None or
    no pose is found; the normal term is skipped when ``normals`` is None.

    Args:
        depth: ``[T,H,W]`` positive z-depth (the caller converts from/to disparity).
        rgb: ``[T,3,H,W]`` float in ``[0,1]``.
        K: ``[3,3]``.
        tracks: :class:`Tracks` or None.
        normals: ``[T,3,H,W]`` estimated normals or None.
        cfg: :class:`GeometryGuidanceConfig`.
        lr: base learning rate (the paper: 0.01 at the second-to-last step, 0.02 at the last).
        iters: number of steps (default ``cfg.iters``).

    Returns:
        (optimised depth ``[T,H,W]`` detached, same dtype/device, info json-able dict:
        ``initial`` / ``final`` unweighted terms and ``total``, ``poses_found``, ``pairs``,
        ``iters``, ``lr``, ``min_depth``, ``seconds``).
    """
    t0 = time.perf_counter()
    _check_depth(depth)
    T, H, W = depth.shape
    iters = cfg.iters if iters is None else int(iters)
    if iters < 0:
        raise ValueError(f"iters must be >= 0, got {iters}")
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a positive number, got {lr!r}")
    d0 = depth.detach()
    dmin = float(d0.min())
    if not dmin > 0 or not bool(torch.isfinite(d0).all()):
        raise ValueError(f"depth must be finite and positive, got min {dmin:.4g}")
    floor_t = 0.1 * d0.min() if min_depth is None else torch.tensor(float(min_depth), dtype=d0.dtype)
    floor = float(floor_t)

    rel = ok = None
    pairs: dict[tuple[int, int], Any] = {}
    if tracks is not None and T >= 2:
        rel, ok = relative_poses_pnp(
            d0, tracks, K, cfg.pnp_reprojection_error, cfg.pnp_iterations, cfg.pnp_min_points
        )
        if ok.any():
            pairs = compose_pair_poses(rel, ok, cfg.reprojection_max_gap)
        else:
            rel = ok = None
    use_tracks = tracks if rel is not None else None

    var = d0.clone().requires_grad_(True)

    def loss_fn(x: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return geometry_loss(x, rgb, K, cfg, pair_poses=pairs, tracks=use_tracks, rel=rel, ok=ok, normals=normals)

    def as_floats(total: torch.Tensor, terms: dict[str, torch.Tensor]) -> dict[str, float]:
        out = {k: float(v.detach()) for k, v in terms.items()}
        out["total"] = float(total.detach())
        return out

    initial: dict[str, float] | None = None
    if iters > 0:
        opt = torch.optim.AdamW([var], lr=lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=iters, eta_min=lr * cfg.eta_min_factor)
        with torch.enable_grad():  # also when called from inside a no_grad sampling loop
            for _ in range(iters):
                opt.zero_grad(set_to_none=True)
                total, terms = loss_fn(var)
                if initial is None:
                    initial = as_floats(total, terms)
                total.backward()
                opt.step()
                sched.step()
                with torch.no_grad():
                    var.clamp_(min=floor)
    with torch.no_grad():
        final = as_floats(*loss_fn(var.detach()))
    if initial is None:
        initial = dict(final)
    info = {
        "initial": initial,
        "final": final,
        "poses_found": int(np.asarray(ok).sum()) if ok is not None else 0,
        "pose_pairs": max(T - 1, 0),
        "pairs": len(pairs),
        "iters": iters,
        "lr": float(lr),
        "min_depth": floor,
        "depth_positivity": "clamp",
        "seconds": time.perf_counter() - t0,
    }
    return var.detach(), info
