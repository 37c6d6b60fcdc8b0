"""What the geometry-loss terms share: chunk size and epsilons, input checks, the pair list, and
``_FusedLoss`` (an autograd function whose backward is the gradient a plan computed with the value).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

#: pixels (pair x pixel, or frame x pixel) per chunk of the fused loss kernels: small enough for
#: the temporaries of one chunk to stay in cache, large enough to amortise per-call overhead; it
#: also bounds the memory of the reprojection term (independent of the number of pairs)
_CHUNK_ELEMENTS = 1 << 16


#: validity threshold of ``geometry.warp_depth`` (its default ``eps``)
WARP_EPS = 1e-6


#: inside the normalisation of ``geometry.normals_from_depth`` (its default ``eps``)
NORMAL_EPS = 1e-20


def check_depth(depth: Any) -> torch.Tensor:
    if not isinstance(depth, torch.Tensor) or depth.ndim != 3:
        shape = tuple(depth.shape) if hasattr(depth, "shape") else type(depth).__name__
        raise ValueError(f"depth must be a torch.Tensor [T,H,W], got {shape}")
    return depth


def zero_loss(depth: torch.Tensor) -> torch.Tensor:
    """A zero connected to ``depth``'s graph (so ``backward`` works when a term has no data)."""
    return depth.sum() * 0.0


def pair_list(pair_poses: Any, num_frames: int, max_gap: int) -> list[tuple[int, int, Any]]:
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


def apply_plan(plan: Any, depth: torch.Tensor) -> torch.Tensor:
    need_grad = torch.is_grad_enabled() and depth.requires_grad
    return _FusedLoss.apply(depth, plan, need_grad)


def as_float64(x: Any) -> torch.Tensor:
    t = x.detach() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.to(device="cpu", dtype=torch.float64)


def shift_add_(out: torch.Tensor, src: torch.Tensor, dx: int, dy: int) -> None:
    """``out[..., y + dy, x + dx] += src[..., y, x]`` over ``[T,H,W]`` with the shift clamped into
    the image (a shift of 1 along an axis of size 1 adds in place: replicate border)."""
    H, W = out.shape[-2:]
    sx = dx if W > 1 else 0
    sy = dy if H > 1 else 0
    out[..., sy:, sx:].add_(src[..., : H - sy, : W - sx])


def check_normals(normals_pre: Any, T: int, H: int, W: int) -> None:
    if not isinstance(normals_pre, torch.Tensor) or tuple(normals_pre.shape) != (T, 3, H, W):
        shape = tuple(normals_pre.shape) if hasattr(normals_pre, "shape") else type(normals_pre).__name__
        raise ValueError(f"normals_pre must be a torch.Tensor [T,3,H,W] = {(T, 3, H, W)}, got {shape}")


def check_rgb(rgb: Any, T: int, H: int, W: int) -> None:
    if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4 or rgb.shape[0] != T or tuple(rgb.shape[2:]) != (H, W):
        shape = tuple(rgb.shape) if hasattr(rgb, "shape") else type(rgb).__name__
        raise ValueError(f"rgb must be a torch.Tensor [T,C,H,W] with T,H,W = {(T, H, W)}, got {shape}")
