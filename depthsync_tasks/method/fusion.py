"""``stitch.scale_fusion`` (in ``tracked-cameras``): the anchored windows' scales weighed against the
model's own scale, over the whole video, before the windows are blended.

Cameras from the tracks carry one scale from window to window, but each link of that chain adds a
small error, so the chain's scale wanders like a random walk (README, "Holding the chain": a factor
1.8 over 700 frames on the held-out walk). The model's prediction of each window has its own scale
too, off the truth by a larger error, but one that does not add up from window to window. The two
are fused as a smoother over the windows: with ``y_w`` the log of window ``w``'s model scale (how the
model's prediction of the window compares with the anchored values, :func:`model_scale`) and
``l_w`` the log of the correction the window's anchored values get,

    minimise  sum_w q_w (l_w - y_w)^2 + stiffness * sum_w (l_w - l_{w-1})^2,

so a correction changes slowly along the chain (its links are trusted over a few windows) and follows
the model over many (the model is trusted on average). ``stiffness`` is the ratio of the model's
per-window error variance to one link's; large leaves the chain as it is. ``q_w`` is 1 where the
model scale is a positive number, else 0.

Pure computation (numpy, torch); the stitch task (``depthsync_flows.tasks.windows.stitch``) applies
the corrections to each window before blending.
"""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["model_scale", "fuse_log_scales", "window_corrections", "rescale", "rescale_latents"]


def model_scale(values: Any, raw: Any, shift: float) -> float:
    """Least-squares scale ``a`` of ``raw - shift ~ a * (values - shift)``: how a window's model prediction
    ``raw`` compares with its anchored ``values`` (the same shape, the video's units), both about the
    video's anchoring ``shift`` (the map's, ``info.post.anchor.map[1]``). 1 when ``values`` is ``raw``; NaN
    when the values carry no contrast about the shift."""
    v = np.asarray(values, dtype=np.float64) - float(shift)
    r = np.asarray(raw, dtype=np.float64) - float(shift)
    if v.shape != r.shape:
        raise ValueError(f"values and raw must have the same shape, got {v.shape} and {r.shape}")
    den = float((v * v).sum())
    if not np.isfinite(den) or den <= 0:
        return float("nan")
    return float((v * r).sum() / den)


def fuse_log_scales(y: Any, weights: Any, stiffness: float) -> np.ndarray:
    """The minimiser ``l`` of ``sum q_w (l_w - y_w)^2 + stiffness sum (l_w - l_{w-1})^2`` (see the module),
    by one tridiagonal solve; a window with weight 0 takes its value from its neighbours. With no weight
    at all, zeros."""
    y = np.asarray(y, dtype=np.float64)
    q = np.asarray(weights, dtype=np.float64)
    if y.ndim != 1 or q.shape != y.shape:
        raise ValueError(f"y and weights must be 1-D of one length, got shapes {y.shape} and {q.shape}")
    if not np.isfinite(stiffness) or stiffness < 0:
        raise ValueError(f"stiffness must be >= 0 and finite, got {stiffness}")
    if np.any(q < 0) or not np.all(np.isfinite(q)):
        raise ValueError("weights must be finite and >= 0")
    n = len(y)
    if n == 0 or q.sum() == 0:
        return np.zeros(n)
    y = np.where(q > 0, y, 0.0)
    lam = float(stiffness)
    diag = q.copy()
    diag[1:] += lam
    diag[:-1] += lam
    off = np.full(max(n - 1, 0), -lam)
    rhs = q * y
    # Thomas algorithm (the matrix is symmetric, diagonally dominant where q > 0, positive definite as
    # long as one weight is positive and the chain is connected, stiffness > 0; with stiffness 0 every
    # window stands alone and those without a weight keep 0)
    c = np.zeros(n)
    d = np.zeros(n)
    for i in range(n):
        den = diag[i] - (off[i - 1] * c[i - 1] if i > 0 else 0.0)
        if den <= 1e-300:
            c[i], d[i] = 0.0, 0.0
            continue
        c[i] = off[i] / den if i < n - 1 else 0.0
        d[i] = (rhs[i] - (off[i - 1] * d[i - 1] if i > 0 else 0.0)) / den
    out = np.zeros(n)
    for i in range(n - 1, -1, -1):
        out[i] = d[i] - (c[i] * out[i + 1] if i < n - 1 else 0.0)
    return out


def window_corrections(records: list[dict[str, Any] | None], stiffness: float) -> dict[str, Any]:
    """Each window's correction factor from the windows' anchoring records (``info.post.anchor`` of
    each window, in order; their ``model_scale`` and ``map``).

    Returns ``{"factors": [...], "shift": s, "model_scales": [...], "used": [...]}``: window ``w``'s values
    become ``factors[w] * (values - s) + s`` (:func:`rescale`), ``s`` the video's anchoring shift (the first
    map's; 0 and every factor 1 when no window was anchored). The log factors have weighted mean 0
    over the windows used, so the video's units stay those of the chain on average. A record without a
    ``model_scale`` (made before windows recorded it) is an error naming the window."""
    n = len(records)
    maps = [r.get("map") for r in records if r]
    first = next((m for m in maps if m is not None), None)
    shift = float(first[1]) if first is not None else 0.0
    scales, used = [], []
    for w, r in enumerate(records):
        if not r or "model_scale" not in r:
            raise ValueError(f"window {w}'s record has no post.anchor.model_scale (a window made before it was "
                             "recorded): recompute the windows to use stitch.scale_fusion")
        a = r["model_scale"]
        ok = a is not None and np.isfinite(a) and a > 0
        scales.append(float(a) if a is not None else float("nan"))
        used.append(bool(ok))
    if first is None or not any(used):
        return {"factors": [1.0] * n, "shift": shift, "model_scales": scales, "used": used}
    q = np.asarray(used, dtype=np.float64)
    y = np.log(np.where(q > 0, np.asarray(scales, dtype=np.float64), 1.0))
    lw = fuse_log_scales(y, q, stiffness)
    lw = lw - float((q * lw).sum() / q.sum())
    return {"factors": [float(x) for x in np.exp(lw)], "shift": shift, "model_scales": scales, "used": used}


def rescale(values: Any, factor: float, shift: float) -> Any:
    """``factor * (values - shift) + shift`` (tensor or array in, the same out)."""
    return (values - shift) * factor + shift


def rescale_latents(model: Any, latents: Any, factor: float, shift: float) -> Any:
    """A window's latents ``[T,C,h,w]`` with its values rescaled (:func:`rescale`): decoded, rescaled,
    encoded again (exact for the small model's and a regression model's latent space; a VAE's round
    trip for a latent diffusion model, as the post-processing's own)."""
    import torch

    from depthsync_tasks.method.stitching import _decoder

    if factor == 1.0:
        return latents
    dec = _decoder(model)
    with torch.no_grad():
        return dec.encode(rescale(dec.decode(latents), factor, shift)).to(latents)
