"""The windowed Euler sampler: DepthCrafter's baseline procedure, the order of the guidance terms,
every preset on the toy SVD model, timing and info records, input errors."""
import json

import pytest
import torch

from test_guidance import AffineDriftModel, drifting_video

from depthsync_tasks.method import guidance
from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import WindowResult, denoise_window, initial_noise, resolve_steps
from depthsync_tasks.method.windows import WindowInputs
from depthsync_tasks.method.stitching import stitch_windows
from depthsync_tasks.method.windows import plan_windows

torch.set_num_threads(1)

TIMING_KEYS = {"condition", "denoiser", "vae", "scale_guidance", "geometry_guidance", "post", "total"}


class RecordingModel(AffineDriftModel):
    """Clean prediction that depends on z, recording every (z, sigma, x0_hat)."""

    def __init__(self):
        self.calls = []

    def predict_clean(self, z, sigma, cond):
        x0 = 0.5 * cond + 0.5 * z / (1 + sigma**2)
        self.calls.append((z.clone(), sigma, x0.clone()))
        return x0


def test_initial_latents_and_euler_steps_follow_depthcrafter():
    model = RecordingModel()
    cfg = presets()["baseline"].override({"sampler.noise": "window"})  # one draw from the window's seed
    rgb = drifting_video(8)
    prev = WindowResult(latents=torch.randn(8, 4, 8, 8), values=torch.rand(8, 16, 16))
    r = denoise_window(model, WindowInputs(rgb, overlap=3, seed=5), cfg, prev)
    sigmas = model.schedule.sigmas(5).tolist()
    noise = torch.randn((8, 4, 8, 8), generator=torch.Generator().manual_seed(5))
    z0 = model.calls[0][0]
    assert torch.allclose(z0[:3], prev.latents[-3:] + noise[:3] * sigmas[0])  # noise init from prev
    assert torch.allclose(z0[3:], noise[3:] * sigmas[0])
    assert [c[1] for c in model.calls] == sigmas[:-1]
    for i in range(4):
        z, s, x0 = model.calls[i]
        assert torch.allclose(model.calls[i + 1][0], z + (sigmas[i + 1] - s) * (z - x0) / s, rtol=1e-5, atol=1e-4)
    assert torch.allclose(r.latents, model.calls[-1][2], atol=1e-4)  # last step to sigma 0 gives x0_hat
    assert torch.allclose(r.values, model.decode(r.latents))
    assert r.info["overlap"] == 3 and r.info["output_space"] == "disparity"


def test_first_window_is_pure_noise():
    model = RecordingModel()
    cfg = presets()["baseline"].override({"sampler.noise": "window"})
    denoise_window(model, WindowInputs(drifting_video(8), overlap=3, seed=1), cfg)
    noise = torch.randn((8, 4, 8, 8), generator=torch.Generator().manual_seed(1))
    assert torch.allclose(model.calls[0][0], noise * 700.0, rtol=1e-6)


def test_frame_noise_gives_shared_frames_the_same_noise_in_both_windows():
    """``sampler.noise = "frame"``: window k+1's overlap starts from the noise window k gave those
    frames (DepthCrafter's pipeline), and a frame's noise does not depend on the window plan."""
    cfg = presets()["baseline"].override({"sampler.noise": "frame", "sampler.seed": 3})
    rgb = drifting_video(12)
    first_model, second_model = RecordingModel(), RecordingModel()
    first = denoise_window(first_model, WindowInputs(rgb[:8], seed=3, start=0), cfg)
    denoise_window(second_model, WindowInputs(rgb[4:], overlap=4, seed=4, start=4), cfg, first)
    sigma0 = first_model.schedule.sigmas(5)[0].item()
    noise_first = first_model.calls[0][0] / sigma0  # [8,...] the first window's noise
    z_second = second_model.calls[0][0]
    assert torch.allclose(z_second[:4], first.latents[-4:] + noise_first[4:] * sigma0, rtol=1e-6, atol=1e-3)
    # the same frames through another plan (start 2, 10 frames) get the same noise
    other = initial_noise(cfg.sampler, 99, 2, (10, 4, 8, 8))
    assert torch.equal(other[2:8], initial_noise(cfg.sampler, 0, 4, (6, 4, 8, 8)))
    assert torch.allclose(other[:6], noise_first[2:], atol=1e-6)
    # the seed moves every frame's noise; window mode ignores start and differs per window seed
    assert not torch.allclose(initial_noise(cfg.override({"sampler.seed": 4}).sampler, 0, 2, (10, 4, 8, 8)), other)
    window = presets()["baseline"].override({"sampler.noise": "window"}).sampler
    assert torch.equal(initial_noise(window, 5, None, (3, 2, 2, 2)),
                       torch.randn((3, 2, 2, 2), generator=torch.Generator().manual_seed(5)))
    # unit variance, no correlation between neighbouring frames
    big = initial_noise(cfg.sampler, 0, 0, (64, 4, 16, 16))
    assert abs(big.std().item() - 1) < 0.02 and abs(torch.corrcoef(big.reshape(64, -1))[0, 1].item()) < 0.1


def test_frame_noise_is_the_default_and_chains_the_window_start():
    """Without ``start`` a first window starts at frame 0 and a following one after ``prev``'s frames
    minus the overlap; a ``prev`` that does not record its start is an error, not a guess."""
    cfg = presets()["baseline"]
    assert cfg.sampler.noise == "frame" and presets()["paper"].sampler.noise == "frame"
    rgb = drifting_video(12)
    first = denoise_window(RecordingModel(), WindowInputs(rgb[:8], seed=0), cfg)
    second = denoise_window(RecordingModel(), WindowInputs(rgb[4:], overlap=4, seed=1), cfg, first)
    assert first.info["start"] == 0 and second.info["start"] == 4
    explicit = denoise_window(RecordingModel(), WindowInputs(rgb[4:], overlap=4, seed=1, start=4), cfg, first)
    assert torch.equal(explicit.latents, second.latents)
    first.info.pop("start")
    with pytest.raises(ValueError, match="sampler.noise='frame' needs the window's first frame index"):
        denoise_window(RecordingModel(), WindowInputs(rgb[4:], overlap=4, seed=1), cfg, first)
    with pytest.raises(ValueError, match="sampler.noise='frame' needs the window's first frame index"):
        initial_noise(cfg.sampler, 0, None, (2, 1, 2, 2))
    with pytest.raises(ValueError, match="sampler.noise"):
        presets()["baseline"].override({"sampler.noise": "clip"})


def test_geometry_runs_before_scale_at_the_guided_steps(monkeypatch):
    order = []
    geo, sca = guidance.geometry_guidance, guidance.scale_guidance
    monkeypatch.setattr(guidance, "geometry_guidance", lambda *a, **k: (order.append("geometry"), geo(*a, **k))[1])
    monkeypatch.setattr(guidance, "scale_guidance", lambda *a, **k: (order.append("scale"), sca(*a, **k))[1])
    cfg = presets()["paper"].override({"scale.lr_mode": "contraction", "geometry.iters": 2})
    model = AffineDriftModel()
    rgb = drifting_video(12)
    first = denoise_window(model, WindowInputs(rgb[:8], seed=0), cfg)
    assert order == ["geometry", "geometry"]  # no scale guidance without a previous window
    order.clear()
    second = denoise_window(model, WindowInputs(rgb[4:], overlap=4, seed=1), cfg, first)
    assert order == ["geometry", "scale", "geometry", "scale"]
    steps = second.info["steps"]
    assert [s["step"] for s in steps] == [3, 4]
    assert steps[0]["geometry"]["lr"] == 0.01 and steps[1]["geometry"]["lr"] == 0.02
    assert steps[0]["scale"]["base_lr"] == 6e4 and steps[1]["scale"]["base_lr"] == 1e6
    assert {"scale", "shift", "iters", "loss_final", "contraction"} <= set(steps[1]["scale"])


def test_resolve_steps():
    assert resolve_steps([-2, -1], 5, "scale") == {3: -2, 4: -1}
    assert resolve_steps([0, 4], 5, "scale") == {0: 0, 4: 4}
    with pytest.raises(ValueError, match="scale step -6 is outside the 5"):
        resolve_steps([-6], 5, "scale")


def test_missing_lr_key_is_named():
    cfg = presets()["scale"].override({"scale.steps": [-3], "scale.lr_mode": "contraction"})
    model = AffineDriftModel()
    rgb = drifting_video(12)
    first = denoise_window(model, WindowInputs(rgb[:8], seed=0), cfg)
    with pytest.raises(KeyError, match="scale.lr has no learning rate for step -3"):
        denoise_window(model, WindowInputs(rgb[4:], overlap=4, seed=1), cfg, first)


def test_input_errors():
    model = AffineDriftModel()
    cfg = presets()["baseline"]
    with pytest.raises(ValueError, match=r"rgb must be a tensor \[T,3,H,W\]"):
        denoise_window(model, WindowInputs(torch.rand(8, 16, 16), seed=0), cfg)
    with pytest.raises(ValueError, match="multiples of 2"):
        denoise_window(model, WindowInputs(torch.rand(8, 3, 15, 16), seed=0), cfg)
    with pytest.raises(TypeError, match="BaseDepthModel"):
        denoise_window(object(), WindowInputs(torch.rand(8, 3, 16, 16), seed=0), cfg)
    prev = WindowResult(latents=torch.zeros(2, 4, 8, 8), values=torch.zeros(2, 16, 16))
    with pytest.raises(ValueError, match="prev must hold at least overlap=3"):
        denoise_window(model, WindowInputs(torch.rand(8, 3, 16, 16), overlap=3, seed=0), cfg, prev)
    with pytest.raises(ValueError, match="results and windows"):
        stitch_windows(model, [prev], [(0, 2), (1, 3)])


# ---------------------------------------------------------------------- toy SVD model
@pytest.fixture(scope="module")
def toy():
    from depthsync_plugins.builtin.svd import ToySVDDepthModel

    return ToySVDDepthModel(seed=0)


# known-cameras: test_anchoring.py
@pytest.mark.parametrize("name", [n for n, c in presets().items() if not c.post.anchor])
def test_every_preset_runs_on_toy_model(toy, name):
    # toy window: n = 8*4*4*4 latent elements, far below the paper's 1.6 M, so the paper's lr
    # would diverge: keep the paper's per-iteration contraction instead (documented in guidance.py)
    cfg = presets()[name].override({"scale.lr_mode": "contraction", "geometry.iters": 3, "post.geometry_iters": 3})
    rgb = drifting_video(12, 32, 32)
    wins = plan_windows(12, 8, 4)
    results, prev = [], None
    for k, (s, e) in enumerate(wins):
        r = denoise_window(toy, WindowInputs(rgb[s:e], overlap=4 if k else 0, seed=k), cfg, prev)
        assert r.latents.shape == (e - s, 4, 4, 4) and r.values.shape == (e - s, 32, 32)
        assert set(r.timing) == TIMING_KEYS and r.timing["total"] >= r.timing["denoiser"] > 0
        json.dumps(r.info)
        results.append(r)
        prev = r
    out = stitch_windows(toy, results, wins)
    assert out.shape == (12, 32, 32) and torch.isfinite(out).all()
    if cfg.scale.enabled:
        assert all("scale" in s for s in results[1].info["steps"])
    if cfg.post.scale:
        assert "scale" in results[1].info["post"]
    if cfg.post.geometry:
        assert "geometry" in results[1].info["post"]


def test_paper_lr_on_toy_window_raises_divergence(toy):
    rgb = drifting_video(12, 32, 32)
    cfg = presets()["scale"]
    first = denoise_window(toy, WindowInputs(rgb[:8], seed=0), cfg)
    with pytest.raises(guidance.ScaleGuidanceDivergenceError, match="contraction"):
        denoise_window(toy, WindowInputs(rgb[4:], overlap=4, seed=1), cfg, first)
