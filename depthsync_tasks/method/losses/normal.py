"""``L_n``: ``1 - cos`` between the estimator's normals and the normals of the depth (``NormalPlan``,
C loop on CPU).
"""
from __future__ import annotations

from typing import Any

import torch

from depthsync_tasks.geometry import (
    as_intrinsics,
)
from depthsync_tasks.method.losses import _common
from depthsync_tasks.method.losses import _kernels as _geometry_kernels
from depthsync_tasks.method.losses._common import NORMAL_EPS, apply_plan, check_depth, check_normals, zero_loss


# ---------------------------------------------------------------------- normals
def _central_diff(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Central differences ``x[k+1] - x[k-1]`` along ``dim``, one-sided at the ends (the clamped
    neighbour indices of ``geometry.normals_from_depth``)."""
    n = x.shape[dim]
    out = torch.empty_like(x)
    if n == 1:
        return out.zero_()
    torch.sub(x.narrow(dim, 2, n - 2), x.narrow(dim, 0, n - 2), out=out.narrow(dim, 1, n - 2))
    torch.sub(x.narrow(dim, 1, 1), x.narrow(dim, 0, 1), out=out.narrow(dim, 0, 1))
    torch.sub(x.narrow(dim, n - 1, 1), x.narrow(dim, n - 2, 1), out=out.narrow(dim, n - 1, 1))
    return out


def _central_diff_adjoint_(out: torch.Tensor, g: torch.Tensor, dim: int) -> None:
    """``out += D^T g`` for ``D`` = :func:`_central_diff` along ``dim``."""
    n = g.shape[dim]
    if n == 1:
        return
    out.narrow(dim, 1, n - 1).add_(g.narrow(dim, 0, n - 1))
    out.narrow(dim, 0, n - 1).sub_(g.narrow(dim, 1, n - 1))
    out.narrow(dim, n - 1, 1).add_(g.narrow(dim, n - 1, 1))
    out.narrow(dim, 0, 1).sub_(g.narrow(dim, 0, 1))


class NormalPlan:
    """Precomputed normal term ``L_n``: unit estimates (zero where not valid), their count, the
    pixel rays ``K^-1 (x, y, 1)``. Value and gradient per chunk of frames; the normals are those of
    ``geometry.normals_from_depth`` (tangents ``f/z``-scaled central differences of the
    back-projected points, ``n = dP/dv x dP/du`` normalised, flipped to face the camera)."""

    def __init__(self, shape: tuple[int, int, int], K: Any, normals_pre: torch.Tensor,
                 mask: torch.Tensor | None, like: torch.Tensor):
        T, H, W = shape
        n_pre = normals_pre.to(like)
        length = torch.sqrt((n_pre * n_pre).sum(dim=1))
        valid = torch.isfinite(length) & (length > 0.5)
        if mask is not None:
            valid = valid & mask.to(device=like.device).bool()
        self.count = int(valid.sum())
        self.valid = valid.to(like.dtype)
        self.unit = torch.where(valid[:, None], n_pre / torch.where(valid, length, torch.ones_like(length))[:, None],
                                0.0)
        Kt = as_intrinsics(K, like)
        fx, fy, cx, cy, sk = Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], Kt[0, 1]
        v, u = torch.meshgrid(torch.arange(H, dtype=like.dtype, device=like.device),
                              torch.arange(W, dtype=like.dtype, device=like.device), indexing="ij")
        yb = (v - cy) / fy
        xb = (u - cx - sk * yb) / fx
        self.rays = torch.stack([xb, yb, torch.ones_like(xb)])  # [3,H,W]
        self.fx, self.fy = fx.abs(), fy.abs()
        self.frames = max(1, _common._CHUNK_ELEMENTS // (H * W))
        #: fused C loop (``_geometry_kernels``) when available for the depth's device and dtype
        self.use_c: bool | None = None

    def value_and_grad(self, d: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        T = d.shape[0]
        if self.use_c is None:
            self.use_c = _geometry_kernels.available(d)
        if self.use_c:
            total, grad = _geometry_kernels.normal(
                d, self.rays, self.unit, self.valid, float(self.fx), float(self.fy), self.count, NORMAL_EPS, need_grad
            )
            return d.new_tensor(total / self.count), grad
        total = d.new_zeros(())
        grad = torch.empty_like(d) if need_grad else None
        tiny = torch.finfo(d.dtype).tiny
        for f0 in range(0, T, self.frames):
            f1 = min(T, f0 + self.frames)
            dc = d[f0:f1]
            pts = dc[:, None] * self.rays  # [F,3,H,W]
            z = dc.abs().clamp_min(tiny)
            su = (self.fx / z)[:, None]
            sv = (self.fy / z)[:, None]
            du = _central_diff(pts, 3).mul_(su)
            dv = _central_diff(pts, 2).mul_(sv)
            n = torch.linalg.cross(dv, du, dim=1)
            facing = (n * pts).sum(dim=1)
            inv_l2 = (n * n).sum(dim=1).add_(NORMAL_EPS).reciprocal_()
            inv_l = inv_l2.sqrt()
            sl = torch.where(facing > 0, -inv_l, inv_l)  # sign / |n|
            unit = self.unit[f0:f1]
            tn = (n * unit).sum(dim=1)
            cos = sl * tn
            total += ((1.0 - cos) * self.valid[f0:f1]).sum()
            if not need_grad:
                continue
            # dL/dn = -(sl / count) (unit - n (unit . n) / |n|^2)
            g = torch.addcmul(unit, n, (tn * inv_l2).neg_()[:, None]).mul_((sl / -self.count)[:, None])
            ga = torch.linalg.cross(du, g, dim=1).mul_(sv)  # dL/d(raw dP/dv)
            gb = torch.linalg.cross(g, dv, dim=1).mul_(su)  # dL/d(raw dP/du)
            dP = torch.zeros_like(pts)
            _central_diff_adjoint_(dP, gb, 3)
            _central_diff_adjoint_(dP, ga, 2)
            torch.sum(dP.mul_(self.rays), dim=1, out=grad[f0:f1])
        return total / self.count, grad


def normal_loss(depth: torch.Tensor, K: Any, normals_pre: torch.Tensor,
                mask: torch.Tensor | None = None) -> torch.Tensor:
    """Surface-normal loss ``L_n = mean(1 - cos(n_pre, n(depth)))``.

    Args:
        depth: ``[T,H,W]`` z-depth; its normals are those of ``geometry.normals_from_depth``.
        K: ``[3,3]``.
        normals_pre: ``[T,3,H,W]`` estimated normals (camera axes x right, y down, z forward);
            pixels whose vector is shorter than 0.5 or not finite are left out.
        mask: optional bool ``[T,H,W]``.
    """
    check_depth(depth)
    T, H, W = depth.shape
    check_normals(normals_pre, T, H, W)
    plan = NormalPlan((T, H, W), K, normals_pre, mask, depth)
    if plan.count == 0:
        return zero_loss(depth)
    return apply_plan(plan, depth)
