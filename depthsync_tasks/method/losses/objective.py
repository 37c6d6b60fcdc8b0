"""The weighted geometry loss (:func:`geometry_loss`) and the depth optimisation geometry guidance
runs on a decoded window (:func:`optimize_depth`: poses from PnP, AdamW with cosine annealing;
optionally on a coarser grid, :func:`coarse_problem`).
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np
import torch

from depthsync_tasks.geometry import (
    compose_pair_poses,
    relative_poses_pnp,
)
from depthsync_tasks.method.config import GeometryGuidanceConfig
from depthsync_tasks.method.losses._common import (
    apply_plan,
    check_depth,
    check_normals,
    check_rgb,
    pair_list,
    zero_loss,
)
from depthsync_tasks.method.losses.normal import NormalPlan
from depthsync_tasks.method.losses.reprojection import ReprojectionPlan
from depthsync_tasks.method.losses.smoothness import SmoothnessPlan
from depthsync_tasks.method.losses.tracking import TrackingPlan
from depthsync_tasks.protocols import Tracks


# ---------------------------------------------------------------------- combined
class _GeometryObjective:
    """The weighted geometry loss with every term's plan built once (for a fixed shape, dtype,
    inputs and poses); calling it on a depth gives ``(total, terms)`` like :func:`geometry_loss`."""

    def __init__(self, shape: tuple[int, int, int], like: torch.Tensor, rgb: torch.Tensor | None, K: Any,
                 cfg: GeometryGuidanceConfig, pair_poses: Any = None, tracks: Tracks | None = None,
                 rel: Any = None, ok: Any = None, normals: torch.Tensor | None = None):
        T, H, W = shape
        self.weights = {
            "reprojection": cfg.w_reprojection,
            "tracking": cfg.w_tracking,
            "normal": cfg.w_normal,
            "smoothness": cfg.w_smoothness,
        }
        self.plans: dict[str, Any] = {}
        if pair_poses is not None and len(pair_poses) > 0 and cfg.w_reprojection != 0:
            pairs = pair_list(pair_poses, T, cfg.reprojection_max_gap)
            self.plans["reprojection"] = (
                ReprojectionPlan(shape, K, pairs, None, like.dtype, like.device) if pairs else None
            )
        if tracks is not None and rel is not None and cfg.w_tracking != 0:
            if ok is None or bool(np.asarray(ok).any()):
                self.plans["tracking"] = TrackingPlan(shape, tracks, K, rel, ok, like, 1e-12) if T >= 2 else None
        if normals is not None and cfg.w_normal != 0:
            check_normals(normals, T, H, W)
            plan = NormalPlan(shape, K, normals, None, like)
            self.plans["normal"] = plan if plan.count > 0 else None
        if rgb is not None and cfg.w_smoothness != 0:
            check_rgb(rgb, T, H, W)
            self.plans["smoothness"] = SmoothnessPlan(rgb, like) if (W > 1 or H > 1) else None

    def __call__(self, depth: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        terms: dict[str, torch.Tensor] = {}
        for name, plan in self.plans.items():
            if plan is None:
                terms[name] = zero_loss(depth)
            elif name == "tracking":
                terms[name] = plan(depth)
            else:
                terms[name] = apply_plan(plan, depth)
        total = zero_loss(depth)
        for name, value in terms.items():
            total = total + self.weights[name] * value
        return total, terms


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
    check_depth(depth)
    return _GeometryObjective(tuple(depth.shape), depth, rgb, K, cfg, pair_poses, tracks, rel, ok, normals)(depth)


def coarse_problem(
    depth: torch.Tensor, rgb: torch.Tensor, K: Any, tracks: Tracks | None, normals: torch.Tensor | None, factor: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, Tracks | None, torch.Tensor | None]:
    """The geometry problem of a window on a grid ``factor`` times coarser in each axis.

    Size ``h = max(1, H // factor)``, ``w = max(1, W // factor)``; depth ``[T,h,w]``, images
    ``[T,3,h,w]`` and normals (renormalised) are area averages (``F.interpolate(mode="area")``);
    with ``sx = w / W``, ``sy = h / H`` a full-resolution pixel centre ``x`` maps to
    ``(x + 0.5) sx - 0.5`` (likewise ``y``), so ``fx, skew <- fx sx, skew sx``,
    ``cx <- (cx + 0.5) sx - 0.5``, ``fy <- fy sy``, ``cy <- (cy + 0.5) sy - 0.5`` and the tracks'
    points move the same way (visibility unchanged).

    Returns ``(depth, rgb, K [3,3] float64, tracks, normals)`` on the coarse grid.
    """
    import torch.nn.functional as F

    T, H, W = depth.shape
    h, w = max(1, H // int(factor)), max(1, W // int(factor))
    sx, sy = w / W, h / H
    d = F.interpolate(depth.detach()[:, None], size=(h, w), mode="area")[:, 0]
    img = F.interpolate(rgb.to(depth.dtype), size=(h, w), mode="area")
    Kc = torch.as_tensor(np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K),
                         dtype=torch.float64).clone()
    Kc[0, 0] *= sx
    Kc[0, 1] *= sx
    Kc[0, 2] = (Kc[0, 2] + 0.5) * sx - 0.5
    Kc[1, 1] *= sy
    Kc[1, 2] = (Kc[1, 2] + 0.5) * sy - 0.5
    tr = None
    if tracks is not None:
        pts = np.array(tracks.points, dtype=np.float64, copy=True)
        pts[..., 0] = (pts[..., 0] + 0.5) * sx - 0.5
        pts[..., 1] = (pts[..., 1] + 0.5) * sy - 0.5
        tr = Tracks(pts.astype(np.asarray(tracks.points).dtype), tracks.visible)
    n = None
    if normals is not None:
        n = F.interpolate(normals.to(depth.dtype), size=(h, w), mode="area")
        n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return d, img, Kc, tr, n


def relative_poses_known(poses: Any, T: int) -> tuple[np.ndarray, np.ndarray]:
    """Adjacent relative poses ``rel [T-1,4,4]`` (``T_i_to_(i+1)``) and ``ok [T-1]`` from known
    camera-to-world ``poses [T,4,4]``, in the form ``relative_poses_pnp`` returns: identity and
    ``ok = False`` where either frame's pose is not finite or not a rotation."""
    from depthsync_tasks.geometry import relative_poses_from_c2w

    c2w = np.array(poses.detach().cpu() if isinstance(poses, torch.Tensor) else poses, dtype=np.float64)
    if c2w.shape != (T, 4, 4):
        raise ValueError(f"poses must be [T,4,4] camera-to-world matrices with T={T} (the window), "
                         f"got shape {c2w.shape}")
    known = np.isfinite(c2w).all(axis=(1, 2))
    known[known] = np.abs(np.linalg.det(c2w[known, :3, :3]) - 1.0) < 1e-3
    c2w[~known] = np.eye(4)
    rel = relative_poses_from_c2w(c2w)
    ok = known[:-1] & known[1:]
    rel[~ok] = np.eye(4)
    return rel, ok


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
    progress: Callable[[int, int], None] | None = None,
    poses: Any = None,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Optimise a window's depth under the geometry losses (the backward geometry guidance).

    1. Poses: ``geometry.relative_poses_pnp`` on ``tracks`` with the input depth (detached, once
       per call), composed into all pairs ``|i-j| <= cfg.reprojection_max_gap``. With ``poses``
       (known camera-to-world ``[T,4,4]``, the ``known-cameras`` preset's geometry guidance) the
       adjacent relative poses come from them instead; a pair touching a frame whose pose is not
       finite is left out. The depth must then be in the poses' units.
    2. AdamW (``cfg.betas``, ``cfg.weight_decay``) on the depth tensor itself, learning rate
       ``lr`` with CosineAnnealingLR(``T_max = iters``, ``eta_min = lr * cfg.eta_min_factor``),
       ``iters`` (default ``cfg.iters``) steps of :func:`geometry_loss`.
    3. Positivity: after every step depth is clamped to ``min_depth`` (default ``0.1 * min`` of
       the input depth).

    With ``cfg.resolution_factor = f > 1`` steps 1-3 run on the window's :func:`coarse_problem`
    (``f`` times coarser per axis: about ``f^2`` times fewer pixels and pair-pixels per
    iteration), and the result is ``depth * up(d_opt / d_coarse)`` with ``up`` bilinear
    (``align_corners=False``) to the full resolution, clamped to ``min_depth``: the correction is
    smooth at the coarse pixel's scale, the full-resolution detail of the input is kept. With
    ``cfg.refine_iters = k > 0`` (coarse-to-fine) that result is then optimised at full resolution
    for ``k`` more iterations at ``lr * cfg.refine_lr_factor`` (poses from PnP on it), for the
    error that varies inside one coarse pixel; ``info["refine"]`` holds that stage's figures and
    ``progress`` counts both stages as one.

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
        progress: optional ``progress(iter, iters)`` called after every optimiser step.

    Returns:
        (optimised depth ``[T,H,W]`` detached, same dtype/device, info json-able dict:
        ``initial`` / ``final`` unweighted terms and ``total``, ``poses_found``, ``pairs``,
        ``iters``, ``lr``, ``min_depth``, ``seconds``).
    """
    t0 = time.perf_counter()
    check_depth(depth)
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
    factor = int(getattr(cfg, "resolution_factor", 1))
    if factor < 1:
        raise ValueError(f"geometry.resolution_factor must be an integer >= 1, got {factor}")
    if factor > 1 and (H > 1 or W > 1):
        import dataclasses

        import torch.nn.functional as F

        refine = int(getattr(cfg, "refine_iters", 0))
        if refine < 0:
            raise ValueError(f"geometry.refine_iters must be >= 0, got {refine}")
        total_iters = iters + refine

        def coarse_progress(i: int, n: int) -> None:
            if progress is not None:
                progress(i, total_iters)

        def fine_progress(i: int, n: int) -> None:
            if progress is not None:
                progress(iters + i, total_iters)

        dc, rc, Kc, tc, nc = coarse_problem(d0, rgb, K, tracks, normals, factor)
        full_cfg = dataclasses.replace(cfg, resolution_factor=1)
        opt_c, info = optimize_depth(dc, rc, Kc, tc, nc, full_cfg, lr, iters, min_depth=0.1 * float(dc.min()),
                                     progress=coarse_progress, poses=poses)
        ratio = F.interpolate((opt_c / dc)[:, None], size=(H, W), mode="bilinear", align_corners=False)[:, 0]
        out = (d0 * ratio.to(d0)).clamp_min(floor)
        if refine > 0:
            # coarse-to-fine: the full-resolution problem from the upsampled coarse optimum (its poses
            # from PnP on that depth), for what varies inside one coarse pixel
            out, fine = optimize_depth(out, rgb, K, tracks, normals, full_cfg, lr * float(cfg.refine_lr_factor),
                                       refine, min_depth=floor, progress=fine_progress, poses=poses)
            info["refine"] = {k: fine[k] for k in ("iters", "lr", "initial", "final", "poses_found", "pairs",
                                                   "seconds") if k in fine}
        info.update(resolution_factor=factor, coarse_shape=[int(v) for v in dc.shape], min_depth=floor,
                    seconds=time.perf_counter() - t0)
        return out, info

    rel = ok = None
    pairs: dict[tuple[int, int], Any] = {}
    if tracks is not None and T >= 2:
        if poses is not None:
            rel, ok = relative_poses_known(poses, T)
        else:
            rel, ok = relative_poses_pnp(
                d0, tracks, K, cfg.pnp_reprojection_error, cfg.pnp_iterations, cfg.pnp_min_points
            )
        if ok.any():
            pairs = compose_pair_poses(rel, ok, cfg.reprojection_max_gap)
        else:
            rel = ok = None
    use_tracks = tracks if rel is not None else None

    var = d0.clone().requires_grad_(True)

    # everything that does not depend on the optimised depth, once per call
    loss_fn = _GeometryObjective(
        (T, H, W), d0, rgb, K, cfg, pair_poses=pairs, tracks=use_tracks, rel=rel, ok=ok, normals=normals
    )

    def as_floats(total: torch.Tensor, terms: dict[str, torch.Tensor]) -> dict[str, float]:
        out = {k: float(v.detach()) for k, v in terms.items()}
        out["total"] = float(total.detach())
        return out

    initial: dict[str, float] | None = None
    if iters > 0:
        opt = torch.optim.AdamW([var], lr=lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=iters, eta_min=lr * cfg.eta_min_factor)
        with torch.enable_grad():  # also when called from inside a no_grad sampling loop
            for it in range(iters):
                opt.zero_grad(set_to_none=True)
                total, terms = loss_fn(var)
                if initial is None:
                    initial = as_floats(total, terms)
                total.backward()
                opt.step()
                sched.step()
                with torch.no_grad():
                    var.clamp_(min=floor)
                if progress is not None:
                    progress(it + 1, iters)
    with torch.no_grad():
        final = as_floats(*loss_fn(var.detach()))
    if initial is None:
        initial = dict(final)
    info = {
        "initial": initial,
        "final": final,
        "poses_found": int(np.asarray(ok).sum()) if ok is not None else 0,
        "poses_from": "input" if poses is not None else "pnp",
        "pose_pairs": max(T - 1, 0),
        "pairs": len(pairs),
        "iters": iters,
        "lr": float(lr),
        "min_depth": floor,
        "depth_positivity": "clamp",
        "seconds": time.perf_counter() - t0,
    }
    return var.detach(), info
