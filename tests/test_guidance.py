"""Scale guidance (forward) and geometry guidance (backward): the DDIM <-> VE correspondence,
the closed form against the iterations, divergence, and their effect on an analytic model."""
import math

import pytest
import torch
import torch.nn.functional as F

from depthsync_tasks.geometry.alignment import lstsq_scale_shift
from depthsync_tasks.method import guidance
from depthsync_tasks.method.config import PAPER_LATENT_ELEMENTS, GeometryGuidanceConfig, ScaleGuidanceConfig
from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import denoise_window
from depthsync_tasks.method.windows import WindowInputs
from depthsync_tasks.method.stitching import stitch_windows
from depthsync_tasks.method.windows import plan_windows
from depthsync_tasks.protocols import BaseDepthModel, SigmaSchedule

torch.set_num_threads(1)


class AffineDriftModel:
    """Analytic model satisfying the protocol, deterministic: latents are the exact pixel
    unshuffle of ``2 v - 1``; the clean prediction is the window's 'true' disparity (mean RGB)
    normalised by its maximum over the window, so two windows differ in scale exactly as
    per-window affine normalisation makes them differ."""

    name, version = "affine-drift", "0"
    output_space, invariance = "disparity", "affine"
    latent_channels, latent_scale, resolution_multiple = 4, 2, 2
    default_resolution = (16, 16)
    schedule = SigmaSchedule(0.002, 700.0, 7.0)

    def encode_condition(self, rgb):
        d = rgb.mean(1)  # [T,H,W]
        return self.encode(d / d.max())

    def predict_clean(self, z, sigma, cond):
        return cond.clone()

    def encode(self, values):
        return F.pixel_unshuffle((values * 2 - 1)[:, None], 2)

    def decode(self, latents):
        return (F.pixel_shuffle(latents, 2)[:, 0] + 1) / 2


def drifting_video(T=12, H=16, W=16):
    g = torch.Generator().manual_seed(3)
    pattern = 0.2 + 0.2 * torch.rand(1, 3, H, W, generator=g)
    gain = (1 + 0.08 * torch.arange(T, dtype=torch.float32)).view(T, 1, 1, 1)
    return pattern * gain  # [T,3,H,W] in [0.2, 0.75], brightening: the per-window maximum differs


# ---------------------------------------------------------------------- the correspondence
@pytest.mark.parametrize("sigma", [0.002, 0.678, 15.6, 134.9])
def test_ve_update_equals_paper_ddim_eps_update(sigma):
    """Eq. (2) in DDIM form with autograd (eps fixed) == eq. (4) x0 <- x0 - s c(sigma) grad L."""
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(3, 4, 5, 6, generator=g, dtype=torch.float64)
    eps = torch.randn(x0.shape, generator=g, dtype=torch.float64)
    target = torch.randn(x0.shape, generator=g, dtype=torch.float64)
    c = guidance.forward_guidance_factor(sigma)
    s = 0.3 * x0.numel() / c  # a convergent step size at every sigma
    alpha = guidance.alpha_from_sigma(sigma)
    z_ve = x0 + sigma * eps
    z_ddim = (math.sqrt(alpha) * z_ve).requires_grad_(True)  # z_DDIM = sqrt(alpha) z_VE
    # DDIM: x0_hat(z_t) with eps held fixed, loss, gradient w.r.t. z_t, eps update, x0 again
    x0_ddim = (z_ddim - math.sqrt(1 - alpha) * eps) / math.sqrt(alpha)
    assert torch.allclose(x0_ddim, x0)
    loss = torch.mean((x0_ddim - target) ** 2)
    (grad_z,) = torch.autograd.grad(loss, z_ddim)
    eps_new = eps + s * grad_z
    x0_new_ddim = (z_ddim.detach() - math.sqrt(1 - alpha) * eps_new) / math.sqrt(alpha)
    # VE form
    assert c == pytest.approx(math.sqrt(1 - alpha) / alpha, rel=1e-12)
    x0_new_ve = x0 - s * c * 2 * (x0 - target) / x0.numel()
    assert torch.allclose(x0_new_ddim, x0_new_ve, rtol=1e-9, atol=1e-9)  # float64 round-off
    # the Euler step with the new x0 is the step with the new eps: (z - x0_new) / sigma == eps_new
    assert torch.allclose((z_ve - x0_new_ve) / sigma, eps_new, rtol=1e-7, atol=1e-7)
    # and the library's iterative implementation makes exactly this step
    x1, info = guidance.scale_guidance_iterative(x0, target, sigma, s, 1, 1.0, 100, 0.0)
    assert info["iters"] == 1 and torch.allclose(x1, x0_new_ve, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------- closed form
CASES = [
    # sigma, lr, max_iters, decay, decay_every, early_stop
    (0.678, 5.0, 1000, 0.98, 100, 5e-4),  # early stop
    (0.002, 900.0, 1000, 0.98, 100, 5e-4),  # slow contraction, runs all iterations
    (0.678, 40.0, 300, 0.9, 7, 1e-9),  # fast decay, early stop
    (15.6, 0.09, 50, 0.98, 10, 0.0),  # contraction factor negative (oscillating, convergent)
    (0.678, 0.0, 10, 0.98, 100, 0.0),  # lr 0: no change
]


@pytest.mark.parametrize("case", CASES)
def test_closed_form_matches_iterations(case):
    sigma, lr, max_iters, decay, every, stop = case
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(4, 4, 8, 8, generator=g, dtype=torch.float64) * 0.3
    target = torch.randn(x0.shape, generator=g, dtype=torch.float64) * 0.3
    xi, ii = guidance.scale_guidance_iterative(x0, target, sigma, lr, max_iters, decay, every, stop)
    xc, ic = guidance.scale_guidance_closed_form(x0, target, sigma, lr, max_iters, decay, every, stop)
    assert ii["iters"] == ic["iters"]
    assert torch.allclose(xi, xc, rtol=1e-9, atol=1e-12)
    assert ii["loss_final"] == pytest.approx(ic["loss_final"], rel=1e-8, abs=1e-15)
    assert ii["contraction_total"] == pytest.approx(ic["contraction_total"], rel=1e-12)
    if stop > 0 and ic["iters"] < max_iters:
        assert ic["loss_final"] < stop and ic["early_stopped"]


def test_closed_form_matches_iterations_float32_early_stop_count():
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(8, 4, 8, 8, generator=g)
    target = x0 + 0.2 * torch.randn(x0.shape, generator=g)
    n = x0.numel()
    lr = 6e4 * n / PAPER_LATENT_ELEMENTS  # the paper's contraction at the second-to-last step
    args = (0.678, lr, 1000, 0.98, 100, 5e-4)
    xi, ii = guidance.scale_guidance_iterative(x0, target, *args)
    xc, ic = guidance.scale_guidance_closed_form(x0, target, *args)
    assert xc.dtype == torch.float32
    assert ii["iters"] == ic["iters"] > 10
    assert torch.allclose(xi, xc, atol=2e-6)


def test_contraction_per_iteration_is_the_papers():
    c = guidance.forward_guidance_factor(0.002)
    cfg = ScaleGuidanceConfig(lr_mode="contraction")
    n_toy = 8 * 4 * 8 * 8
    lr = guidance.effective_lr(cfg, 1e6, n_toy)
    assert 1 - 2 * lr * c / n_toy == pytest.approx(1 - 2 * 1e6 * c / PAPER_LATENT_ELEMENTS)
    assert guidance.effective_lr(ScaleGuidanceConfig(), 1e6, n_toy) == 1e6
    with pytest.raises(ValueError, match="lr_mode"):
        guidance.effective_lr(ScaleGuidanceConfig(lr_mode="other"), 1.0, 10)


def test_divergence_raises_clear_error():
    x0 = torch.zeros(2, 4, 4, 4)
    target = torch.ones_like(x0)
    n = x0.numel()
    c = guidance.forward_guidance_factor(0.678)
    lr = n / c  # 1 - 2 s c / n = -1
    for fn in (guidance.scale_guidance_iterative, guidance.scale_guidance_closed_form):
        with pytest.raises(guidance.ScaleGuidanceDivergenceError, match="diverges.*lr_mode = 'contraction'"):
            fn(x0, target, 0.678, lr, 10, 0.98, 100, 5e-4)
    # the paper's lr at the second-to-last step on a toy window diverges; contraction mode does not
    with pytest.raises(guidance.ScaleGuidanceDivergenceError):
        guidance.scale_guidance_closed_form(x0, target, 0.678, 6e4, 10, 0.98, 100, 5e-4)
    with pytest.raises(ValueError, match="lr must be >= 0"):
        guidance.scale_guidance_closed_form(x0, target, 0.678, -1.0, 10, 0.98, 100, 5e-4)


def test_paper_lrs_converge_at_paper_window_size():
    """At n = PAPER_LATENT_ELEMENTS the paper's lrs contract (no divergence) at both guided steps."""
    sig = SigmaSchedule().sigmas(5)
    for step, lr in ((-2, 6e4), (-1, 1e6)):
        f = 1 - 2 * lr * guidance.forward_guidance_factor(float(sig[5 + step])) / PAPER_LATENT_ELEMENTS
        assert 0 < f < 1


# ---------------------------------------------------------------------- on an analytic model
def run_two_windows(cfg):
    model = AffineDriftModel()
    assert isinstance(model, BaseDepthModel)
    rgb = drifting_video()
    wins = plan_windows(12, 8, 4)
    results, prev = [], None
    for k, (s, e) in enumerate(wins):
        r = denoise_window(model, WindowInputs(rgb[s:e], overlap=4 if k else 0, seed=k), cfg, prev)
        results.append(r)
        prev = r
    return model, wins, results


def overlap_stats(results):
    a, b = results[0].values[-4:], results[1].values[:4]
    scale, _ = lstsq_scale_shift(b, a)
    return float((a - b).abs().mean()), float(scale)


def test_scale_guidance_reduces_cross_window_residual():
    base_cfg = presets()["baseline"]
    guided_cfg = presets()["scale"].override({"scale.lr_mode": "contraction"})
    _, _, base = run_two_windows(base_cfg)
    _, _, guided = run_two_windows(guided_cfg)
    res_base, scale_base = overlap_stats(base)
    res_guided, scale_guided = overlap_stats(guided)
    assert abs(scale_base - 1) > 0.05  # the windows really disagree in scale
    assert res_guided < 0.5 * res_base
    assert abs(scale_guided - 1) < 0.5 * abs(scale_base - 1)
    steps = guided[1].info["steps"]
    assert [s["step"] for s in steps] == [3, 4]
    for s in steps:
        assert s["scale"]["iters"] > 0 and s["scale"]["loss_final"] < s["scale"]["loss_initial"]
        assert 0 < s["scale"]["contraction"] < 1
    assert "steps" in guided[0].info and guided[0].info["steps"] == []  # no prev: no scale guidance


def test_scale_guidance_iterative_and_closed_form_agree_in_sampler():
    cfg = presets()["scale"].override({"scale.lr_mode": "contraction"})
    _, _, a = run_two_windows(cfg.override({"scale.closed_form": True}))
    _, _, b = run_two_windows(cfg.override({"scale.closed_form": False}))
    assert torch.allclose(a[1].latents, b[1].latents, atol=1e-5)
    assert [s["scale"]["iters"] for s in a[1].info["steps"]] == [s["scale"]["iters"] for s in b[1].info["steps"]]


def test_post_scale_aligns_overlap_exactly_on_lossless_model():
    _, _, res = run_two_windows(presets()["post-scale"])
    _, scale = overlap_stats(res)
    assert scale == pytest.approx(1.0, abs=1e-4)
    assert "scale" in res[1].info["post"]


def test_scale_target_fits_overlap():
    model = AffineDriftModel()
    rgb = drifting_video(8)
    x0 = model.encode_condition(rgb)
    prev_values = 0.5 * model.decode(x0)[:3] + 0.1
    tgt = guidance.scale_target(model, x0, prev_values, 3)
    assert tgt.scale == pytest.approx(0.5, rel=1e-5) and tgt.shift == pytest.approx(0.1, abs=1e-5)
    assert torch.allclose(model.decode(tgt.latents)[:3], prev_values, atol=1e-6)
    with pytest.raises(ValueError, match="prev_values"):
        guidance.scale_target(model, x0, prev_values[:2], 3)


# ---------------------------------------------------------------------- geometry guidance
def test_geometry_guidance_round_trip_and_effect():
    model = AffineDriftModel()
    rgb = drifting_video(6)
    x0 = model.encode_condition(rgb)
    cfg = GeometryGuidanceConfig()
    K = torch.tensor([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]])
    same, info0 = guidance.geometry_guidance(model, x0, rgb, K, None, None, cfg, 0.01, iters=0)
    assert torch.allclose(same, x0, atol=1e-5)  # disparity -> depth -> disparity is exact off the floor
    noisy = x0 + 0.05 * torch.randn(x0.shape, generator=torch.Generator().manual_seed(0))
    out, info = guidance.geometry_guidance(model, noisy, rgb, K, None, None, cfg, 0.02, iters=20)
    assert out.shape == x0.shape
    assert info["final"]["smoothness"] < info["initial"]["smoothness"]


def test_depth_conversion_is_explicit():
    cfg = GeometryGuidanceConfig(disparity_shift=0.1, min_disparity=0.01)
    disp = torch.tensor([[[0.5, 1.0], [0.2, 0.0]]])
    depth = guidance.depth_from_model_values(disp, "disparity", cfg)
    assert torch.allclose(depth, 1 / torch.tensor([[[0.6, 1.1], [0.3, 0.1]]]))
    assert torch.allclose(guidance.model_values_from_depth(depth, "disparity", cfg), disp, atol=1e-6)
    assert guidance.depth_from_model_values(disp + 1, "depth", cfg) is not None
    assert torch.equal(guidance.depth_from_model_values(disp + 1, "depth", cfg), disp + 1)
    with pytest.raises(ValueError, match="output_space"):
        guidance.depth_from_model_values(disp, "metric", cfg)


def test_stitch_on_lossless_model_blends_linearly():
    model, wins, res = run_two_windows(presets()["baseline"])
    out = stitch_windows(model, res, wins)
    w = torch.linspace(0, 1, 4).view(4, 1, 1)
    assert torch.allclose(out[4:8], w * res[1].values[:4] + (1 - w) * res[0].values[4:], atol=1e-6)
    assert torch.allclose(out[:4], res[0].values[:4]) and torch.allclose(out[8:], res[1].values[4:])
