"""Errors of depth that claims units (``known-cameras``' depth in the cameras' units,
``method.metric_units``): against the ground truth with no alignment at all, and with one scale per
video (the median of ``gt / pred`` over the valid pixels, the usual scale-only protocol), beside the
evaluation's affine fit in disparity (``evaluation.streaming``, which a relative prediction needs).

Streamed in chunks of frames (memory flat in the video's length): a pass for the maximum disparity (the
far clamp, as the export converts) and the valid count, a pass for the unaligned errors and the ratios
(every ``stride``-th valid pixel when there are more than ``max_ratios``), a pass for the scaled errors.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from depthsync_tasks.evaluation.metrics import ErrorSums

__all__ = ["converted_depth", "metric_errors"]

Reader = Callable[[int, int], np.ndarray]


def converted_depth(values: np.ndarray, scale: float, shift: float, space: str, max_depth: float) -> np.ndarray:
    """``values`` (the stitched output) in the cameras' units as depth, clipped to ``[1e-3, max_depth]``
    as the export's metric conversion clips (``outputs.exports.metric_depth``)."""
    x = scale * np.asarray(values, np.float64) + shift
    if space == "disparity":
        x = 1.0 / np.maximum(x, 1.0 / max_depth)
    return np.clip(x, 1e-3, max_depth).astype(np.float32)


def far_depth(max_value: float, space: str, min_disparity: float) -> float:
    """The far clamp of the conversion: ``1 / (min_disparity * max disparity)`` in disparity space (the
    relative conversion's floor), 100 times the largest depth in depth space."""
    if not (np.isfinite(max_value) and max_value > 0):
        raise ValueError(f"metric depth: the largest converted value is {max_value!r}; expected a positive "
                         "disparity (or depth) somewhere in the video")
    return float(1.0 / (min_disparity * max_value)) if space == "disparity" else float(100.0 * max_value)


def _chunks(T: int, chunk: int):
    return ((a, min(T, a + chunk)) for a in range(0, T, chunk))


def metric_errors(read_values: Reader, read_gt: Reader, T: int, scale: float, shift: float, *,
                  space: str = "disparity", min_disparity: float = 0.01, chunk: int = 64,
                  max_ratios: int = 1 << 22, frames: np.ndarray | None = None) -> dict[str, Any]:
    """AbsRel, delta1 and RMSE of the stitched ``values`` (read ``read_values(a, b)`` -> ``[b-a,H,W]``)
    converted with ``scale`` and ``shift`` (``method.metric_units.pose_map``) against the ground-truth
    depth (``read_gt``, 0 or non-finite = invalid), unaligned and after one median scale per video.

    ``frames`` (bool ``[T]``): only these frames' pixels count (the far clamp is still the whole video's).

    Returns ``{"unaligned": {...}, "scale_only": {..., "scale"}, "max_depth", "valid_pixels"}``."""
    if space not in ("disparity", "depth"):
        raise ValueError(f"metric_errors: space must be 'disparity' or 'depth', got {space!r}")
    keep = np.ones(T, bool) if frames is None else np.asarray(frames, bool)
    if keep.shape != (T,):
        raise ValueError(f"metric_errors: frames must be a bool mask of the {T} frames, got shape {keep.shape}")

    def valid_of(a: int, b: int, g: np.ndarray) -> np.ndarray:
        return np.isfinite(g) & (g > 0) & keep[a:b, None, None]

    top, n = -np.inf, 0
    for a, b in _chunks(T, chunk):
        x = scale * np.asarray(read_values(a, b), np.float64) + shift
        finite = x[np.isfinite(x)]
        if finite.size:
            top = max(top, float(finite.max()))
        n += int(valid_of(a, b, np.asarray(read_gt(a, b))).sum())
    if n == 0:
        raise ValueError("metric_errors: the ground truth has no valid pixel (every depth is 0 or not finite)")
    far = far_depth(top, space, min_disparity)
    stride = max(1, -(-n // int(max_ratios)))
    plain, sq, ratios, seen = ErrorSums(), 0.0, [], 0
    for a, b in _chunks(T, chunk):
        g = np.asarray(read_gt(a, b), np.float32)
        valid = valid_of(a, b, g)
        p = converted_depth(read_values(a, b), scale, shift, space, far)[valid]
        gv = g[valid]
        plain.add(p, gv)
        sq += float(((p.astype(np.float64) - gv) ** 2).sum())
        take = (np.arange(seen, seen + gv.size) % stride) == 0
        ratios.append((gv[take] / p[take]).astype(np.float32))
        seen += gv.size
    s = float(np.median(np.concatenate(ratios)))
    scaled, sq_s = ErrorSums(), 0.0
    for a, b in _chunks(T, chunk):
        g = np.asarray(read_gt(a, b), np.float32)
        valid = valid_of(a, b, g)
        p = s * converted_depth(read_values(a, b), scale, shift, space, far)[valid]
        scaled.add(p, g[valid])
        sq_s += float(((p.astype(np.float64) - g[valid]) ** 2).sum())
    return {"unaligned": {"abs_rel": plain.abs_rel, "delta1": plain.delta1, "rmse": float(np.sqrt(sq / n))},
            "scale_only": {"abs_rel": scaled.abs_rel, "delta1": scaled.delta1, "rmse": float(np.sqrt(sq_s / n)),
                           "scale": s, "scale_from": "median of gt / pred over the valid pixels"
                                                    + (f" (every {stride}th)" if stride > 1 else "")},
            "max_depth": far, "valid_pixels": n}
