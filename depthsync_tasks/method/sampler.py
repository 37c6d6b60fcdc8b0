"""The windowed, guided Euler sampler (DepthCrafter's procedure plus DepthSync's guidance).

Letters used in the shape comments: ``T`` frames of the window, ``C`` latent channels,
``h, w`` latent height and width, ``H, W`` image height and width, ``o`` frames shared with the
previous window (``overlap``).

One window (:func:`denoise_window`):

1. check the inputs;
2. encode the condition (RGB latents and per-frame image embeddings);
3. sigmas: ``model.schedule.sigmas(num_steps)``, ``num_steps + 1`` values ending at 0;
4. initial latents: ``z = noise * sigma_0`` (:func:`initial_noise`: one draw per window, or
   ``config.sampler.noise = "frame"``: per frame, so that the frames two windows share start from
   the same noise in both, as in DepthCrafter's pipeline, which rotates one noise buffer by the
   overlap so that the overlap gets the noise the previous window gave those frames). DepthCrafter / SVD scale
   the noise by the scheduler's ``init_noise_sigma = sqrt(sigma_max^2 + 1)`` (SVD-xt: 700.0007)
   and then, for the overlap, re-scale the same noise to ``sigmas[0]``; we use ``sigma_0`` for the
   whole window (relative difference 1e-6 at sigma_max = 700). For window ``k > 0`` the first
   ``o`` frames are ``prev.latents[-o:] + noise * sigma_0`` (DepthCrafter's "noise init from
   previous window");
5. denoising loop, for each step ``i`` with noise level ``sigma``:
   a. ``x0_hat = model.predict_clean(z, sigma, cond)``;
   b. at a geometry-guided step: backward geometry guidance (``x0_hat`` replaced by the encoding
      of the optimised depth);
   c. at a scale-guided step and when ``prev`` is given: forward scale guidance on ``x0_hat``;
   d. Euler step ``z <- z + (sigma_next - sigma) * (z - x0_hat) / sigma`` (the last step, to
      ``sigma = 0``, gives ``z = x0_hat``);
6. post-processing (``config.post``): least-squares scale+shift of the decoded window to
   ``prev``'s final values on the overlap, applied to the whole window; geometry optimisation of
   the final depth; re-encoded to latents;
7. decode the final latents to values ``[T,H,W]``.

Guided steps are indices into the ``num_steps`` steps, negative from the end (``[-2, -1]`` = the
last two of five); their learning rates are looked up by the same index as written in the
configuration (``lr["-2"]``).

Timing (seconds, ``WindowResult.timing``) is split into disjoint parts: ``condition`` (RGB VAE
encode and image embeddings), ``denoiser`` (``predict_clean``), ``vae`` (every ``decode`` /
``encode`` of depth, including those inside guidance and post-processing), ``scale_guidance``,
``geometry_guidance`` and ``post`` (their work apart from the VAE) and ``total``.

Progress (``progress``, optional): a callable given one dict per event, never required to
return anything, called synchronously from the loop (a consumer throttles itself). Every event
has ``stage`` (``"denoiser"``, ``"geometry"``, ``"scale"``, ``"post"``, ``"step_done"``,
``"done"``), ``step`` (1-based denoising step, 0 before the loop and in post-processing),
``num_steps`` and ``elapsed`` (seconds since the window began); geometry and post-processing
events also ``iter`` / ``iters`` (one event per optimiser iteration), ``step_done`` events
``seconds`` (that step's time), ``done`` events ``timing``.

Stitching (:func:`stitch_windows`): latents of consecutive windows are blended linearly across
each overlap (the current window's weight rising from 0 to 1) and the video is decoded once, as
DepthCrafter does.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import torch

from depthsync_tasks.geometry import default_intrinsics
from depthsync_tasks.method import guidance
from depthsync_tasks.method.config import Config, learning_rate
from depthsync_tasks.method.conflicts import config_conflict
from depthsync_tasks.method.latents import TimedVAE, ValueLatents
from depthsync_tasks.method.post import post_process
from depthsync_tasks.method.windows import WindowInputs, WindowResult
from depthsync_tasks.protocols import BaseDepthModel, is_regression


def resolve_steps(steps: list[int], num_steps: int, what: str) -> dict[int, int]:
    """Configured step indices -> ``{absolute index: configured index}``; errors name ``what``."""
    out: dict[int, int] = {}
    for s in steps:
        i = s + num_steps if s < 0 else s
        if not 0 <= i < num_steps:
            raise ValueError(f"{what} step {s} is outside the {num_steps} denoising steps")
        out[i] = s
    return out


def initial_noise(sampler, seed: int, start: int | None, shape: tuple[int, ...]) -> torch.Tensor:
    """A window's unit-variance initial noise ``shape = (T, C, h, w)`` on the CPU.

    ``sampler.noise == "window"``: one draw from ``seed`` (the window task passes
    ``sampler.seed + index``). ``"frame"``: frame ``start + j``'s noise is drawn from a generator
    seeded by ``(sampler.seed, start + j)`` alone, so it does not depend on the window plan.
    """
    if sampler.noise == "window":
        return torch.randn(shape, generator=torch.Generator().manual_seed(int(seed)), dtype=torch.float32)
    if sampler.noise != "frame":
        raise ValueError(f"sampler.noise must be 'window' or 'frame', got {sampler.noise!r}")
    if start is None or int(start) < 0:
        raise ValueError(f"sampler.noise='frame' needs the window's first frame index (start >= 0), got {start!r}")
    out = torch.empty(shape, dtype=torch.float32)
    for j in range(shape[0]):
        digest = hashlib.sha256(f"depthsync-frame-noise:{int(sampler.seed)}:{int(start) + j}".encode()).digest()
        out[j] = torch.randn(shape[1:], generator=torch.Generator().manual_seed(int.from_bytes(digest[:8], "little")))
    return out


def _check_inputs(model, rgb, prev, overlap, K, normals) -> None:
    if not isinstance(model, BaseDepthModel):
        raise TypeError(f"model must satisfy depthsync_tasks.protocols.BaseDepthModel, got {type(model).__name__}")
    if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4 or rgb.shape[1] != 3:
        raise ValueError(f"rgb must be a tensor [T,3,H,W], got {getattr(rgb, 'shape', type(rgb))}")
    T, _, H, W = rgb.shape
    m = model.resolution_multiple
    if H % m or W % m:
        raise ValueError(f"rgb height and width must be multiples of {m} for model {model.name!r}, got {H}x{W}")
    if overlap < 0 or (prev is not None and overlap >= T):
        raise ValueError(f"overlap must be in [0, {T}) for a window of {T} frames, got {overlap}")
    if prev is not None and overlap > 0:
        if prev.latents.shape[0] < overlap or tuple(prev.values.shape[1:]) != (H, W):
            raise ValueError(
                f"prev must hold at least overlap={overlap} frames of size {H}x{W}, got latents "
                f"{tuple(prev.latents.shape)} and values {tuple(prev.values.shape)}"
            )
    if K is not None and tuple(K.shape) != (3, 3):
        raise ValueError(f"K must be [3,3], got {tuple(K.shape)}")
    if normals is not None and tuple(normals.shape) != (T, 3, H, W):
        raise ValueError(f"normals must be [T,3,H,W] = {(T, 3, H, W)}, got {tuple(normals.shape)}")


@dataclass
class _Prepared:
    """A window's inputs checked and on the model's device: what both loops (diffusion and
    regression) and the post-processing read."""

    window: WindowInputs  # rgb float32, intrinsics [3,3] tensor or None, normals float32, on the device
    overlap: int  # 0 for a first window
    prev_values: torch.Tensor | None  # [o,H,W], the previous window's last o values


def _prepare(model: BaseDepthModel, window: WindowInputs, prev: WindowResult | None,
             need_intrinsics: bool) -> _Prepared:
    if not isinstance(window, WindowInputs):
        raise TypeError(f"window must be a depthsync_tasks.method.windows.WindowInputs, got {type(window).__name__}")
    rgb, K, normals = window.rgb, window.intrinsics, window.normals
    _check_inputs(model, rgb, prev, window.overlap, K, normals)
    device = getattr(model, "device", None) or rgb.device
    rgb = rgb.to(device=device, dtype=torch.float32)  # [T,3,H,W]
    T, _, H, W = rgb.shape
    o = window.overlap if prev is not None else 0
    if need_intrinsics and K is None:
        K = default_intrinsics(H, W)
    if K is not None:
        K = torch.as_tensor(K, dtype=torch.float32, device=device)  # [3,3]
    if normals is not None:
        normals = normals.to(device=device, dtype=torch.float32)  # [T,3,H,W]
    prev_values = prev.values[-o:].to(device=device, dtype=torch.float32) if o > 0 else None  # [o,H,W]
    return _Prepared(replace(window, rgb=rgb, intrinsics=K, normals=normals), o, prev_values)


def _chained_start(prev: WindowResult | None, overlap: int) -> int:
    """The first frame of a window that follows ``prev`` with ``overlap`` shared frames."""
    if prev is None:
        return 0
    info = prev.info or {}
    if info.get("start") is None or info.get("num_frames") is None:
        raise ValueError("sampler.noise='frame' needs the window's first frame index (start >= 0): pass start=, "
                         "or a prev window whose info records its start and num_frames")
    return int(info["start"]) + int(info["num_frames"]) - int(overlap)


@torch.no_grad()
def denoise_window(
    model: BaseDepthModel,
    window: WindowInputs,
    config: Config,
    prev: WindowResult | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> WindowResult:
    """Denoise one window with the configured guidance: the one per-window function of the project
    (the window task, :func:`depthsync_tasks.method.video.run_windows`, the Python API, the
    benchmarks and the tests all call it).

    Args:
        model: a :class:`~depthsync_tasks.protocols.BaseDepthModel`.
        window: the window's frames and what guidance reads of them (:class:`WindowInputs`).
        config: method configuration (``sampler``, ``scale``, ``geometry``, ``post`` are read).
        prev: the previous window's result, or ``None`` for the first window.
        progress: optional callback, one dict per denoising step and guidance iteration (see the
            module docstring).
    Returns:
        :class:`WindowResult` with latents ``[T,C,h,w]`` and values ``[T,H,W]`` on the CPU.
    """
    why = config_conflict(config)
    if why:
        raise ValueError(why)
    if is_regression(model):  # no diffusion schedule: one forward pass, then the same post-processing
        return _regress_window(model, window, config, prev, progress)
    t_start = time.perf_counter()
    timing = {k: 0.0 for k in ("condition", "denoiser", "vae", "scale_guidance", "geometry_guidance", "post")}
    vae = TimedVAE(model, timing)

    # 1. check inputs
    num_steps = config.sampler.num_steps
    report = _reporter(progress, num_steps, t_start)
    scale_steps = resolve_steps(config.scale.steps, num_steps, "scale") if config.scale.enabled else {}
    geometry_steps = resolve_steps(config.geometry.steps, num_steps, "geometry") if config.geometry.enabled else {}
    ready = _prepare(model, window, prev, bool(geometry_steps) or config.post.geometry)
    rgb, K, tracks, normals = ready.window.rgb, ready.window.intrinsics, ready.window.tracks, ready.window.normals
    o, prev_values, seed, start = ready.overlap, ready.prev_values, window.seed, window.start
    device = rgb.device
    T, _, H, W = rgb.shape
    h, w = H // model.latent_scale, W // model.latent_scale
    C = model.latent_channels

    # 2. encode the condition
    t0 = time.perf_counter()
    cond = model.encode_condition(rgb)
    timing["condition"] += time.perf_counter() - t0

    # 3. sigmas
    sigmas = model.schedule.sigmas(num_steps).tolist()  # num_steps + 1 values, sigmas[-1] = 0

    # 4. initial latents
    if config.sampler.noise == "frame" and start is None:
        start = _chained_start(prev, o)
    noise = initial_noise(config.sampler, seed, start, (T, C, h, w)).to(device)  # [T,C,h,w]
    z = noise * sigmas[0]  # [T,C,h,w]
    if o > 0:
        z[:o] = prev.latents[-o:].to(z) + noise[:o] * sigmas[0]  # [o,C,h,w] noise init from prev

    # 5. denoising loop
    steps_info: list[dict[str, Any]] = []
    x0_hat = z
    for i in range(num_steps):
        sigma, sigma_next = sigmas[i], sigmas[i + 1]
        t_step = time.perf_counter()
        # 5a. clean prediction
        t0 = time.perf_counter()
        x0_hat = model.predict_clean(z, sigma, cond)  # [T,C,h,w]
        timing["denoiser"] += time.perf_counter() - t0
        report("denoiser", i + 1, sigma=sigma)
        step_info: dict[str, Any] = {"step": i, "sigma": sigma}

        # 5b. geometry guidance (backward): substitute the encoding of the optimised depth
        if i in geometry_steps:
            t0, vae0 = time.perf_counter(), timing["vae"]
            lr = learning_rate(config.geometry.lr, geometry_steps[i], "geometry")
            with torch.enable_grad():
                x0_hat, ginfo = guidance.geometry_guidance(
                    vae, x0_hat, rgb, K, tracks, normals, config.geometry, lr, config.geometry.iters,
                    progress=report.iterations("geometry", i + 1),
                )
            timing["geometry_guidance"] += time.perf_counter() - t0 - (timing["vae"] - vae0)
            step_info["geometry"] = {"lr": lr, **ginfo}

        # 5c. scale guidance (forward), only after the first window
        if i in scale_steps and o > 0:
            t0, vae0 = time.perf_counter(), timing["vae"]
            base_lr = learning_rate(config.scale.lr, scale_steps[i], "scale")
            x0_hat, sinfo = guidance.scale_guidance(vae, x0_hat, sigma, prev_values, o, config.scale, base_lr)
            timing["scale_guidance"] += time.perf_counter() - t0 - (timing["vae"] - vae0)
            step_info["scale"] = sinfo
            report("scale", i + 1, iters=int(sinfo.get("iters", 0)))

        # 5d. Euler step (VE form)
        z = z + (sigma_next - sigma) * (z - x0_hat) / sigma  # [T,C,h,w]
        if len(step_info) > 2:
            steps_info.append(step_info)
        report("step_done", i + 1, seconds=time.perf_counter() - t_step)
    latents = z  # sigmas[-1] == 0: z == x0_hat of the last step

    # 6. post-processing
    latents, post_info = post_process(vae, model, latents, config, ready.window, prev, prev_values, timing, report)

    # 7. decode
    values = vae.decode(latents)  # [T,H,W]
    timing["total"] = time.perf_counter() - t_start
    report("done", num_steps, timing=dict(timing))
    info = {
        "seed": int(seed),
        "noise": config.sampler.noise,
        "start": None if start is None else int(start),
        "overlap": int(o),
        "sigmas": sigmas,
        "num_frames": int(T),
        "output_space": model.output_space,
        "steps": steps_info,
        "post": post_info,
    }
    return WindowResult(
        latents=latents.detach().float().cpu(), values=values.detach().float().cpu(), timing=timing,
        info=guidance.jsonable(info)
    )


class _Reporter:
    """The ``progress`` callback with the common fields filled in (a no-op without one)."""

    def __init__(self, progress, num_steps: int, t_start: float):
        self.progress, self.num_steps, self.t_start = progress, int(num_steps), t_start

    def __call__(self, stage: str, step: int, **extra: Any) -> None:
        if self.progress is not None:
            self.progress({"stage": stage, "step": int(step), "num_steps": self.num_steps,
                           "elapsed": time.perf_counter() - self.t_start, **extra})

    def iterations(self, stage: str, step: int) -> Callable[[int, int], None] | None:
        """A per-iteration callback ``(iter, iters)`` for the geometry optimiser, or None."""
        if self.progress is None:
            return None
        return lambda it, iters: self(stage, step, iter=int(it), iters=int(iters))


def _reporter(progress, num_steps: int, t_start: float) -> _Reporter:
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be callable or None, got {type(progress).__name__}")
    return _Reporter(progress, num_steps, t_start)


# ---------------------------------------------------------------------- regression models
class InLoopGuidanceError(ValueError):
    """In-loop guidance asked of a base model that has no denoising loop; one line saying why."""


def in_loop_guidance_refusal(name: str, config: Config) -> str | None:
    """The one-line reason a regression model ``name`` cannot run ``config``'s in-loop guidance
    (``None`` when ``config`` has none)."""
    guided = [n for n, sec in (("scale", config.scale), ("geometry", config.geometry)) if sec.enabled]
    if not guided:
        return None
    return (f"base model {name!r} is a per-frame regression network without a diffusion schedule, so in-loop "
            f"{' and '.join(guided)} guidance (which steers denoising steps) cannot apply; use --preset baseline, "
            "post-scale, post-geometry or post-both")


def check_guidance_applies(model: Any, config: Config) -> None:
    """Raise :class:`InLoopGuidanceError` when ``config`` guides denoising steps of a regression
    model (:class:`~depthsync_tasks.protocols.RegressionDepthModel`), which has none."""
    why = in_loop_guidance_refusal(model.name, config) if is_regression(model) else None
    if why:
        raise InLoopGuidanceError(why)


def _regress_window(model, window: WindowInputs, config: Config, prev: WindowResult | None,
                    progress=None) -> WindowResult:
    """One window of a regression model: ``predict`` once (the "denoiser" time), then the same
    post-processing and decode as a diffusion model's window, in the identity latent space."""
    t_start = time.perf_counter()
    report = _reporter(progress, 1, t_start)
    timing = {k: 0.0 for k in ("condition", "denoiser", "vae", "scale_guidance", "geometry_guidance", "post")}
    check_guidance_applies(model, config)
    ready = _prepare(model, window, prev, config.post.geometry)
    rgb, o, seed = ready.window.rgb, ready.overlap, window.seed
    T, _, H, W = rgb.shape
    t0 = time.perf_counter()
    values = model.predict(rgb).float()  # [T,H,W]
    timing["denoiser"] += time.perf_counter() - t0
    report("denoiser", 1)
    report("step_done", 1, seconds=time.perf_counter() - t0)
    if tuple(values.shape) != (T, H, W):
        raise ValueError(f"model {model.name!r}: predict returned {tuple(values.shape)}, expected {(T, H, W)}")
    space = ValueLatents(model)
    latents, post_info = post_process(space, model, space.encode(values), config, ready.window, prev,
                                      ready.prev_values, timing, report)
    values = space.decode(latents)
    timing["total"] = time.perf_counter() - t_start
    report("done", 1, timing=dict(timing))
    info = {"seed": int(seed), "overlap": int(o), "sigmas": [], "num_frames": int(T),
            "output_space": model.output_space, "steps": [], "post": post_info, "kind": "regression"}
    return WindowResult(latents=latents.detach().float().cpu(), values=values.detach().float().cpu(), timing=timing,
                        info=guidance.jsonable(info))
