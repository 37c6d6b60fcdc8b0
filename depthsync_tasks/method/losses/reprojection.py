"""``L_d``: the depth reprojection loss between frames up to ``max_gap`` apart (``ReprojectionPlan``:
pair homographies and pixel rays built once, loss and gradient in one pass, C loop on CPU).
"""
from __future__ import annotations

from typing import Any

import torch

from depthsync_tasks.method.losses import _common
from depthsync_tasks.method.losses import _kernels as _geometry_kernels
from depthsync_tasks.method.losses._common import (
    WARP_EPS,
    apply_plan,
    as_float64,
    check_depth,
    pair_list,
    shift_add_,
    zero_loss,
)


# ---------------------------------------------------------------------- reprojection
class ReprojectionPlan:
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
        Kd = as_float64(K)
        if Kd.shape != (3, 3):
            raise ValueError(f"K (intrinsics) must have shape [3,3], got {tuple(Kd.shape)}")
        poses = torch.stack([as_float64(p[2]) for p in pairs]) if pairs else torch.zeros(0, 4, 4, dtype=torch.float64)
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
        self.group = max(1, _common._CHUNK_ELEMENTS // self.P)
        self.rows = H if self.P <= _common._CHUNK_ELEMENTS else max(1, _common._CHUNK_ELEMENTS // W)
        if T * self.P >= 2**31:
            raise ValueError(f"depth {shape} too large for int32 pixel indices")
        #: fused C loop (``_geometry_kernels``) when available for the depth's device and dtype
        self.use_c: bool | None = None

    def value_and_grad(self, d: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        T, H, W, P, eps = self.T, self.H, self.W, self.P, WARP_EPS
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
            shift_add_(grad, g_q[1], 1, 0)
            shift_add_(grad, g_q[2], 0, 1)
            shift_add_(grad, g_q[3], 1, 1)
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
        pixel. Computed in chunks of pairs (:class:`ReprojectionPlan`), value and gradient in
        one pass.
    """
    check_depth(depth)
    T, H, W = depth.shape
    pairs = pair_list(pair_poses, T, max_gap)
    if mask is not None and tuple(mask.shape) != (T, H, W):
        raise ValueError(f"mask must have shape [T,H,W] = {(T, H, W)}, got {tuple(mask.shape)}")
    if not pairs:
        return zero_loss(depth)
    plan = ReprojectionPlan((T, H, W), K, pairs, mask, depth.dtype, depth.device)
    return apply_plan(plan, depth)
