"""``L_s``: edge-aware smoothness of the depth (``SmoothnessPlan``: image-gradient weights built once).
"""
from __future__ import annotations

import torch

from depthsync_tasks.method.losses import _common
from depthsync_tasks.method.losses._common import apply_plan, check_depth, check_rgb, zero_loss


# ---------------------------------------------------------------------- smoothness
class SmoothnessPlan:
    """Precomputed smoothness term ``L_s``: the image-gradient weights ``exp(-|dI|)``."""

    def __init__(self, rgb: torch.Tensor, like: torch.Tensor):
        img = rgb.to(like)
        self.T, _, self.H, self.W = img.shape
        T, H, W = self.T, self.H, self.W
        self.ex = torch.exp(-(img[:, :, :, 1:] - img[:, :, :, :-1]).abs().mean(dim=1)) if W > 1 else None
        self.ey = torch.exp(-(img[:, :, 1:, :] - img[:, :, :-1, :]).abs().mean(dim=1)) if H > 1 else None
        self.nx, self.ny = T * H * (W - 1), T * (H - 1) * W
        self.frames = max(1, _common._CHUNK_ELEMENTS // (H * W))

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
    check_depth(depth)
    T, H, W = depth.shape
    check_rgb(rgb, T, H, W)
    if W <= 1 and H <= 1:
        return zero_loss(depth)
    return apply_plan(SmoothnessPlan(rgb, depth), depth)
