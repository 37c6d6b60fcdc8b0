r"""The oracle base model's mathematics: an exact posterior-mean denoiser and a belief with seeded errors.

The oracle (``--model oracle``, ``depthsync_plugins.builtin.oracle``) is an **instrument for testing
DepthSync, not a depth estimator**: it reads the input's ground truth. Its derivation is written
out in ``docs/oracle.md``; in short:

Model of a window. The window's clean latent ``x`` (``[T,C,h,w]``, ``N`` elements) is an unknown
affine map of the model's *belief* latent ``b`` (same shape)::

    x = a * b + c,        (a, c) ~ N(mu, Sigma)        (one (a, c) per window)

and the variance-exploding noisy latent is ``z = x + sigma * n``, ``n ~ N(0, I)`` per element. With
the design ``D = [b, 1]`` (``N x 2``) this is Bayesian linear regression of ``z`` on ``D``; the
posterior of ``theta = (a, c)`` is Gaussian with::

    P = Sigma^-1 + D^T D / sigma^2                     (posterior precision, 2 x 2)
    m = P^-1 (Sigma^-1 mu + D^T z / sigma^2)           (posterior mean)

and, since ``x`` is linear in ``theta``, the exact posterior mean of the clean latent (the MMSE
denoiser, what a perfectly trained network of this data would output) is ``x0_hat = m_a * b + m_c``.
``D^T D = [[sum b^2, sum b], [sum b, N]]`` and ``D^T z = [sum b z, sum z]``: five sums over the window.
Multiplying through by ``sigma^2`` gives the form solved here,
``(sigma^2 Sigma^-1 + D^T D) m = sigma^2 Sigma^-1 mu + D^T z``, which is finite at both ends:
``sigma -> 0`` gives the least-squares affine fit of ``z`` on ``b`` and ``sigma -> inf`` the prior mean.

The belief (:func:`belief`) is the window's ground-truth disparity with seeded, structured errors
(edge blur, a per-frame scale random walk, a low-frequency field, pixel noise), then normalised to
``[0, 1]`` over the window as DepthCrafter's output is. Every random draw is seeded by the frame and
by the window (its first frame), mixed with weight ``shared``: a frame two windows share gets
correlated, not identical, errors in each.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

__all__ = ["AffinePrior", "BeliefErrors", "affine_posterior", "belief", "disparity_from_gt", "posterior_mean_map",
           "SETTINGS", "stationary_walk"]


# ---------------------------------------------------------------------- the posterior
@dataclass(frozen=True)
class AffinePrior:
    """Gaussian prior of a window's affine map ``(a, c)`` in latent units: mean ``(scale_mean,
    shift_mean)``, standard deviations ``scale_sd`` and ``shift_sd``, correlation ``corr``."""

    scale_mean: float = 1.0
    shift_mean: float = 0.0
    scale_sd: float = 0.1
    shift_sd: float = 0.1
    corr: float = 0.0

    def __post_init__(self) -> None:
        if not (self.scale_sd > 0 and self.shift_sd > 0):
            raise ValueError(f"prior standard deviations must be > 0, got {self.scale_sd}, {self.shift_sd}")
        if not -1 < self.corr < 1:
            raise ValueError(f"prior correlation must be in (-1, 1), got {self.corr}")

    @property
    def mean(self) -> torch.Tensor:
        return torch.tensor([self.scale_mean, self.shift_mean], dtype=torch.float64)

    @property
    def cov(self) -> torch.Tensor:
        sa, sc = self.scale_sd, self.shift_sd
        return torch.tensor([[sa * sa, self.corr * sa * sc], [self.corr * sa * sc, sc * sc]], dtype=torch.float64)


def affine_posterior(
    z: torch.Tensor, b: torch.Tensor, sigma: float, prior: AffinePrior
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior mean ``[2]`` and covariance ``[2,2]`` (float64) of ``(a, c)`` given ``z = a b + c + sigma n``.

    ``z`` and ``b`` are any tensors of one shape (a window's latents ``[T,C,h,w]``); ``sigma >= 0``
    (``0``: the least-squares fit, which needs a non-constant ``b``; ``inf``: the prior)."""
    if z.shape != b.shape:
        raise ValueError(f"z and b must have one shape, got {tuple(z.shape)} and {tuple(b.shape)}")
    sigma = float(sigma)
    if not sigma >= 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    mu, cov = prior.mean, prior.cov
    if sigma == float("inf"):
        return mu, cov
    zz, bb = z.detach().to(torch.float64).reshape(-1), b.detach().to(torch.float64).reshape(-1)
    n = float(zz.numel())
    sb, sz = bb.sum(), zz.sum()
    dtd = torch.stack([torch.stack([(bb * bb).sum(), sb]), torch.stack([sb, torch.tensor(n, dtype=torch.float64)])])
    dtz = torch.stack([(bb * zz).sum(), sz])
    prec0 = torch.linalg.inv(cov)
    s2 = sigma * sigma
    lhs = s2 * prec0 + dtd  # sigma^2 * P
    mean = torch.linalg.solve(lhs, s2 * (prec0 @ mu) + dtz)
    post_cov = s2 * torch.linalg.inv(lhs) if sigma > 0 else torch.zeros(2, 2, dtype=torch.float64)
    return mean, post_cov


def posterior_mean_map(z: torch.Tensor, b: torch.Tensor, sigma: float, prior: AffinePrior) -> torch.Tensor:
    """The exact MMSE denoiser ``x0_hat = E[a|z] b + E[c|z]`` (shape and dtype of ``z``)."""
    mean, _ = affine_posterior(z, b, sigma, prior)
    return (mean[0] * b.to(torch.float64) + mean[1]).to(z.dtype)


# ---------------------------------------------------------------------- the belief
@dataclass(frozen=True)
class BeliefErrors:
    """Magnitudes of the belief's errors; ``error`` multiplies the four error magnitudes together.

    Attributes:
        normalise: min-max normalise the belief over the window (DepthCrafter's output is); False
            keeps the ground truth's disparity units (1/m), for checking what normalisation costs.
        scale_walk: standard deviation of the per-frame increment of the log-scale random walk
            inside the window (the walk is centred on the window: its mean log-scale is 0).
        walk_memory: 0 (the default): the walk starts afresh at each window's first frame from the
            increments of the window's frames. ``> 0`` (frames): a stationary walk, an AR(1) process
            in the frame index ``s_f = rho s_(f-1) + scale_walk eps_f``, ``rho = exp(-1/walk_memory)``,
            running through the whole video (a frame's scale error is a property of the frame and of
            its recent past, bounded; the sum is truncated where ``rho^k < 1e-4``).
        field: standard deviation of the low-frequency log-disparity field (a ``field_cells`` grid,
            cubic upsampling); its window part is shared by the window's frames, its frame part not.
        noise: standard deviation of the per-pixel multiplicative log-noise.
        blur: Gaussian blur of the disparity (pixels at processing resolution): soft depth edges.
        shared: weight in ``[0, 1]`` of the frame-seeded part of each draw (the rest is seeded by
            frame and window): the correlation of a shared frame's errors in its two windows.
        error: one dial for ``scale_walk``, ``field``, ``noise`` and ``blur``.
        field_cells: ``(rows, cols)`` of the low-frequency field's grid.
        seed: the base seed.
    """

    normalise: bool = True
    scale_walk: float = 0.02
    field: float = 0.05
    noise: float = 0.02
    blur: float = 0.0
    shared: float = 0.5
    error: float = 1.0
    walk_memory: float = 0.0
    field_cells: tuple[int, int] = (3, 4)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("scale_walk", "field", "noise", "blur", "error", "walk_memory"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v < float("inf")):
                raise ValueError(f"oracle: {name} must be a number >= 0, got {v!r}")
        if not 0 <= self.shared <= 1:
            raise ValueError(f"oracle: shared must be in [0, 1], got {self.shared!r}")
        if len(self.field_cells) != 2 or min(self.field_cells) < 1:
            raise ValueError(f"oracle: field_cells must be two ints >= 1, got {self.field_cells!r}")

    def scaled(self) -> "BeliefErrors":
        """The magnitudes with ``error`` applied (``error`` then 1)."""
        e = float(self.error)
        return replace(self, scale_walk=self.scale_walk * e, field=self.field * e, noise=self.noise * e,
                       blur=self.blur * e, error=1.0)


#: frozen sets of the error magnitudes (plugin option ``setting=NAME``; ``error`` scales them as it scales the
#: defaults). ``depthcrafter``: calibrated on ``baseline`` on validation data to DepthCrafter's figures in the
#: paper (docs/oracle.md, "Calibration to DepthCrafter"; benchmarks/studies/oracle/calibrate.py).
SETTINGS: dict[str, dict[str, float]] = {
    "depthcrafter": {"scale_walk": 0.02, "walk_memory": 30.0, "field": 0.15, "noise": 0.02, "blur": 0.0,
                     "shared": 0.9, "prior_scale": 0.03, "prior_shift": 0.03},
}

_TAGS = {"walk": 1, "field": 2, "noise": 3}


def _normal(seed: int, tag: str, frame: int, window: int | None, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal draws seeded by ``(seed, tag, frame)`` and, when ``window`` is given, the window."""
    parts = [int(seed), _TAGS[tag], int(frame), -1 if window is None else int(window)]
    digest = hashlib.sha256(("oracle:" + ":".join(map(str, parts))).encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little")).standard_normal(shape)


def _mixed(errors: BeliefErrors, tag: str, frame: int, window: int, shape: tuple[int, ...]) -> np.ndarray:
    """``sqrt(shared) * frame draw + sqrt(1 - shared) * (frame, window) draw``: unit variance, and
    correlation ``shared`` between the draws of one frame in two windows."""
    w = float(errors.shared)
    return np.sqrt(w) * _normal(errors.seed, tag, frame, None, shape) + \
        np.sqrt(1.0 - w) * _normal(errors.seed, tag, frame, window, shape)


def stationary_walk(errors: BeliefErrors, frames: list[int], window: int) -> np.ndarray:
    """The log-scale of each frame under ``walk_memory > 0`` (``[T]``, before centring): the AR(1)
    process ``s_f = sum_k rho^(f-k) scale_walk eps_k`` over ``k <= f``, truncated at ``rho^k < 1e-4``,
    with ``eps_k`` mixed from frame-seeded and (frame, window)-seeded draws with weight ``shared``
    (:func:`_mixed`); the increments before a window's first frame are drawn like the others, so the
    process is stationary from frame 0 on."""
    rho = float(np.exp(-1.0 / errors.walk_memory))
    K = int(np.ceil(np.log(1e-4) / np.log(rho))) if rho > 0 else 1
    lo, hi = min(frames) - K + 1, max(frames)
    eps = np.array([_mixed(errors, "walk", f, window, (1,))[0] for f in range(lo, hi + 1)])
    weights = rho ** np.arange(K)
    out = []
    for f in frames:
        i = f - lo
        out.append(float(np.dot(weights, eps[i - K + 1:i + 1][::-1])))
    return np.asarray(out) * errors.scale_walk


def disparity_from_gt(depth: np.ndarray) -> np.ndarray:
    """Ground-truth depth ``[T,H,W]`` (metres, ``<= 0`` or non-finite = invalid) -> disparity
    ``[T,H,W]`` float64 (1/m) with the invalid pixels filled from their valid neighbourhood
    (normalised Gaussian filtering at growing scales; a frame without any valid pixel gets 1)."""
    d = np.asarray(depth, np.float64)
    valid = np.isfinite(d) & (d > 0)
    disp = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0)
    out = disp.copy()
    for t in range(d.shape[0]):
        m = valid[t].astype(np.float64)
        if m.all():
            continue
        if not m.any():
            out[t] = 1.0
            continue
        filled = disp[t].copy()
        todo = ~valid[t]
        s = 2.0
        while todo.any():
            num = cv2.GaussianBlur(disp[t] * m, (0, 0), s)
            den = cv2.GaussianBlur(m, (0, 0), s)
            ok = todo & (den > 1e-6)
            filled[ok] = num[ok] / den[ok]
            todo &= ~ok
            s *= 2.0
            if s > 4 * max(d.shape[1:]):
                filled[todo] = float(np.median(disp[t][valid[t]]))
                break
        out[t] = filled
    return out


def belief(disparity: np.ndarray, frames: list[int], window: int, errors: BeliefErrors) -> np.ndarray:
    """The model's belief of a window: ``[T,H,W]`` float32 (in ``[0, 1]`` when normalised).

    Args:
        disparity: the window's true disparity ``[T,H,W]`` (> 0, holes filled: :func:`disparity_from_gt`).
        frames: each frame's index in the input (``T`` ints): seeds the frame-level draws.
        window: the window's identity (its first frame's index): seeds the window-level draws.
        errors: the magnitudes (:class:`BeliefErrors`; ``error`` is applied here).
    """
    d = np.asarray(disparity, np.float64)
    if d.ndim != 3 or len(frames) != d.shape[0]:
        raise ValueError(f"disparity must be [T,H,W] with one frame index per frame, got {d.shape} and {len(frames)}")
    e = errors.scaled()
    T, H, W = d.shape
    logd = np.log(np.maximum(d, 1e-12))
    if e.blur > 0:  # soft edges: blur the disparity itself
        logd = np.log(np.maximum(np.stack([cv2.GaussianBlur(np.exp(x), (0, 0), e.blur) for x in logd]), 1e-12))
    if e.scale_walk > 0 and e.walk_memory > 0:  # stationary per-frame log-scale walk through the video
        walk = stationary_walk(e, list(frames), window)
        logd = logd + (walk - walk.mean())[:, None, None]
    elif e.scale_walk > 0 and T > 1:  # per-frame log-scale random walk, centred on the window
        steps = np.array([_mixed(e, "walk", f, window, (1,))[0] for f in frames[1:]]) * e.scale_walk
        walk = np.concatenate([[0.0], np.cumsum(steps)])
        logd = logd + (walk - walk.mean())[:, None, None]
    if e.field > 0:  # low-frequency field: window part shared by the window's frames, frame part per frame
        rows, cols = e.field_cells
        w_part = _normal(e.seed, "field", -1, window, (rows, cols))
        for t, f in enumerate(frames):
            f_part = _normal(e.seed, "field", f, None, (rows, cols))
            grid = (np.sqrt(e.shared) * f_part + np.sqrt(1 - e.shared) * w_part) * e.field
            logd[t] += cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC)
    if e.noise > 0:
        for t, f in enumerate(frames):
            logd[t] += _mixed(e, "noise", f, window, (H, W)) * e.noise
    out = np.exp(logd)
    if e.normalise:
        lo, hi = float(out.min()), float(out.max())
        out = (out - lo) / (hi - lo) if hi > lo else np.full_like(out, 0.5)
    return out.astype(np.float32)
