"""Alignment: least-squares scale/shift, Umeyama similarity, and the depth <-> disparity conversion.

The least-squares functions take torch tensors (differentiable, results are 0-dim tensors) or
numpy arrays (results are Python floats). ``umeyama`` works in float64 numpy.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = [
    "lstsq_scale_shift",
    "symmetric_scale_shift",
    "fit_scale_shift",
    "lstsq_scale",
    "umeyama",
    "depth_from_disparity",
    "disparity_from_depth",
]


def _valid(name: str, pred: Any, target: Any, mask: Any) -> tuple[Any, Any]:
    """Flattened ``pred`` and ``target`` at pixels that are in ``mask`` and finite in both."""
    if tuple(pred.shape) != tuple(target.shape):
        raise ValueError(f"{name}: pred {tuple(pred.shape)} and target {tuple(target.shape)} must have the same shape")
    if isinstance(pred, torch.Tensor):
        target = torch.as_tensor(target).to(pred)
        sel = torch.isfinite(pred) & torch.isfinite(target)
        if mask is not None:
            m = torch.as_tensor(mask).to(device=pred.device)
            if tuple(m.shape) != tuple(pred.shape):
                raise ValueError(f"{name}: mask must have shape {tuple(pred.shape)}, got {tuple(m.shape)}")
            sel = sel & m.bool()
        return pred[sel], target[sel]
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    sel = np.isfinite(p) & np.isfinite(t)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != p.shape:
            raise ValueError(f"{name}: mask must have shape {p.shape}, got {m.shape}")
        sel &= m
    return p[sel], t[sel]


def lstsq_scale_shift(pred: Any, target: Any, mask: Any = None) -> tuple[Any, Any]:
    """Scale ``s`` and shift ``b`` minimising ``sum_mask (s * pred + b - target)^2``.

    Closed form on centred values (stable in float32): ``s = cov(pred, target) / var(pred)``,
    ``b = mean(target) - s * mean(pred)``.

    Args:
        pred, target: arrays of the same shape (e.g. ``[T,H,W]``).
        mask: optional bool array of that shape; non-finite values are always left out.

    Returns:
        (scale, shift): 0-dim tensors (torch input, differentiable) or floats (numpy input).

    Raises:
        ValueError: fewer than 2 valid pixels, or ``pred`` constant over them.
    """
    pm, tm, pc, tc, var = _centred("lstsq_scale_shift", pred, target, mask)
    s = (pc * tc).mean() / var
    return _out(pc, s, tm - s * pm)


def symmetric_scale_shift(pred: Any, target: Any, mask: Any = None) -> tuple[Any, Any]:
    """Scale and shift of the reduced-major-axis (geometric mean) regression of ``target`` on
    ``pred``: ``s = sign(cov) * std(target) / std(pred)``, ``b = mean(target) - s * mean(pred)``.

    Unlike :func:`lstsq_scale_shift`, which minimises the error in ``target`` only and so shrinks
    ``s`` toward 0 when ``pred`` is noisy too (regression dilution, ``s = cov / var(pred)``), this
    fit treats both sides alike: fitting ``pred`` to ``target`` gives the inverse of fitting
    ``target`` to ``pred``. Chained window to window, least squares compounds the shrinkage; this
    does not. Same arguments, returns and errors as :func:`lstsq_scale_shift`.
    """
    pm, tm, pc, tc, vp = _centred("symmetric_scale_shift", pred, target, mask)
    cov = (pc * tc).mean()
    sign = 1.0 if float(cov.detach() if isinstance(cov, torch.Tensor) else cov) >= 0 else -1.0
    s = sign * ((tc * tc).mean() / vp) ** 0.5
    return _out(pc, s, tm - s * pm)


def _centred(name: str, pred: Any, target: Any, mask: Any):
    """Valid values centred: ``(mean pred, mean target, pred - mean, target - mean, var pred)``;
    ``ValueError`` naming ``name`` on fewer than 2 valid pixels or a constant ``pred``."""
    p, t = _valid(name, pred, target, mask)
    n = int(p.shape[0])
    if n < 2:
        raise ValueError(f"{name}: needs at least 2 valid pixels, got {n}")
    pm, tm = p.mean(), t.mean()
    pc, tc = p - pm, t - tm
    var = (pc * pc).mean()
    var_f = float(var.detach()) if isinstance(var, torch.Tensor) else float(var)
    ref = (p * p).mean()
    ref_f = float(ref.detach()) if isinstance(ref, torch.Tensor) else float(ref)
    if var_f <= 1e-12 * max(ref_f, 1e-300):
        raise ValueError(
            f"{name}: pred is constant over the {n} valid pixels (variance {var_f:.3g}); "
            "a scale and shift cannot be fitted"
        )
    return pm, tm, pc, tc, var


def _out(like: Any, s: Any, b: Any) -> tuple[Any, Any]:
    """0-dim tensors for torch input, floats for numpy input."""
    if isinstance(like, torch.Tensor):
        return s, b
    return float(s), float(b)


#: the scale-and-shift fits by name (``ScaleGuidanceConfig.fit``)
FITS = {"lstsq": lstsq_scale_shift, "symmetric": symmetric_scale_shift}


def fit_scale_shift(pred: Any, target: Any, mask: Any = None, method: str = "lstsq") -> tuple[Any, Any]:
    """``FITS[method](pred, target, mask)``; ``ValueError`` naming ``method`` when unknown."""
    if method not in FITS:
        raise ValueError(f"scale fit {method!r} is unknown; expected one of {', '.join(FITS)}")
    return FITS[method](pred, target, mask)


def lstsq_scale(pred: Any, target: Any, mask: Any = None) -> Any:
    """Scale ``s`` minimising ``sum_mask (s * pred - target)^2``: ``s = <pred, target> / <pred, pred>``.

    Returns a 0-dim tensor (torch input) or a float (numpy input). Raises ``ValueError`` when no
    pixel is valid or ``pred`` is zero on all of them.
    """
    p, t = _valid("lstsq_scale", pred, target, mask)
    n = int(p.shape[0])
    if n < 1:
        raise ValueError("lstsq_scale: needs at least 1 valid pixel, got 0")
    pp = (p * p).sum()
    if float(pp.detach() if isinstance(pp, torch.Tensor) else pp) <= 0.0:
        raise ValueError(f"lstsq_scale: pred is zero on all {n} valid pixels; a scale cannot be fitted")
    s = (p * t).sum() / pp
    return s if isinstance(p, torch.Tensor) else float(s)


def umeyama(src: Any, dst: Any, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``dst ~ s * R @ src + t`` minimising the mean squared error (Umeyama 1991).

    S. Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", IEEE TPAMI 13(4), 1991. With ``x = src``, ``y = dst``:
    means eq. (34)-(35), variance of ``x`` eq. (36), covariance ``Sigma_xy`` eq. (38),
    ``S = diag(1, 1, det(U) det(V))`` eq. (39) (the reflection guard), ``R = U S V^T`` eq. (40),
    ``t = mu_y - c R mu_x`` eq. (41), ``c = tr(D S) / sigma_x^2`` eq. (42).

    Args:
        src, dst: ``[N,3]`` corresponding points, ``N >= 3``.
        with_scale: fit ``s`` (Sim(3)); ``False`` fixes ``s = 1`` (SE(3)).

    Returns:
        (s float, R ``[3,3]``, t ``[3]``), float64 numpy.

    Raises:
        ValueError: shapes differ, fewer than 3 points, non-finite values, or all ``src`` points
        coincide. (Collinear points leave the rotation about their line undetermined; the result
        still minimises the error.)
    """
    x = np.asarray(src.detach().cpu() if isinstance(src, torch.Tensor) else src, dtype=np.float64)
    y = np.asarray(dst.detach().cpu() if isinstance(dst, torch.Tensor) else dst, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise ValueError(f"umeyama: src and dst must both be [N,3]; got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < 3:
        raise ValueError(f"umeyama: needs at least 3 point pairs, got {n}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("umeyama: src and dst must be finite")
    mu_x, mu_y = x.mean(axis=0), y.mean(axis=0)  # (34), (35)
    xc, yc = x - mu_x, y - mu_y
    var_x = (xc * xc).sum(axis=1).mean()  # (36)
    if var_x <= 1e-24 * max(1.0, float(np.abs(x).max()) ** 2):
        raise ValueError("umeyama: all src points coincide; a similarity transform is undetermined")
    cov = yc.T @ xc / n  # (38)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # (39)
        S[2, 2] = -1.0
    R = U @ S @ Vt  # (40)
    c = float(np.trace(np.diag(D) @ S) / var_x) if with_scale else 1.0  # (42)
    t = mu_y - c * R @ mu_x  # (41)
    return c, R, t


def _is_torch(x: Any) -> bool:
    return isinstance(x, torch.Tensor)


def depth_from_disparity(disparity: Any, shift: float = 0.0, min_disparity: float = 0.01,
                         max_disparity: float | None = None) -> Any:
    """Depth from (relative) disparity: ``1 / max(disparity + shift, min_disparity * max(disparity))``.

    This is the explicit conversion that the geometry guidance uses (``GeometryGuidanceConfig``'s
    ``disparity_shift`` and ``min_disparity``) and that is recorded in the store's attributes.
    DepthCrafter's disparity is affine-invariant: its unknown shift is taken as ``shift``
    (default 0), and the floor ``min_disparity * max(disparity)`` — with the maximum over the whole
    array passed in (all its frames, e.g. one window) — bounds depth at ``1 / floor`` so that
    far and sky pixels stay finite. The result is scale-invariant depth (arbitrary units).

    Args:
        disparity: ``[T,H,W]`` (or any shape) tensor or array with a positive maximum.
        shift: added to disparity before inversion.
        min_disparity: floor as a fraction of the maximum disparity, in ``(0, 1]``.
        max_disparity: the maximum the floor is taken from, when it is not that of ``disparity``
            itself: a video converted in pieces passes the maximum over all its frames, and each
            piece then equals the same frames of the whole video's conversion, bit for bit.
            Default: ``disparity``'s own maximum.

    Returns:
        depth, same shape and kind (differentiable for tensors).
    """
    if not 0.0 < min_disparity <= 1.0:
        raise ValueError(f"min_disparity must be in (0, 1], got {min_disparity}")
    if _is_torch(disparity):
        if max_disparity is None:
            dmax = disparity.max()
        else:  # the same float32 product as for the array's own maximum
            dmax = torch.as_tensor(float(max_disparity), dtype=disparity.dtype, device=disparity.device)
        if not float(dmax.detach()) > 0.0:
            raise ValueError(f"disparity must have a positive maximum, got max {float(dmax):.4g}")
        floor = min_disparity * dmax
        return 1.0 / torch.maximum(disparity + shift, floor)
    disp = np.asarray(disparity)
    dmax = float(disp.max()) if max_disparity is None else float(max_disparity)
    if not dmax > 0.0:
        raise ValueError(f"disparity must have a positive maximum, got max {dmax:.4g}")
    return 1.0 / np.maximum(disp + shift, min_disparity * dmax)


def disparity_from_depth(depth: Any, shift: float = 0.0) -> Any:
    """Inverse of :func:`depth_from_disparity` away from its floor: ``1 / depth - shift``.

    ``depth`` must be positive everywhere (tensor or array, any shape); same kind returned.
    """
    if _is_torch(depth):
        if bool((depth <= 0).any()):
            raise ValueError(f"depth must be positive everywhere, got min {float(depth.min()):.4g}")
        return 1.0 / depth - shift
    d = np.asarray(depth)
    if (d <= 0).any():
        raise ValueError(f"depth must be positive everywhere, got min {float(d.min()):.4g}")
    return 1.0 / d - shift
