"""How a prediction is put into the ground truth's units before it is scored
(``docs/usage.md#evaluation``; DepthCrafter's benchmark protocol).

* which pixels count (:func:`valid_mask`: ground truth finite and > 0, prediction finite, at most
  ``max_depth``, inside an optional mask);
* the prediction as disparity (:func:`to_disparity`);
* one least-squares scale and shift per video, all frames jointly, in disparity space
  (:func:`align_disparity_global`), and the aligned depth formed from them (:func:`aligned_depth`:
  ``1 / aligned disparity`` clipped to ``[MIN_DEPTH, max_depth]``).

The in-memory metrics (``evaluation.metrics``) and the chunked ones (``evaluation.streaming``)
both read these, so they count the same pixels and clip the same way.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from depthsync_tasks.geometry.alignment import lstsq_scale_shift

__all__ = [
    "ALIGNMENT",
    "ALIGNMENT_DESCRIPTION",
    "MIN_DEPTH",
    "align_disparity_global",
    "aligned_depth",
    "as_float64",
    "check_pair",
    "constant_depth",
    "to_disparity",
    "valid_mask",
]

#: lower clip of aligned depth (DepthCrafter's benchmark)
MIN_DEPTH = 1e-3

#: the name results give the global alignment, and its one-line description
ALIGNMENT = "global_disparity_lstsq"
ALIGNMENT_DESCRIPTION = ("one least-squares scale and shift per video over all frames, in disparity space (prediction "
                         "to 1/GT); depth = 1/aligned disparity clipped to [1e-3, max_depth]")


def as_float64(x: Any, name: str, ndim: int | None = None, shape_text: str = "") -> np.ndarray:
    """``x`` (tensor or array-like) as a float64 numpy array; ``ValueError`` naming ``name`` and
    ``shape_text`` when it has not ``ndim`` dimensions."""
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    a = a.astype(np.float64)
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"{name} must have shape {shape_text}, got {a.shape}")
    return a


def valid_mask(gt: np.ndarray, pred: np.ndarray, mask: Any = None, max_depth: float | None = None) -> np.ndarray:
    """The pixels scored: ground truth finite and > 0 (and ``<= max_depth`` if given), prediction
    finite, and ``mask`` (bool, the shape of ``gt``) where given."""
    valid = np.isfinite(gt) & (gt > 0) & np.isfinite(pred)
    if max_depth is not None:
        valid &= gt <= max_depth
    if mask is not None:
        m = np.asarray(mask.detach().cpu() if isinstance(mask, torch.Tensor) else mask, dtype=bool)
        if m.shape != gt.shape:
            raise ValueError(f"mask must have shape {gt.shape}, got {m.shape}")
        valid &= m
    return valid


def check_pair(pred: Any, gt_depth: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(pred, gt_depth)`` as float64 ``[T,H,W]`` arrays of the same shape, else ``ValueError``."""
    p = as_float64(pred, "pred", 3, "[T,H,W]")
    g = as_float64(gt_depth, "gt_depth", 3, "[T,H,W]")
    if p.shape != g.shape:
        raise ValueError(f"pred {p.shape} and gt_depth {g.shape} must have the same shape [T,H,W]")
    return p, g


def to_disparity(p: np.ndarray, valid: np.ndarray, pred_space: str) -> np.ndarray:
    """The prediction as disparity: as it is (``"disparity"``) or inverted (``"depth"``, which must be
    > 0 on the valid pixels; NaN where it is not > 0)."""
    if pred_space == "disparity":
        return p
    if pred_space == "depth":
        if (p[valid] <= 0).any():
            raise ValueError("pred_space='depth' needs pred > 0 on valid pixels, found values <= 0")
        with np.errstate(divide="ignore"):
            return np.where(p > 0, 1.0 / np.where(p > 0, p, 1.0), np.nan)
    raise ValueError(f"pred_space must be 'disparity' or 'depth', got {pred_space!r}")


def aligned_depth(disp: np.ndarray, scale: float, shift: float, max_depth: float) -> np.ndarray:
    """Depth of disparity ``disp`` after the alignment ``scale * disp + shift``: ``1 / aligned``
    clipped to ``[MIN_DEPTH, max_depth]`` (non-finite aligned values give ``max_depth``)."""
    aligned = scale * disp + shift
    aligned = np.where(np.isfinite(aligned), aligned, 1.0 / max_depth)
    depth = 1.0 / np.maximum(aligned, 1.0 / max_depth)
    return np.clip(depth, MIN_DEPTH, max_depth)


def constant_depth(level: float, max_depth: float) -> float:
    """The aligned depth of a constant prediction, which no scale and shift can be fitted to: the
    depth of the mean true disparity ``level``, clipped as :func:`aligned_depth` clips."""
    return float(np.clip(1.0 / max(level, 1.0 / max_depth), MIN_DEPTH, max_depth))


def align_disparity_global(
    pred: Any,
    gt_depth: Any,
    mask: Any = None,
    pred_space: str = "disparity",
    max_depth: float | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Global alignment: one least-squares scale and shift per video, in disparity space.

    The prediction (inverted first when ``pred_space == "depth"``) is fitted to ``1 / gt_depth``
    over the valid pixels of all frames jointly; depth is ``1 / aligned disparity`` clipped to
    ``[1e-3, max_depth]``.

    Args:
        pred: ``[T,H,W]`` prediction (affine-invariant disparity, or depth).
        gt_depth: ``[T,H,W]`` ground-truth depth; pixels ``<= 0`` or non-finite are invalid.
        mask: optional bool ``[T,H,W]`` of pixels to use.
        pred_space: ``"disparity"`` or ``"depth"``.
        max_depth: clip and validity limit (GT above it is invalid); default the largest valid GT.

    Returns:
        (aligned depth ``[T,H,W]`` float64, params ``{"alignment", "scale", "shift", "max_depth",
        "valid_pixels"}``).

    Raises:
        ValueError: shapes, no valid pixels, or a constant prediction.
    """
    p, g = check_pair(pred, gt_depth)
    valid = valid_mask(g, p, mask, max_depth)
    n = int(valid.sum())
    if n < 2:
        raise ValueError(f"align_disparity_global: needs at least 2 valid ground-truth pixels, got {n}")
    md = float(g[valid].max()) if max_depth is None else float(max_depth)
    disp = to_disparity(p, valid, pred_space)
    try:
        s, b = lstsq_scale_shift(disp, 1.0 / np.where(valid, g, 1.0), valid)
    except ValueError as exc:
        raise ValueError(f"align_disparity_global: {exc}") from exc
    params = {"alignment": ALIGNMENT, "scale": s, "shift": b, "max_depth": md, "valid_pixels": n}
    return aligned_depth(disp, s, b, md), params
