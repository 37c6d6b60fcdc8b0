"""``L_t``: the 3D tracking loss on adjacent frames (``TrackingPlan``: track sample positions built once).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from depthsync_tasks.geometry import (
    as_intrinsics,
    inside_image,
    invert_pose,
)
from depthsync_tasks.method.losses._common import check_depth, zero_loss
from depthsync_tasks.protocols import Tracks


# ---------------------------------------------------------------------- tracking
def _tracks_tensor(tracks: Tracks, T: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(tracks, Tracks):
        raise ValueError(f"tracks must be a Tracks instance, got {type(tracks).__name__}")
    if tracks.points.shape[1] != T:
        raise ValueError(f"tracks.points must be [N,T,2] with T={T} (the depth's frames), got {tracks.points.shape}")
    xy = torch.as_tensor(np.asarray(tracks.points)).to(dtype=like.dtype, device=like.device).transpose(0, 1)
    vis = torch.as_tensor(np.asarray(tracks.visible, dtype=bool), device=like.device).transpose(0, 1)
    return xy, vis  # [T,N,2], [T,N]


class TrackingPlan:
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
        inside = inside_image(xy, H, W) & torch.isfinite(xy).all(dim=-1)
        xy = torch.where(inside[..., None], xy, torch.zeros_like(xy))
        Kt = as_intrinsics(K, like)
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
            return zero_loss(depth)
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
    check_depth(depth)
    T, H, W = depth.shape
    if T < 2:
        return zero_loss(depth)
    return TrackingPlan((T, H, W), tracks, K, rel, ok, depth, eps)(depth)
