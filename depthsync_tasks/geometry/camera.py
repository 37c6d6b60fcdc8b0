"""Camera geometry: intrinsics, back-projection, rigid transforms of points, projection, depth
warping, normals from depth (rigid poses and PnP are in ``poses``).

Conventions (``docs/architecture.md#conventions``):

* camera axes x right, y down, z forward; ``depth`` is z-depth (not distance along the ray);
* pixel coordinates ``(x, y)`` put the centre of pixel ``[row v, column u]`` at ``(u, v)``
  (OpenCV's convention, the one point trackers report);
* intrinsics ``K [3,3]``; poses camera-to-world ``[T,4,4]``; a relative pose ``T_i_to_j [4,4]``
  maps points in camera ``i`` to camera ``j`` (``X_j = T_i_to_j @ X_i``);
* depth ``[T,H,W]``, points ``[T,H,W,3]``, normals ``[T,3,H,W]`` unit and oriented toward the
  camera (``n . ray < 0``).

The tensor functions are differentiable (torch autograd) and accept ``K`` as a numpy array or a
tensor; it is cast to the dtype and device of the depth. Pose helpers accept numpy arrays or
tensors and return the same kind. ``relative_poses_pnp`` runs OpenCV and is not differentiable.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "default_intrinsics",
    "scale_intrinsics",
    "depth_to_points",
    "pixels_to_points",
    "transform_points",
    "project_points",
    "sample_bilinear",
    "warp_depth",
    "normals_from_depth",
]


# ---------------------------------------------------------------------- input checks
def check_tensor(name: str, x: Any, ndim: int, shape_text: str) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor {shape_text}, got {type(x).__name__}")
    if x.ndim != ndim:
        raise ValueError(f"{name} must have shape {shape_text}, got {tuple(x.shape)}")
    return x


def as_intrinsics(K: Any, like: torch.Tensor) -> torch.Tensor:
    Kt = torch.as_tensor(np.asarray(K) if not isinstance(K, torch.Tensor) else K)
    if Kt.shape != (3, 3):
        raise ValueError(f"K (intrinsics) must have shape [3,3], got {tuple(Kt.shape)}")
    return Kt.to(dtype=like.dtype, device=like.device)


def _as_pose(T: Any, like: torch.Tensor, name: str) -> torch.Tensor:
    Tt = T if isinstance(T, torch.Tensor) else torch.as_tensor(np.asarray(T))
    if Tt.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape [4,4] or [B,4,4], got {tuple(Tt.shape)}")
    return Tt.to(dtype=like.dtype, device=like.device)


# ---------------------------------------------------------------------- intrinsics
def default_intrinsics(height: int, width: int) -> np.ndarray:
    """Intrinsics used when none are given (the paper's supplement): focal length ``(w + h) / 2``
    in both axes, principal point ``(w / 2, h / 2)``.

    Returns a float64 numpy array ``[3,3]`` (like ``VideoInput.intrinsics``).
    """
    if int(height) <= 0 or int(width) <= 0:
        raise ValueError(f"height and width must be positive, got height={height}, width={width}")
    f = (width + height) / 2.0
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float64)


def scale_intrinsics(K: Any, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics ``K [3,3]`` of images of size ``from_hw = (H, W)`` resized to ``to_hw``.

    Resizing as ``cv2.resize`` does (pixel centres at integer coordinates, the image's outer
    edges mapped onto each other): ``f' = f * s`` and ``c' = (c + 0.5) * s - 0.5`` per axis with
    ``s = to / from``. Returns float64 numpy ``[3,3]``.
    """
    Kn = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
    if Kn.shape != (3, 3):
        raise ValueError(f"K (intrinsics) must have shape [3,3], got {Kn.shape}")
    (h0, w0), (h1, w1) = from_hw, to_hw
    if min(h0, w0, h1, w1) <= 0:
        raise ValueError(f"from_hw and to_hw must be positive (H, W), got {from_hw} and {to_hw}")
    sx, sy = w1 / w0, h1 / h0
    out = Kn.copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (Kn[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (Kn[1, 2] + 0.5) * sy - 0.5
    return out


# ---------------------------------------------------------------------- points
def pixels_to_points(xy: torch.Tensor, depth: torch.Tensor, K: Any) -> torch.Tensor:
    """Back-project pixels ``xy [...,2]`` (x, y) with z-depth ``depth [...]`` -> points ``[...,3]``."""
    if xy.shape[-1] != 2 or xy.shape[:-1] != depth.shape:
        raise ValueError(
            f"xy must be [...,2] matching depth [...]; got xy {tuple(xy.shape)} and depth {tuple(depth.shape)}"
        )
    Kt = as_intrinsics(K, depth)
    fx, fy, cx, cy, skew = Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], Kt[0, 1]
    y_n = (xy[..., 1] - cy) / fy
    x_n = (xy[..., 0] - cx - skew * y_n) / fx
    return torch.stack([x_n * depth, y_n * depth, depth], dim=-1)


def _pixel_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)  # [H,W,2]


def depth_to_points(depth: torch.Tensor, K: Any) -> torch.Tensor:
    """Back-project z-depth ``[T,H,W]`` with intrinsics ``K [3,3]`` -> camera points ``[T,H,W,3]``."""
    check_tensor("depth", depth, 3, "[T,H,W]")
    T, H, W = depth.shape
    grid = _pixel_grid(H, W, depth).expand(T, H, W, 2)
    return pixels_to_points(grid, depth, K)


def transform_points(T_a_to_b: Any, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms to points.

    ``T_a_to_b [4,4]`` with ``points [...,3]``, or ``T_a_to_b [B,4,4]`` with ``points [B,...,3]``.
    Returns ``[...,3]`` (same shape as ``points``).
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape [...,3], got {tuple(points.shape)}")
    Tt = _as_pose(T_a_to_b, points, "T_a_to_b")
    if Tt.ndim == 2:
        return points @ Tt[:3, :3].T + Tt[:3, 3]
    if Tt.ndim != 3 or points.ndim < 2 or points.shape[0] != Tt.shape[0]:
        raise ValueError(
            f"T_a_to_b [B,4,4] needs points [B,...,3] with the same B; got {tuple(Tt.shape)} and {tuple(points.shape)}"
        )
    B = Tt.shape[0]
    flat = points.reshape(B, -1, 3)
    out = flat @ Tt[:, :3, :3].transpose(1, 2) + Tt[:, None, :3, 3]
    return out.reshape(points.shape)


def project_points(points: torch.Tensor, K: Any, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera points ``[...,3]`` -> (pixels ``[...,2]`` (x, y), z-depth ``[...]``).

    Points with ``z <= eps`` are projected with ``z`` clamped to ``eps`` (their pixels are
    meaningless; check ``z > eps`` yourself).
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape [...,3], got {tuple(points.shape)}")
    Kt = as_intrinsics(K, points)
    z = points[..., 2]
    zc = z.clamp_min(eps)
    x_n, y_n = points[..., 0] / zc, points[..., 1] / zc
    u = Kt[0, 0] * x_n + Kt[0, 1] * y_n + Kt[0, 2]
    v = Kt[1, 1] * y_n + Kt[1, 2]
    return torch.stack([u, v], dim=-1), z


def sample_bilinear(image: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``image [B,H,W]`` at pixel positions ``xy [B,...,2]`` -> ``[B,...]``.

    Pixel centres are at integer coordinates; positions outside ``[0, W-1] x [0, H-1]`` take the
    border value (mask them yourself).
    """
    check_tensor("image", image, 3, "[B,H,W]")
    if xy.shape[-1] != 2 or xy.shape[0] != image.shape[0]:
        raise ValueError(f"xy must be [B,...,2] with B={image.shape[0]}, got {tuple(xy.shape)}")
    B, H, W = image.shape
    rest = xy.shape[1:-1]
    grid = xy.reshape(B, -1, 1, 2).to(image.dtype)
    gx = grid[..., 0] * (2.0 / max(W - 1, 1)) - 1.0
    gy = grid[..., 1] * (2.0 / max(H - 1, 1)) - 1.0
    g = torch.stack([gx, gy], dim=-1)
    out = F.grid_sample(image[:, None], g, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(B, *rest)


def inside_image(xy: torch.Tensor, height: int, width: int) -> torch.Tensor:
    return (xy[..., 0] >= 0) & (xy[..., 0] <= width - 1) & (xy[..., 1] >= 0) & (xy[..., 1] <= height - 1)


def warp_depth(
    depth_target: torch.Tensor,
    depth_source: torch.Tensor,
    T_target_to_source: Any,
    K: Any,
    eps: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp the source view's depth into the target view (inverse warping, differentiable).

    For every target pixel ``p_t``: back-project with ``depth_target``, move into the source
    camera with ``T_target_to_source``, project to ``p_s``, sample ``depth_source`` at ``p_s``
    (bilinear), back-project that sample in the source camera and bring it back to the target
    camera; the result is that point's z in the target camera. With exact depth and poses of a
    static scene (no occlusion) it equals ``depth_target``.

    This is the paper's ``d_{j->i}`` with ``i = target``, ``j = source``.

    Args:
        depth_target: ``[B,H,W]`` z-depth of the target views (``d_i``).
        depth_source: ``[B,H,W]`` z-depth of the source views (``d_j``).
        T_target_to_source: ``[B,4,4]`` or ``[4,4]`` (``T_i_to_j``).
        K: ``[3,3]``.

    Returns:
        (warped ``[B,H,W]`` = ``d_{j->i}``, valid ``[B,H,W]`` bool: ``p_s`` inside the source
        image and both points in front of their cameras).
    """
    check_tensor("depth_target", depth_target, 3, "[B,H,W]")
    check_tensor("depth_source", depth_source, 3, "[B,H,W]")
    if depth_target.shape != depth_source.shape:
        raise ValueError(
            f"depth_source must match depth_target {tuple(depth_target.shape)}, got {tuple(depth_source.shape)}"
        )
    B, H, W = depth_target.shape
    Tt = _as_pose(T_target_to_source, depth_target, "T_target_to_source")
    if Tt.ndim == 2:
        Tt = Tt.expand(B, 4, 4)
    if Tt.shape != (B, 4, 4):
        raise ValueError(f"T_target_to_source must be [4,4] or [{B},4,4], got {tuple(Tt.shape)}")
    # Written out per component (the same maths as depth_to_points -> transform_points ->
    # project_points -> sample_bilinear -> pixels_to_points -> transform_points(inverse)), which
    # is several times faster on CPU than the stacked [...,3] tensors.
    Kt = as_intrinsics(K, depth_target)
    fx, fy, cx, cy, sk = Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], Kt[0, 1]
    grid = _pixel_grid(H, W, depth_target)
    yb = (grid[..., 1] - cy) / fy
    xb = (grid[..., 0] - cx - sk * yb) / fx
    R, t = Tt[:, :3, :3], Tt[:, :3, 3]
    ray = torch.stack([xb, yb, torch.ones_like(xb)])  # [3,H,W]
    A = torch.einsum("bkc,chw->bkhw", R, ray)  # R @ ray per pixel, [B,3,H,W]
    Xs = depth_target * A[:, 0] + t[:, 0, None, None]
    Ys = depth_target * A[:, 1] + t[:, 1, None, None]
    Zs = depth_target * A[:, 2] + t[:, 2, None, None]
    Zc = Zs.clamp_min(eps)
    xs, ys = Xs / Zc, Ys / Zc
    u = fx * xs + sk * ys + cx
    v = fy * ys + cy
    g = torch.stack([u * (2.0 / max(W - 1, 1)) - 1.0, v * (2.0 / max(H - 1, 1)) - 1.0], dim=-1)
    sampled = F.grid_sample(
        depth_source[:, None], g, mode="bilinear", padding_mode="border", align_corners=True
    )[:, 0]
    # the sampled source point sampled * (xs, ys, 1), brought back: z_t = (R^T p - R^T t)_z
    c = (R[:, :, 2] * t).sum(-1)
    warped = sampled * (R[:, 0, 2, None, None] * xs + R[:, 1, 2, None, None] * ys + R[:, 2, 2, None, None])
    warped = warped - c[:, None, None]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    valid = inside & (Zs > eps) & (depth_target > eps) & (sampled > eps)
    return warped, valid


# ---------------------------------------------------------------------- normals
def normals_from_depth(depth: torch.Tensor, K: Any, eps: float = 1e-20) -> torch.Tensor:
    """Surface normals of z-depth ``[T,H,W]`` -> unit normals ``[T,3,H,W]``.

    Tangents are central differences of the back-projected points (one-sided at the image
    border); ``n = (dP/dv) x (dP/du)`` normalised and flipped where needed so that it faces the
    camera (``n . P < 0``). Camera axes x right, y down, z forward: a fronto-parallel wall has
    normal ``(0, 0, -1)``. Exact for planes (differences of points on a plane lie in it).
    """
    check_tensor("depth", depth, 3, "[T,H,W]")
    T, H, W = depth.shape
    Kt = as_intrinsics(K, depth)
    fx, fy, cx, cy, sk = Kt[0, 0], Kt[1, 1], Kt[0, 2], Kt[1, 2], Kt[0, 1]
    grid = _pixel_grid(H, W, depth)
    yb = (grid[..., 1] - cy) / fy
    xb = (grid[..., 0] - cx - sk * yb) / fx
    X, Y, Z = xb * depth, yb * depth, depth  # [T,H,W] each
    # central differences, one-sided at the border (= replicate padding)
    dev = depth.device
    up = torch.clamp(torch.arange(W, device=dev) + 1, max=W - 1)
    um = torch.clamp(torch.arange(W, device=dev) - 1, min=0)
    vp = torch.clamp(torch.arange(H, device=dev) + 1, max=H - 1)
    vm = torch.clamp(torch.arange(H, device=dev) - 1, min=0)
    # tangents rescaled by f / z (a positive factor per pixel, so the normal's direction is
    # unchanged) to be of order 1 whatever the depth's units and the resolution: ``eps`` below
    # then never biases the normalisation
    z = depth.detach().abs().clamp_min(torch.finfo(depth.dtype).tiny)
    su, sv = fx.abs() / z, fy.abs() / z
    du = [(c[:, :, up] - c[:, :, um]) * su for c in (X, Y, Z)]
    dv = [(c[:, vp, :] - c[:, vm, :]) * sv for c in (X, Y, Z)]
    # n = dv x du
    nx = dv[1] * du[2] - dv[2] * du[1]
    ny = dv[2] * du[0] - dv[0] * du[2]
    nz = dv[0] * du[1] - dv[1] * du[0]
    facing = nx * X + ny * Y + nz * Z
    sign = torch.where(facing > 0, -torch.ones_like(facing), torch.ones_like(facing))
    inv_len = sign / torch.sqrt(nx * nx + ny * ny + nz * nz + eps)
    return torch.stack([nx * inv_len, ny * inv_len, nz * inv_len], dim=1)
