"""``stitch.scale_fusion`` (an option of ``tracked-cameras``, in no preset): the anchored windows' scales
weighed against the model's own scale, over the whole video, before the windows are blended.

Cameras from the tracks carry one scale from window to window, but each link of that chain adds a
small error, so the chain's scale wanders like a random walk (docs/measurements.md, "Holding the chain": a factor
1.8 over 700 frames on the held-out walk). The model's prediction of each window has its own scale
too, off the truth by a larger error, but one that does not add up from window to window. The two
are fused as a smoother over the windows: with ``y_w`` the log of window ``w``'s model scale (how the
model's prediction of the window compares with the anchored values, :func:`model_scale`) and
``l_w`` the log of the correction the window's anchored values get,

    minimise  sum_w q_w (l_w - y_w)^2 + stiffness * sum_w (D l)_w^2,

``D`` the first difference (``order`` 1: the correction changes slowly along the chain, for a chain
that random-walks) or the second (``order`` 2, the default: its rate of change changes slowly,
so a chain that drifts at a steady rate, as a biased link compounds, is corrected in full by the
model's scale averaged over many windows, and only the rate's wander is smoothed). Large ``stiffness``
leaves the chain as it is (order 1) or corrects only a steady drift (order 2). ``q_w`` is 1 where the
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


def _difference_band(n: int, order: int) -> np.ndarray:
    """``D^T D`` for the ``order``-th difference operator ``D`` on ``n`` points, as a band ``M[i, k] =
    (D^T D)[i, i - k]``, ``k = 0..order``."""
    row = np.diff(np.eye(order + 1), n=order, axis=0)[0]  # [1, -1] or [1, -2, 1] (up to sign)
    band = np.zeros((n, order + 1))
    for r in range(max(n - order, 0)):  # row r of D touches points r .. r + order
        for a in range(order + 1):
            for b in range(a + 1):
                band[r + a, a - b] += row[a] * row[b]
    return band


def _solve_banded_spd(band: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``A x = rhs`` for a symmetric positive definite ``A`` given by its lower band ``band[i, k] = A[i, i - k]``
    (banded Cholesky: time and memory linear in the length)."""
    n, w = band.shape
    p = w - 1
    L = np.zeros((n, w))  # L[i, k] = chol[i, i - k]
    for i in range(n):
        for k in range(min(p, i), -1, -1):  # column j = i - k, left to right
            j = i - k
            s = band[i, k]
            for m in range(1, p - k + 1):  # sum over columns c = j - m shared by rows i and j
                if j - m < 0:
                    break
                s -= L[i, k + m] * L[j, m]
            if k == 0:
                if s <= 0:
                    raise np.linalg.LinAlgError("the fusion's system is not positive definite")
                L[i, 0] = np.sqrt(s)
            else:
                L[i, k] = s / L[j, 0]
    z = np.zeros(n)
    for i in range(n):
        z[i] = (rhs[i] - sum(L[i, k] * z[i - k] for k in range(1, min(p, i) + 1))) / L[i, 0]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        x[i] = (z[i] - sum(L[i + k, k] * x[i + k] for k in range(1, min(p, n - 1 - i) + 1))) / L[i, 0]
    return x


def fuse_log_scales(y: Any, weights: Any, stiffness: float, order: int = 2) -> np.ndarray:
    """The minimiser ``l`` of ``sum q_w (l_w - y_w)^2 + stiffness sum (D l)_w^2`` (see the module), ``D`` the
    first (``order`` 1: a correction that changes little from window to window) or second (``order`` 2:
    one whose rate of change changes little, so a chain that drifts at a steady rate is corrected in full)
    difference; one banded solve. A window with weight 0 takes its value from its neighbours. With no
    weight at all, zeros."""
    y = np.asarray(y, dtype=np.float64)
    q = np.asarray(weights, dtype=np.float64)
    if y.ndim != 1 or q.shape != y.shape:
        raise ValueError(f"y and weights must be 1-D of one length, got shapes {y.shape} and {q.shape}")
    if not np.isfinite(stiffness) or stiffness < 0:
        raise ValueError(f"stiffness must be >= 0 and finite, got {stiffness}")
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order}")
    if np.any(q < 0) or not np.all(np.isfinite(q)):
        raise ValueError("weights must be finite and >= 0")
    n = len(y)
    if n == 0 or q.sum() == 0:
        return np.zeros(n)
    y = np.where(q > 0, y, 0.0)
    band = float(stiffness) * _difference_band(n, order)
    # a ridge far below every other term keeps the system definite where the weights leave a direction
    # free (a window alone with stiffness 0, a slope with one measured window): that direction takes 0
    band[:, 0] += q + 1e-9
    return _solve_banded_spd(band, q * y)


def window_corrections(records: list[dict[str, Any] | None], stiffness: float, order: int = 2) -> dict[str, Any]:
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
    lw = fuse_log_scales(y, q, stiffness, order)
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

    from depthsync_tasks.method.latents import decoder

    if factor == 1.0:
        return latents
    dec = decoder(model)
    with torch.no_grad():
        return dec.encode(rescale(dec.decode(latents), factor, shift)).to(latents)
