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

Speed (``optimize_depth`` runs 80 iterations per guided step on windows of ~90 frames): every
term is evaluated by a *plan* that holds what does not depend on the depth (pair homographies,
pixel rays, validity of the normal estimates, image-gradient weights, track sample positions),
built once per :func:`optimize_depth` call. The reprojection, normal and smoothness plans compute
the loss and its gradient together in one pass over cache-sized chunks (pairs x pixel rows,
frames), with the gradient written out by hand (``_FusedLoss``); on CPU the reprojection and
normal terms run as single C loops (``_geometry_kernels``, compiled on first use; the torch code
is the fallback without a C compiler or off the CPU, ``DEPTHSYNC_NO_C_KERNELS=1`` forces it). The
values and gradients are those of the straightforward autograd formulation through
``geometry.warp_depth`` / ``geometry.normals_from_depth`` (``tests/test_losses_reference.py``
checks every backend against it in float64). Memory stays bounded by the chunk size
(``_CHUNK_ELEMENTS``) plus a few ``[T,H,W]`` buffers, whatever the number of pairs.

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

from . import _geometry_kernels
from .config import GeometryGuidanceConfig
from .geometry import (
    _as_K,
    _inside,
    compose_pair_poses,
    invert_pose,
    relative_poses_pnp,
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

#: pixels (pair x pixel, or frame x pixel) per chunk of the fused loss kernels: small enough for
#: the temporaries of one chunk to stay in cache, large enough to amortise per-call overhead; it
#: also bounds the memory of the reprojection term (independent of the number of pairs)
_CHUNK_ELEMENTS = 1 << 16

#: validity threshold of ``geometry.warp_depth`` (its default ``eps``)
_WARP_EPS = 1e-6
#: inside the normalisation of ``geometry.normals_from_depth`` (its default ``eps``)
_NORMAL_EPS = 1e-20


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


class _FusedLoss(torch.autograd.Function):
    """A loss whose plan returns its value and (when asked) its gradient in one pass.

    ``plan.value_and_grad(depth, need_grad) -> (0-dim value, grad [T,H,W] or None)``; backward
    scales the stored gradient. First derivatives only (``once_differentiable``).
    """

    @staticmethod
    def forward(ctx, depth, plan, need_grad):  # noqa: D102
        value, grad = plan.value_and_grad(depth.detach(), bool(need_grad))
        ctx.grad = grad
        return value

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):  # noqa: D102
        grad = ctx.grad
        if grad is None:
            raise RuntimeError("fused geometry loss: backward without a gradient (evaluated with need_grad=False)")
        return grad * grad_out, None, None


def _apply(plan: Any, depth: torch.Tensor) -> torch.Tensor:
    need_grad = torch.is_grad_enabled() and depth.requires_grad
    return _FusedLoss.apply(depth, plan, need_grad)


def _as_float64(x: Any) -> torch.Tensor:
    t = x.detach() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.to(device="cpu", dtype=torch.float64)


def _shift_add_(out: torch.Tensor, src: torch.Tensor, dx: int, dy: int) -> None:
    """``out[..., y + dy, x + dx] += src[..., y, x]`` over ``[T,H,W]`` with the shift clamped into
    the image (a shift of 1 along an axis of size 1 adds in place: replicate border)."""
    H, W = out.shape[-2:]
    sx = dx if W > 1 else 0
    sy = dy if H > 1 else 0
    out[..., sy:, sx:].add_(src[..., : H - sy, : W - sx])


# ---------------------------------------------------------------------- reprojection
class _ReprojectionPlan:
    """Precomputed reprojection term ``L_d`` for fixed pairs, intrinsics and shape.

    For pair ``(i, j)`` with ``T_i_to_j = [R|t]``, target pixel ``p = (x, y, 1)`` and depth
    ``d = d_i(p)``, the homogeneous pixel in ``j`` is ``q = d * a + b`` with ``a = K R K^-1 p``
    (linear in ``x, y``: built per chunk from per-pair row and column vectors) and ``b = K t``;
    ``z = q_z`` is the point's z-depth in camera ``j``, ``(u, v) = (q_x, q_y) / z``. With ``s`` the
    bilinear sample of ``d_j`` at ``(u, v)`` and ``c = (R^T t)_z``, the warped depth of
    ``geometry.warp_depth`` is ``d_{j->i} = s * (d + c) / z - c`` (the z of ``R^T (s K^-1 (u, v, 1)
    - t)``: ``R^T`` of the point ``d R K^-1 p + t`` has z ``d + c``), for every valid pixel (those
    with ``z > eps``; the others are masked out). Derivatives: ``du/dd = alpha / z^2``,
    ``dv/dd = beta / z^2``, ``d((d + c) / z)/dd = gamma / z^2`` with ``alpha = a_x b_z - a_z b_x``,
    ``beta = a_y b_z - a_z b_y``, ``gamma = b_z - c a_z``, again linear in ``x, y``.
    """

    def __init__(self, shape: tuple[int, int, int], K: Any, pairs: list[tuple[int, int, Any]],
                 mask: torch.Tensor | None, dtype: torch.dtype, device: torch.device):
        T, H, W = shape
        self.T, self.H, self.W, self.P = T, H, W, H * W
        self.dtype, self.device = dtype, device
        self.n = len(pairs)
        Kd = _as_float64(K)
        if Kd.shape != (3, 3):
            raise ValueError(f"K (intrinsics) must have shape [3,3], got {tuple(Kd.shape)}")
        poses = torch.stack([_as_float64(p[2]) for p in pairs]) if pairs else torch.zeros(0, 4, 4, dtype=torch.float64)
        if poses.shape[1:] != (4, 4):
            raise ValueError(f"pair poses must have shape [4,4], got {tuple(poses.shape[1:])}")
        R, t = poses[:, :3, :3], poses[:, :3, 3]
        M = Kd @ R @ torch.linalg.inv(Kd)  # [n,3,3]: rows = (x, y, 1) coefficients of a
        b = t @ Kd.T  # [n,3]
        c = (R[:, :, 2] * t).sum(-1)  # [n]
        a0, a1, a2 = M[:, 0], M[:, 1], M[:, 2]
        alpha = b[:, 2:3] * a0 - b[:, 0:1] * a2
        beta = b[:, 2:3] * a1 - b[:, 1:2] * a2
        gamma = -c[:, None] * a2
        gamma[:, 2] += b[:, 2]
        coef = torch.stack([a0, a1, a2, alpha, beta, gamma])  # [6,n,3]
        ys = torch.arange(H, dtype=torch.float64)
        xs = torch.arange(W, dtype=torch.float64)
        self.row = (coef[..., 1, None] * ys + coef[..., 2, None]).to(dtype=dtype, device=device)  # [6,n,H]
        self.col = (coef[..., 0, None] * xs).to(dtype=dtype, device=device)  # [6,n,W]
        self.M = M.to(dtype=dtype, device=device)
        self.b = b.to(dtype=dtype, device=device)
        self.c = c.to(dtype=dtype, device=device)
        self.ii = torch.tensor([p[0] for p in pairs], dtype=torch.long, device=device)
        self.jj = torch.tensor([p[1] for p in pairs], dtype=torch.long, device=device)
        self.mask = None if mask is None else mask.to(device=device).bool().reshape(T, H, W)
        # chunks: groups of whole pairs, or one pair in blocks of rows when a frame is larger
        self.group = max(1, _CHUNK_ELEMENTS // self.P)
        self.rows = H if self.P <= _CHUNK_ELEMENTS else max(1, _CHUNK_ELEMENTS // W)
        if T * self.P >= 2**31:
            raise ValueError(f"depth {shape} too large for int32 pixel indices")
        #: fused C loop (``_geometry_kernels``) when available for the depth's device and dtype
        self.use_c: bool | None = None

    def value_and_grad(self, d: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        T, H, W, P, eps = self.T, self.H, self.W, self.P, _WARP_EPS
        d = d.to(dtype=self.dtype).contiguous()
        if self.use_c is None:
            self.use_c = _geometry_kernels.available(d)
        if self.use_c:
            tmask = (d > eps) if self.mask is None else (d > eps) & self.mask
            err, cnt, grad = _geometry_kernels.reprojection(
                d, tmask, self.ii, self.jj, self.M, self.b, self.c, eps, need_grad
            )
            return self._finish(d, err.to(d.dtype), cnt.to(d.dtype), grad)
        # (CPU notes: comparisons producing bool tensors, torch.where, addcmul with a broadcast
        # first operand and index_add_ are several times slower than plain float arithmetic and
        # scatter_add_, so the masks are built from sign/clamp and the splat uses scatter_add_.)
        # source corners of every bilinear cell: d[y,x], d[y,x+1], d[y+1,x], d[y+1,x+1] (replicated
        # at the last row/column), gathered with one index per sample
        quad = d.new_empty(4, T, H, W)
        quad[0] = d
        quad[1, :, :, : W - 1] = d[:, :, 1:]
        quad[1, :, :, W - 1] = d[:, :, W - 1]
        quad[2:, :, : H - 1] = quad[:2, :, 1:]
        quad[2:, :, H - 1] = quad[:2, :, H - 1]
        quad = quad.view(4, T * P)
        tmask = (d > eps) if self.mask is None else (d > eps) & self.mask
        tmask = tmask.to(d.dtype)
        err = d.new_zeros(self.n)
        cnt = d.new_zeros(self.n)
        g_t = d.new_zeros(T, P) if need_grad else None
        g_q = d.new_zeros(4, T, P) if need_grad else None
        xmax, ymax = max(W - 2, 0), max(H - 2, 0)
        for p0 in range(0, self.n, self.group):
            p1 = min(self.n, p0 + self.group)
            nb = p1 - p0
            it, jt = self.ii[p0:p1], self.jj[p0:p1]
            d_t = d.index_select(0, it)  # [nb,H,W] target depths
            m_t = tmask.index_select(0, it)
            goff = (jt * P).to(torch.int32).view(nb, 1, 1)
            b0, b1, b2 = (self.b[p0:p1, k].view(nb, 1, 1) for k in range(3))
            cc = self.c[p0:p1].view(nb, 1, 1)
            if need_grad:
                l_t = d.new_empty(nb, H, W)
                l_q = d.new_zeros(4, nb * P)
                loff = (torch.arange(nb, device=d.device, dtype=torch.int32) * P).view(nb, 1, 1)
            for r0 in range(0, H, self.rows):
                r1 = min(H, r0 + self.rows)
                dt = d_t[:, r0:r1]
                planes = self.row[:, p0:p1, r0:r1, None] + self.col[:, p0:p1, None, :]  # [6,nb,h,W]
                a0, a1, a2, alpha, beta, gamma = planes.unbind(0)
                q2 = (a2 * dt).add_(b2)  # z in camera j
                rz = q2.clamp_min(eps).reciprocal_()
                u = (a0 * dt).add_(b0).mul_(rz)
                v = (a1 * dt).add_(b1).mul_(rz)
                fx = u.clamp(0, W - 1)
                fy = v.clamp(0, H - 1)
                # 1 inside the source image (u == clamp(u) and v == clamp(v)), else 0
                inside = u.sub_(fx).abs_().add_(v.sub_(fy).abs_()).sign_().neg_().add_(1.0)
                x0 = fx.floor().clamp_max_(xmax)
                y0 = fy.floor().clamp_max_(ymax)
                fx -= x0
                fy -= y0
                pix = y0.mul_(W).add_(x0).to(torch.int32)  # in-frame index of the cell's corner
                gidx = (pix + goff).view(-1)
                q00, q01, q10, q11 = (quad[k].index_select(0, gidx).view(dt.shape) for k in range(4))
                dtop = q01 - q00
                dbot = q11 - q10
                top = torch.addcmul(q00, fx, dtop)
                s_v = torch.addcmul(q10, fx, dbot).sub_(top)  # ds/dv
                s = torch.addcmul(top, fy, s_v)
                # valid = inside & (z > eps) & (s > eps) & (d_i > eps) [& mask], as 1.0 / 0.0
                mf = (q2 - eps).sign_().clamp_(0.0, 1.0).mul_((s - eps).sign_().clamp_(0.0, 1.0))
                mf.mul_(inside).mul_(m_t[:, r0:r1])
                dtc = dt + cc
                k = dtc * rz
                e = (s * k).sub_(dtc)  # d_{j->i} - d_i
                err[p0:p1] += e.abs().mul_(mf).sum(dim=(1, 2))
                cnt[p0:p1] += mf.sum(dim=(1, 2))
                if not need_grad:
                    continue
                sg = e.sign_().mul_(mf)  # d|e|/de on valid pixels
                gk = sg * k  # dL/ds
                w = d.new_empty(4, *dt.shape)  # dL/d(corner) = gk * bilinear weight
                torch.mul(gk, fy, out=w[2])
                torch.sub(gk, w[2], out=w[0])
                torch.mul(w[0], fx, out=w[1])
                w[0] -= w[1]
                torch.mul(w[2], fx, out=w[3])
                w[2] -= w[3]
                lidx = (pix + loff).view(-1).long()
                for c in range(4):
                    l_q[c].scatter_add_(0, lidx, w[c].view(-1))
                s_u = torch.addcmul(dtop, fy, dbot.sub_(dtop))  # ds/du
                # de/dd_i = (s gamma + k (s_u alpha + s_v beta)) / z^2 - 1
                gt = s_u.mul_(alpha).addcmul_(s_v, beta).mul_(k).addcmul_(s, gamma).mul_(rz).mul_(rz).sub_(1.0)
                torch.mul(gt, sg, out=l_t[:, r0:r1])
            if need_grad:
                inv = cnt[p0:p1].clamp_min(1.0).reciprocal_().mul_(cnt[p0:p1].sign())  # 1/n, 0 where n == 0
                g_t.index_add_(0, it, l_t.view(nb, P).mul_(inv[:, None]))
                l_q = l_q.view(4, nb, P).mul_(inv[None, :, None])
                for b in range(nb):
                    g_q[:, int(jt[b])] += l_q[:, b]
        grad = None
        if need_grad:
            grad = g_t.view(T, H, W)
            g_q = g_q.view(4, T, H, W)
            grad += g_q[0]
            _shift_add_(grad, g_q[1], 1, 0)
            _shift_add_(grad, g_q[2], 0, 1)
            _shift_add_(grad, g_q[3], 1, 1)
        return self._finish(d, err, cnt, grad)

    def _finish(self, d: torch.Tensor, err: torch.Tensor, cnt: torch.Tensor, grad: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Mean over the pairs with valid pixels; ``grad`` holds the sum over them."""
        has = cnt > 0
        n_has = int(has.sum())
        if n_has == 0:
            return d.new_zeros(()), (torch.zeros_like(d) if grad is not None else None)
        value = (err[has] / cnt[has]).mean()
        if grad is not None:
            grad /= n_has
        return value, grad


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
            from adjacent PnP poses). Rigid transforms (``R`` a rotation).
        max_gap: largest frame distance used (the paper: 3).
        mask: optional bool ``[T,H,W]``: pixels of ``d_i`` that take part (e.g. static ones).

    Returns:
        0-dim tensor: mean over pairs of the mean absolute difference over that pair's valid
        pixels (target pixel projects inside frame ``j``, in front of both cameras; see
        ``geometry.warp_depth``). Zero (still attached to ``depth``) when no pair has a valid
        pixel. Computed in chunks of pairs (:class:`_ReprojectionPlan`), value and gradient in
        one pass.
    """
    _check_depth(depth)
    T, H, W = depth.shape
    pairs = _pair_list(pair_poses, T, max_gap)
    if mask is not None and tuple(mask.shape) != (T, H, W):
        raise ValueError(f"mask must have shape [T,H,W] = {(T, H, W)}, got {tuple(mask.shape)}")
    if not pairs:
        return _zero(depth)
    plan = _ReprojectionPlan((T, H, W), K, pairs, mask, depth.dtype, depth.device)
    return _apply(plan, depth)


# ---------------------------------------------------------------------- tracking
def _tracks_tensor(tracks: Tracks, T: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(tracks, Tracks):
        raise ValueError(f"tracks must be a Tracks instance, got {type(tracks).__name__}")
    if tracks.points.shape[1] != T:
        raise ValueError(f"tracks.points must be [N,T,2] with T={T} (the depth's frames), got {tracks.points.shape}")
    xy = torch.as_tensor(np.asarray(tracks.points)).to(dtype=like.dtype, device=like.device).transpose(0, 1)
    vis = torch.as_tensor(np.asarray(tracks.visible, dtype=bool), device=like.device).transpose(0, 1)
    return xy, vis  # [T,N,2], [T,N]


class _TrackingPlan:
    """Precomputed tracking term ``L_t``: the tracked pixels' bilinear corners and weights (fixed
    positions, so the sampled depth is linear in ``depth``), their rays ``K^-1 (x, y, 1)``, the
    inverse adjacent poses and the per-pair weights of the visible tracks. Evaluated with autograd
    (it touches only ``[T,N]`` values)."""

    def __init__(self, shape: tuple[int, int, int], tracks: Tracks, K: Any, rel: Any, ok: Any,
                 like: torch.Tensor, eps: float):
        T, H, W = shape
        self.eps = eps
        relt = torch.as_tensor(np.asarray(rel) if not isinstance(rel, torch.Tensor) else rel).to(like)
        if tuple(relt.shape) != (T - 1, 4, 4):
            raise ValueError(f"rel must have shape [T-1,4,4] = {(T - 1, 4, 4)}, got {tuple(relt.shape)}")
        okt = torch.ones(T - 1, dtype=torch.bool, device=like.device)
        if ok is not None:
            okt = torch.as_tensor(np.asarray(ok, dtype=bool) if not isinstance(ok, torch.Tensor) else ok).bool()
            okt = okt.to(like.device).reshape(-1)
            if okt.shape[0] != T - 1:
                raise ValueError(f"ok must have shape [T-1] = [{T - 1}], got {tuple(okt.shape)}")
        xy, vis = _tracks_tensor(tracks, T, like)
        self.empty = xy.shape[1] == 0
        if self.empty:
            return
        inside = _inside(xy, H, W) & torch.isfinite(xy).all(dim=-1)
        xy = torch.where(inside[..., None], xy, torch.zeros_like(xy))
        Kt = _as_K(K, like)
        fx, fy, cx, cy, sk = Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], Kt[0, 1]
        y_n = (xy[..., 1] - cy) / fy
        x_n = (xy[..., 0] - cx - sk * y_n) / fx
        self.rays = torch.stack([x_n, y_n, torch.ones_like(x_n)], dim=-1)  # [T,N,3]
        # bilinear cell (align_corners pixel centres; positions are inside the image)
        x0 = xy[..., 0].floor().clamp(0, max(W - 2, 0))
        y0 = xy[..., 1].floor().clamp(0, max(H - 2, 0))
        ax, ay = xy[..., 0] - x0, xy[..., 1] - y0
        x0i, y0i = x0.long(), y0.long()
        x1i, y1i = (x0i + 1).clamp_max(W - 1), (y0i + 1).clamp_max(H - 1)
        base = (torch.arange(T, device=like.device) * (H * W))[:, None]
        self.index = torch.stack([base + y0i * W + x0i, base + y0i * W + x1i,
                                  base + y1i * W + x0i, base + y1i * W + x1i])  # [4,T,N]
        self.weight = torch.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay])
        inv = invert_pose(relt)
        self.R_back, self.t_back = inv[:, :3, :3].transpose(1, 2), inv[:, None, :3, 3]
        valid = vis[:-1] & vis[1:] & inside[:-1] & inside[1:] & okt[:, None]
        self.w = valid.to(like.dtype)
        self.count = self.w.sum(dim=1)
        self.has = self.count > 0

    def __call__(self, depth: torch.Tensor) -> torch.Tensor:
        if self.empty or not bool(self.has.any()):
            return _zero(depth)
        z = (depth.reshape(-1)[self.index] * self.weight).sum(dim=0)  # [T,N]
        pts = self.rays * z[..., None]
        back = pts[1:] @ self.R_back + self.t_back  # points of i+1 in camera i, [T-1,N,3]
        dist = torch.sqrt(((pts[:-1] - back) ** 2).sum(dim=-1) + self.eps)
        return ((dist * self.w).sum(dim=1)[self.has] / self.count[self.has]).mean()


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
        inside the image in both frames (depth sampled bilinearly at the tracked pixel, as
        ``geometry.sample_bilinear``). Zero (attached) when there are none.
    """
    _check_depth(depth)
    T, H, W = depth.shape
    if T < 2:
        return _zero(depth)
    return _TrackingPlan((T, H, W), tracks, K, rel, ok, depth, eps)(depth)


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


class _NormalPlan:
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
        self.unit = torch.where(valid[:, None], n_pre / torch.where(valid, length, torch.ones_like(length))[:, None], 0.0)
        Kt = _as_K(K, like)
        fx, fy, cx, cy, sk = Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], Kt[0, 1]
        v, u = torch.meshgrid(torch.arange(H, dtype=like.dtype, device=like.device),
                              torch.arange(W, dtype=like.dtype, device=like.device), indexing="ij")
        yb = (v - cy) / fy
        xb = (u - cx - sk * yb) / fx
        self.rays = torch.stack([xb, yb, torch.ones_like(xb)])  # [3,H,W]
        self.fx, self.fy = fx.abs(), fy.abs()
        self.frames = max(1, _CHUNK_ELEMENTS // (H * W))
        #: fused C loop (``_geometry_kernels``) when available for the depth's device and dtype
        self.use_c: bool | None = None

    def value_and_grad(self, d: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        T = d.shape[0]
        if self.use_c is None:
            self.use_c = _geometry_kernels.available(d)
        if self.use_c:
            total, grad = _geometry_kernels.normal(
                d, self.rays, self.unit, self.valid, float(self.fx), float(self.fy), self.count, _NORMAL_EPS, need_grad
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
            inv_l2 = (n * n).sum(dim=1).add_(_NORMAL_EPS).reciprocal_()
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


def normal_loss(depth: torch.Tensor, K: Any, normals_pre: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Surface-normal loss ``L_n = mean(1 - cos(n_pre, n(depth)))``.

    Args:
        depth: ``[T,H,W]`` z-depth; its normals are those of ``geometry.normals_from_depth``.
        K: ``[3,3]``.
        normals_pre: ``[T,3,H,W]`` estimated normals (camera axes x right, y down, z forward);
            pixels whose vector is shorter than 0.5 or not finite are left out.
        mask: optional bool ``[T,H,W]``.
    """
    _check_depth(depth)
    T, H, W = depth.shape
    _check_normals(normals_pre, T, H, W)
    plan = _NormalPlan((T, H, W), K, normals_pre, mask, depth)
    if plan.count == 0:
        return _zero(depth)
    return _apply(plan, depth)


def _check_normals(normals_pre: Any, T: int, H: int, W: int) -> None:
    if not isinstance(normals_pre, torch.Tensor) or tuple(normals_pre.shape) != (T, 3, H, W):
        shape = tuple(normals_pre.shape) if hasattr(normals_pre, "shape") else type(normals_pre).__name__
        raise ValueError(f"normals_pre must be a torch.Tensor [T,3,H,W] = {(T, 3, H, W)}, got {shape}")


# ---------------------------------------------------------------------- smoothness
class _SmoothnessPlan:
    """Precomputed smoothness term ``L_s``: the image-gradient weights ``exp(-|dI|)``."""

    def __init__(self, rgb: torch.Tensor, like: torch.Tensor):
        img = rgb.to(like)
        self.T, _, self.H, self.W = img.shape
        T, H, W = self.T, self.H, self.W
        self.ex = torch.exp(-(img[:, :, :, 1:] - img[:, :, :, :-1]).abs().mean(dim=1)) if W > 1 else None
        self.ey = torch.exp(-(img[:, :, 1:, :] - img[:, :, :-1, :]).abs().mean(dim=1)) if H > 1 else None
        self.nx, self.ny = T * H * (W - 1), T * (H - 1) * W
        self.frames = max(1, _CHUNK_ELEMENTS // (H * W))

    def value_and_grad(self, d: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        sx, sy = d.new_zeros(()), d.new_zeros(())
        grad = torch.zeros_like(d) if need_grad else None
        for f0 in range(0, self.T, self.frames):
            f1 = min(self.T, f0 + self.frames)
            dc = d[f0:f1]
            for diff_dim, weight, n, acc in ((2, self.ex, self.nx, sx), (1, self.ey, self.ny, sy)):
                if weight is None:
                    continue
                L = dc.shape[diff_dim]
                diff = dc.narrow(diff_dim, 1, L - 1) - dc.narrow(diff_dim, 0, L - 1)
                wc = weight[f0:f1]
                acc += (diff.abs() * wc).sum()
                if need_grad:
                    gd = diff.sign_().mul_(wc).div_(n)
                    g = grad[f0:f1]
                    g.narrow(diff_dim, 1, L - 1).add_(gd)
                    g.narrow(diff_dim, 0, L - 1).sub_(gd)
        value = d.new_zeros(())
        if self.ex is not None:
            value = value + sx / self.nx
        if self.ey is not None:
            value = value + sy / self.ny
        return value, grad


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
    _check_rgb(rgb, T, H, W)
    if W <= 1 and H <= 1:
        return _zero(depth)
    return _apply(_SmoothnessPlan(rgb, depth), depth)


def _check_rgb(rgb: Any, T: int, H: int, W: int) -> None:
    if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4 or rgb.shape[0] != T or tuple(rgb.shape[2:]) != (H, W):
        shape = tuple(rgb.shape) if hasattr(rgb, "shape") else type(rgb).__name__
        raise ValueError(f"rgb must be a torch.Tensor [T,C,H,W] with T,H,W = {(T, H, W)}, got {shape}")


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
            pairs = _pair_list(pair_poses, T, cfg.reprojection_max_gap)
            self.plans["reprojection"] = (
                _ReprojectionPlan(shape, K, pairs, None, like.dtype, like.device) if pairs else None
            )
        if tracks is not None and rel is not None and cfg.w_tracking != 0:
            if ok is None or bool(np.asarray(ok).any()):
                self.plans["tracking"] = _TrackingPlan(shape, tracks, K, rel, ok, like, 1e-12) if T >= 2 else None
        if normals is not None and cfg.w_normal != 0:
            _check_normals(normals, T, H, W)
            plan = _NormalPlan(shape, K, normals, None, like)
            self.plans["normal"] = plan if plan.count > 0 else None
        if rgb is not None and cfg.w_smoothness != 0:
            _check_rgb(rgb, T, H, W)
            self.plans["smoothness"] = _SmoothnessPlan(rgb, like) if (W > 1 or H > 1) else None

    def __call__(self, depth: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        terms: dict[str, torch.Tensor] = {}
        for name, plan in self.plans.items():
            if plan is None:
                terms[name] = _zero(depth)
            elif name == "tracking":
                terms[name] = plan(depth)
            else:
                terms[name] = _apply(plan, depth)
        total = _zero(depth)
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
    _check_depth(depth)
    return _GeometryObjective(tuple(depth.shape), depth, rgb, K, cfg, pair_poses, tracks, rel, ok, normals)(depth)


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
