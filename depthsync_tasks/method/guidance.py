r"""Scale guidance (forward, across windows) and geometry guidance (backward, within a window).

Both act on the clean prediction ``x0_hat [T,C,h,w]`` of a variance-exploding (VE) model
(``z = x0 + sigma * eps``, SVD's Euler scheduler) at one guided denoising step.

The paper's forward update in DDIM / epsilon form, and what it is in VE form
-------------------------------------------------------------------------------
The paper (Eqs. 1-2) writes, for DDIM with ``alpha = alpha_bar_t``::

    x0_hat = (z_t - sqrt(1 - alpha) * eps) / sqrt(alpha)                       (1)
    eps   <- eps + s * grad_{z_t} L(x0_hat)                                      (2)

with ``eps`` (the network output) held fixed when differentiating, as universal guidance does,
so ``d x0_hat / d z_t = 1 / sqrt(alpha)`` and ``grad_{z_t} L = grad_{x0} L / sqrt(alpha)``.
Putting the updated ``eps`` back into (1)::

    x0_hat <- x0_hat - s * sqrt(1 - alpha) / alpha * grad_{x0} L                 (3)

The same diffusion in VE form: ``z_VE = z_DDIM / sqrt(alpha)``, ``sigma^2 = (1 - alpha) / alpha``,
i.e. ``alpha = 1 / (1 + sigma^2)``, ``sqrt(1 - alpha) = sigma / sqrt(1 + sigma^2)``; ``x0`` and
``eps`` are the same objects in both forms (``z_VE = x0 + sigma * eps``). So (3) reads::

    x0_hat <- x0_hat - s * c(sigma) * grad_{x0} L,   c(sigma) = sigma * sqrt(1 + sigma^2)   (4)

and the noise prediction changes by ``eps <- eps - (x0_new - x0_hat) / sigma`` with ``z_VE`` fixed.
The Euler step ``z <- z + (sigma_next - sigma) * (z - x0_hat) / sigma`` uses
``(z - x0_hat) / sigma = eps``, so taking it with the updated ``x0_hat`` *is* the step with the
updated ``eps``. (Differentiating w.r.t. ``z_VE`` instead of the paper's ``z_t`` would give
``c = sigma``, a factor ``sqrt(1 + sigma^2)`` smaller; we keep the paper's gradient so its learning
rates mean what the paper means.) ``tests/test_guidance.py`` checks (4) against a DDIM-form
computation with autograd at matching sigma.

Closed form of the iterations
-----------------------------
For the scale loss ``L = mean((x0 - target)^2)`` over the ``n`` latent elements of the window,
``grad_{x0} L = 2 (x0 - target) / n``, so iteration ``k`` of (4) with step
``s_k = lr * decay ** (k // decay_every)`` maps the residual ``r = x0 - target`` to
``(1 - 2 s_k c / n) * r``: after ``K`` iterations ``r_K = P_K r_0`` with
``P_K = prod_{k<K} (1 - 2 s_k c / n)`` and the loss is ``L_k = L_0 * P_k^2``. Early stop (the loss
is evaluated before each update; the loop ends when ``L_k < early_stop``) is therefore a scalar
recurrence too: :func:`scale_guidance_closed_form` gives exactly what
:func:`scale_guidance_iterative` (autograd, step by step) gives, including the iteration count.
The threshold is ``scale.early_stop`` itself (``scale.early_stop_mode = "absolute"``, the paper's, in
its SVD latent units) or ``scale.early_stop_ratio * L_0`` ("relative", the same in every latent space:
it stops at the first ``k`` with ``P_k^2 < ratio``); :func:`early_stop_threshold` gives it.

Divergence: ``|1 - 2 s c / n| >= 1`` (i.e. ``s c / n >= 1``) makes the residual grow or
oscillate without decay. Both functions raise :class:`ScaleGuidanceDivergenceError` naming the
numbers. It happens when the paper's lr (tied to its window of ``n = 90*4*56*80`` latent
elements) is used on a much smaller window: use ``scale.lr_mode = "contraction"`` there, which
multiplies lr by ``n / PAPER_LATENT_ELEMENTS`` so that every iteration contracts the residual by
the same factor as in the paper's window.

The aligned target (decode ``x0_hat``, least-squares scale and shift of the overlap frames to the
previous window's final decoded values, ``aligned = s * values + t`` over the whole window,
encode) is computed once per guided step; the iterations run in latent space only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import torch

from depthsync_tasks.method.config import PAPER_LATENT_ELEMENTS, GeometryGuidanceConfig, ScaleGuidanceConfig


class ScaleGuidanceDivergenceError(ValueError):
    """The scale-guidance step size makes the iterations diverge (``|1 - 2 s c / n| >= 1``)."""


# ---------------------------------------------------------------------- the correspondence
def alpha_from_sigma(sigma: float) -> float:
    """DDIM ``alpha_bar`` of a VE noise level: ``alpha = 1 / (1 + sigma^2)``."""
    return 1.0 / (1.0 + float(sigma) ** 2)


def forward_guidance_factor(sigma: float) -> float:
    """``c(sigma) = sigma * sqrt(1 + sigma^2)`` (= ``sqrt(1 - alpha) / alpha`` of DDIM), eq. (4)."""
    sigma = float(sigma)
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0 for forward guidance, got {sigma}")
    return sigma * math.sqrt(1.0 + sigma * sigma)


def effective_lr(cfg: ScaleGuidanceConfig, base_lr: float, n: int) -> float:
    """The step size actually used: ``lr`` (``lr_mode="paper"``) or ``lr * n / PAPER_LATENT_ELEMENTS``
    (``lr_mode="contraction"``, the paper's per-iteration contraction at any window size)."""
    if cfg.lr_mode == "paper":
        return float(base_lr)
    if cfg.lr_mode == "contraction":
        return float(base_lr) * n / PAPER_LATENT_ELEMENTS
    raise ValueError(f"scale.lr_mode must be 'paper' or 'contraction', got {cfg.lr_mode!r}")


def step_sizes(lr: float, max_iters: int, decay: float, decay_every: int) -> list[float]:
    """``s_k = lr * decay ** (k // decay_every)`` for ``k < max_iters`` (the supplement's schedule)."""
    if max_iters < 0:
        raise ValueError(f"scale.max_iters must be >= 0, got {max_iters}")
    if decay_every < 1:
        raise ValueError(f"scale.decay_every must be >= 1, got {decay_every}")
    if not 0 < decay <= 1:
        raise ValueError(f"scale.decay must be in (0, 1], got {decay}")
    return [lr * decay ** (k // decay_every) for k in range(max_iters)]


def _check_convergent(lr: float, c: float, n: int) -> float:
    if lr < 0:
        raise ValueError(f"scale guidance lr must be >= 0, got {lr}")
    factor = 1.0 - 2.0 * lr * c / n
    if abs(factor) >= 1.0 and lr > 0:
        raise ScaleGuidanceDivergenceError(
            f"scale guidance diverges: each iteration multiplies the latent residual by 1 - 2*s*c/n = {factor:.4g} "
            f"(|.| >= 1) with s = lr = {lr:.4g}, c(sigma) = {c:.4g}, n = {n} latent elements. The paper's lr is tied "
            f"to its window of n = {PAPER_LATENT_ELEMENTS}; set scale.lr_mode = 'contraction' (lr * n / "
            f"{PAPER_LATENT_ELEMENTS}) or lower scale.lr."
        )
    return factor


def _prepare(x0, target, sigma, lr, max_iters, decay, decay_every) -> tuple[float, int, float, list[float]]:
    """Checks and constants shared by both scale-guidance paths: ``(c(sigma), n, factor, steps)``."""
    if x0.shape != target.shape:
        raise ValueError(f"target must have the shape of x0 {tuple(x0.shape)}, got {tuple(target.shape)}")
    c = forward_guidance_factor(sigma)
    n = x0.numel()
    factor = _check_convergent(lr, c, n)
    steps = step_sizes(lr, max_iters, decay, decay_every)
    return c, n, factor, steps


def _info(iters, loss0, loss, lr, c, n, factor, total, early_stop) -> dict[str, Any]:
    return {
        "iters": int(iters),
        "loss_initial": float(loss0),
        "loss_final": float(loss),
        "early_stopped": bool(loss < early_stop),
        "lr": float(lr),
        "c": float(c),
        "n": int(n),
        "contraction": float(factor),  # per-iteration residual factor at the base lr
        "contraction_total": float(total),  # residual factor of the whole loop, P_K
    }


def scale_guidance_iterative(
    x0: torch.Tensor,
    target: torch.Tensor,
    sigma: float,
    lr: float,
    max_iters: int,
    decay: float,
    decay_every: int,
    early_stop: float,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Forward scale guidance step by step: autograd on ``mean((x0 - target)^2)`` and eq. (4).

    Args:
        x0: clean prediction ``[T,C,h,w]``. target: aligned latent ``[T,C,h,w]`` (fixed).
        sigma: VE noise level of the step. lr: step size ``s`` (already :func:`effective_lr`).
    Returns:
        updated ``x0 [T,C,h,w]`` and an info dict (iterations used, initial/final loss, contraction).
    """
    c, n, factor, steps = _prepare(x0, target, sigma, lr, max_iters, decay, decay_every)
    x = x0.detach().clone()
    target = target.detach()
    iters = 0
    loss0 = None
    with torch.enable_grad():
        for k in range(max_iters + 1):
            x.requires_grad_(True)
            loss = torch.mean((x - target) ** 2)  # L, mean over the n latent elements
            loss_value = loss.item()
            if loss0 is None:
                loss0 = loss_value
            if loss_value < early_stop or k == max_iters:
                break
            (grad,) = torch.autograd.grad(loss, x)  # grad_{x0} L = 2 (x0 - target) / n
            x = (x - steps[k] * c * grad).detach()  # eq. (4)
            iters += 1
    x = x.detach()
    total = math.prod(1.0 - 2.0 * s * c / n for s in steps[:iters])
    return x, _info(iters, loss0, loss_value, lr, c, n, factor, total, early_stop)


def scale_guidance_closed_form(
    x0: torch.Tensor,
    target: torch.Tensor,
    sigma: float,
    lr: float,
    max_iters: int,
    decay: float,
    decay_every: int,
    early_stop: float,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Exact fast path of :func:`scale_guidance_iterative` (same arguments and result).

    ``L_k = L_0 * P_k^2`` with ``P_k = prod_{j<k} (1 - 2 s_j c / n)``; the loop stops at the first
    ``k`` with ``L_k < early_stop`` or at ``max_iters``; ``x0 <- target + P_K * (x0 - target)``.
    """
    c, n, factor, steps = _prepare(x0, target, sigma, lr, max_iters, decay, decay_every)
    residual = (x0.detach() - target.detach()).to(torch.float64)
    loss0 = torch.mean(residual**2).item()
    total = 1.0
    iters = 0
    loss = loss0
    for k in range(max_iters + 1):
        loss = loss0 * total * total
        if loss < early_stop or k == max_iters:
            break
        total *= 1.0 - 2.0 * steps[k] * c / n
        iters += 1
    x = (target.detach().to(torch.float64) + total * residual).to(x0.dtype)
    return x, _info(iters, loss0, loss, lr, c, n, factor, total, early_stop)


# ---------------------------------------------------------------------- scale guidance
@dataclass
class ScaleTarget:
    """The aligned pseudo-label of one guided step."""

    latents: torch.Tensor  # [T,C,h,w] encode(s * values + t)
    values: torch.Tensor  # [T,H,W] decode(x0_hat), before alignment
    scale: float
    shift: float


def scale_target(
    model: Any, x0_hat: torch.Tensor, prev_values: torch.Tensor, overlap: int, fit: str = "lstsq"
) -> ScaleTarget:
    """Decode ``x0_hat``, fit scale+shift of its first ``overlap`` frames to ``prev_values`` (the
    previous window's final decoded values of those frames, ``[overlap,H,W]``), apply it to the
    whole window and encode: the target latent ``[T,C,h,w]`` (computed once per guided step).
    ``fit``: ``"lstsq"`` (the paper's least squares) or ``"symmetric"`` (see
    ``alignment.symmetric_scale_shift``)."""
    from depthsync_tasks.geometry.alignment import fit_scale_shift

    values = model.decode(x0_hat)  # [T,H,W]
    if overlap < 1 or overlap > values.shape[0]:
        raise ValueError(f"overlap must be in [1, {values.shape[0]}] for scale guidance, got {overlap}")
    if tuple(prev_values.shape) != (overlap, *values.shape[1:]):
        raise ValueError(
            f"prev_values must be [overlap,H,W] = {(overlap, *values.shape[1:])}, got {tuple(prev_values.shape)}"
        )
    scale, shift = fit_scale_shift(values[:overlap], prev_values.to(values), method=fit)
    scale, shift = float(scale), float(shift)
    aligned = scale * values + shift  # [T,H,W] the whole window
    return ScaleTarget(latents=model.encode(aligned), values=values, scale=scale, shift=shift)


def scale_guidance(
    model: Any,
    x0_hat: torch.Tensor,
    sigma: float,
    prev_values: torch.Tensor,
    overlap: int,
    cfg: ScaleGuidanceConfig,
    base_lr: float,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """One guided step of forward scale guidance: target once, then the latent-space iterations
    (closed form when ``cfg.closed_form``). Returns the new ``x0_hat [T,C,h,w]`` and info with the
    fitted ``scale``/``shift``, iterations, losses and the contraction factor."""
    target = scale_target(model, x0_hat, prev_values, overlap, cfg.fit)
    lr = effective_lr(cfg, base_lr, x0_hat.numel())
    run = scale_guidance_closed_form if cfg.closed_form else scale_guidance_iterative
    target_latents = target.latents.to(x0_hat)
    mode, threshold = early_stop_threshold(cfg, model, x0_hat, target_latents)
    x0_new, info = run(x0_hat, target_latents, sigma, lr, cfg.max_iters, cfg.decay, cfg.decay_every, threshold)
    info.update(scale=target.scale, shift=target.shift, base_lr=float(base_lr), lr_mode=cfg.lr_mode)
    if cfg.early_stop_mode != "absolute":
        info.update(early_stop_mode=mode, early_stop_threshold=float(threshold))
    return x0_new, info


def paper_latent(model: Any) -> bool:
    """Whether ``model``'s latent space is the paper's (the SD / SVD VAE's: 4 channels at 1/8 of the
    resolution, in which the paper's absolute early stop 5e-4 was set): the model's own
    ``paper_latent`` attribute where it states one, else ``latent_channels == 4 and latent_scale == 8``."""
    stated = getattr(model, "paper_latent", None)
    if stated is not None:
        return bool(stated)
    return int(getattr(model, "latent_channels", 0)) == 4 and int(getattr(model, "latent_scale", 0)) == 8


def early_stop_threshold(
    cfg: ScaleGuidanceConfig, model: Any, x0: torch.Tensor, target: torch.Tensor
) -> tuple[str, float]:
    """The mode in force and the absolute loss below which the iterations stop (``cfg.early_stop_mode``):
    ``early_stop`` ("absolute"), or ``early_stop_ratio`` times the first loss ``mean((x0 - target)^2)``
    ("relative"); "auto" is "absolute" for a model in the paper's latent space (:func:`paper_latent`)."""
    mode = cfg.early_stop_mode
    if mode == "auto":
        mode = "absolute" if paper_latent(model) else "relative"
    if mode == "absolute":
        return mode, float(cfg.early_stop)
    if mode == "relative":
        loss0 = torch.mean((x0.detach().to(torch.float64) - target.detach().to(torch.float64)) ** 2).item()
        return mode, float(cfg.early_stop_ratio) * loss0
    raise ValueError(f"scale.early_stop_mode must be 'absolute', 'relative' or 'auto', got {cfg.early_stop_mode!r}")


# ---------------------------------------------------------------------- geometry guidance
def depth_from_model_values(values: torch.Tensor, output_space: str, cfg: GeometryGuidanceConfig) -> torch.Tensor:
    """Model-space values ``[T,H,W]`` -> depth ``[T,H,W]`` for the geometric losses.

    ``"disparity"`` (DepthCrafter): ``depth = 1 / max(disparity + cfg.disparity_shift,
    cfg.min_disparity * max(disparity))`` (``alignment.depth_from_disparity``); ``"depth"``: unchanged.
    """
    from depthsync_tasks.geometry.alignment import depth_from_disparity

    if output_space == "disparity":
        return depth_from_disparity(values, cfg.disparity_shift, cfg.min_disparity)
    if output_space == "depth":
        return values
    raise ValueError(f"model.output_space must be 'disparity' or 'depth', got {output_space!r}")


def model_values_from_depth(depth: torch.Tensor, output_space: str, cfg: GeometryGuidanceConfig) -> torch.Tensor:
    """Inverse of :func:`depth_from_model_values`: ``disparity = 1 / depth - cfg.disparity_shift``
    (pixels clamped at the minimum disparity come back at that minimum)."""
    from depthsync_tasks.geometry.alignment import disparity_from_depth

    if output_space == "disparity":
        return disparity_from_depth(depth, cfg.disparity_shift)
    if output_space == "depth":
        return depth
    raise ValueError(f"model.output_space must be 'disparity' or 'depth', got {output_space!r}")


def geometry_guidance(
    model: Any,
    x0_hat: torch.Tensor,
    rgb: torch.Tensor,
    K: torch.Tensor,
    tracks: Any,
    normals: torch.Tensor | None,
    cfg: GeometryGuidanceConfig,
    lr: float,
    iters: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Backward geometry guidance: decode ``x0_hat [T,C,h,w]`` -> values -> depth, optimise the depth
    (``losses.optimize_depth``), back to model values, encode: the substitute clean prediction
    ``[T,C,h,w]``, and the optimiser's info. ``progress(iter, iters)`` after every iteration."""
    values = model.decode(x0_hat)  # [T,H,W]
    depth, info = optimize_values(values, model.output_space, rgb, K, tracks, normals, cfg, lr, iters, progress)
    return model.encode(depth).to(x0_hat), info


def optimize_values(
    values: torch.Tensor,
    output_space: str,
    rgb: torch.Tensor,
    K: torch.Tensor,
    tracks: Any,
    normals: torch.Tensor | None,
    cfg: GeometryGuidanceConfig,
    lr: float,
    iters: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    poses: Any = None,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Geometry optimisation of model-space values ``[T,H,W]`` (disparity or depth): returns the
    optimised values ``[T,H,W]`` in the same space and the optimiser's info (json-able). ``poses``
    (camera-to-world ``[T,4,4]``) replace PnP (``losses.optimize_depth``); the values must then be in
    the poses' units (anchored)."""
    from depthsync_tasks.method.losses import optimize_depth

    depth = depth_from_model_values(values, output_space, cfg)
    depth_opt, info = optimize_depth(depth, rgb, K, tracks, normals, cfg, lr, iters, progress=progress, poses=poses)
    out = model_values_from_depth(depth_opt.to(values), output_space, cfg)
    return out, jsonable(info)


from depthsync_tasks.method.hashing import jsonable  # noqa: E402  (re-exported: sampler uses guidance.jsonable)
