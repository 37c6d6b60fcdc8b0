"""Marigold depth and normals (diffusers) at toy size through the real loaders: the DDIM schedule
as VE sigmas (an Euler step equals DDIM's), windows with scale and geometry guidance in the loop,
and normals in the project's camera-facing convention."""
import math

import pytest
import torch

from diffusers import DDIMScheduler

from depthsync_plugins import get_registry
from depthsync_plugins.builtin import marigold as mg
from depthsync_plugins.builtin.locate import WeightsNotFoundError

from depthsync_tasks.geometry.camera import normals_from_depth
from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import denoise_window
from depthsync_tasks.method.windows import WindowInputs
from depthsync_tasks.protocols import BaseDepthModel, NormalEstimator, is_regression

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("marigold")
    return {"depth": mg.save_toy(root / "marigold-depth-v1-1", "depth"),
            "eps": mg.save_toy(root / "eps", "depth", prediction_type="epsilon"),
            "normals": mg.save_toy(root / "marigold-normals-v1-1", "normals")}


@pytest.fixture(scope="module")
def model(dirs):
    return get_registry().create("model", "marigold", path=str(dirs["depth"]), device="cpu")


def test_loads_in_the_hub_layout(model, dirs):
    for sub in ("model_index.json", "unet", "vae", "scheduler", "text_encoder", "tokenizer"):
        assert (dirs["depth"] / sub).exists()
    assert isinstance(model, BaseDepthModel) and not is_regression(model)
    assert (model.output_space, model.invariance, model.prediction_type) == ("depth", "affine", "v_prediction")
    assert (model.latent_channels, model.latent_scale, model.resolution_multiple) == (4, 8, 16)
    assert model.version == mg.depth_version_for(path=str(dirs["depth"]))
    assert model.text.shape == (1, 2, 32)  # the empty prompt: BOS, EOS


@pytest.mark.parametrize("kind", ["eps", "depth"])
def test_euler_on_ve_sigmas_is_ddim(dirs, kind):
    """sigma = sqrt((1-a)/a) at DDIM's timesteps; x0 from the UNet's epsilon / v output and the
    VE Euler step equal diffusers' DDIMScheduler.step (eta 0) on z_t = sqrt(a) z_VE."""
    m = mg.MarigoldDepthModel.from_pretrained(path=str(dirs[kind]), device="cpu")
    sched = DDIMScheduler.from_pretrained(dirs[kind] / "scheduler")
    sched.set_timesteps(4)
    sig = m.schedule.sigmas(4)
    a = sched.alphas_cumprod.double()
    assert torch.allclose(sig[:-1], torch.sqrt((1 - a[sched.timesteps]) / a[sched.timesteps]))
    assert [m.schedule.timestep(float(s)) for s in sig[:-1]] == sched.timesteps.tolist()
    rgb = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    cond = m.encode_condition(rgb)
    z = torch.randn(2, 4, 4, 4, generator=torch.Generator().manual_seed(1)) * float(sig[0])
    for i, t in enumerate(sched.timesteps[:-1]):
        s, s_next = float(sig[i]), float(sig[i + 1])
        x0 = m.predict_clean(z, s, cond)
        at = float(a[t])
        zt = z * math.sqrt(at)
        with torch.no_grad():
            out = m.unet(torch.cat([cond.rgb_latents, zt], 1), t,
                         encoder_hidden_states=cond.text.expand(2, -1, -1)).sample
        step = sched.step(out, t, zt)
        assert torch.allclose(step.pred_original_sample, x0, atol=1e-4)
        z = z + (s_next - s) * (z - x0) / s  # the sampler's Euler step
        a_next = 1 / (1 + s_next**2)
        assert torch.allclose(step.prev_sample / math.sqrt(a_next), z, atol=1e-4)


def _overlap_residual(model, cfg):
    rgb = torch.rand(10, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    r0 = denoise_window(model, WindowInputs(rgb[:6], seed=0), cfg)
    r1 = denoise_window(model, WindowInputs(rgb[4:], overlap=2, seed=1), cfg, r0)
    return float(((r1.values[:2] - r0.values[-2:]) ** 2).mean()), r1


def test_scale_guidance_in_the_loop_lowers_the_overlap_residual(model):
    base, _ = _overlap_residual(model, presets()["baseline"].override({"sampler.num_steps": 4}))
    cfg = presets()["scale"].override({"sampler.num_steps": 4, "scale.lr_mode": "contraction"})
    guided, r1 = _overlap_residual(model, cfg)
    steps = [s["scale"] for s in r1.info["steps"] if "scale" in s]
    assert len(steps) == 2 and all(s["iters"] > 0 for s in steps)
    # the overlap residual guidance minimises (x0 against the previous window's aligned values, in
    # latent space) falls at both guided steps; the decoded residual does not follow at toy size:
    # the random VAE's reconstruction error (encode(decode(x)) != x) dominates it
    for s in steps:
        assert s["loss_final"] < 0.5 * s["loss_initial"], s
    assert guided != base


def test_geometry_guidance_in_the_loop_lowers_the_reprojection_loss(model):
    from depthsync_tasks.inputs.synthetic import render_scene
    from depthsync_tasks.tracking import LucasKanadeTracker

    scene = render_scene(seed=5, num_frames=6, height=48, width=64)
    rgb = scene.rgb_float()
    tracks = LucasKanadeTracker().track(rgb)
    K = torch.as_tensor(scene.intrinsics, dtype=torch.float32)
    cfg = presets()["geometry"].override({"sampler.num_steps": 4, "geometry.iters": 30})
    r = denoise_window(model, WindowInputs(rgb, intrinsics=K, tracks=tracks, seed=0), cfg)
    g = [s["geometry"] for s in r.info["steps"] if "geometry" in s]
    assert len(g) == 2
    assert all(x["final"]["reprojection"] < x["initial"]["reprojection"] for x in g), g


def test_marigold_to_camera_matches_normals_from_depth():
    """A floor below the camera and a wall ahead: Marigold's (x right, y up, z to the viewer)
    normals convert to those normals_from_depth gives for the same surfaces."""
    H, W = 24, 32
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])
    v = torch.arange(H, dtype=torch.float32).view(H, 1).expand(H, W)
    floor = 1.5 * 30.0 / (v - 12).clamp_min(0.5)  # the plane y = 1.5 (below the camera, y down), rows v > cy
    wall = torch.full((H, W), 3.0)
    ours_floor = normals_from_depth(floor[None], K)[0, :, 16:, :]
    ours_wall = normals_from_depth(wall[None], K)[0]
    m_floor = torch.tensor([0.0, 1.0, 0.0]).view(1, 3, 1, 1).expand(1, 3, H, W)  # Marigold: floor normal points up
    m_wall = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(1, 3, H, W)  # Marigold: towards the viewer
    assert torch.allclose(mg.marigold_to_camera(m_floor, K)[0, :, 16:, :], ours_floor, atol=1e-3)
    assert torch.allclose(mg.marigold_to_camera(m_wall, K)[0], ours_wall, atol=1e-4)


def test_normals_estimator_through_the_pipeline(dirs):
    est = get_registry().create("normals", "marigold-normals", path=str(dirs["normals"]), device="cpu",
                                processing_resolution=32, num_inference_steps=2)
    assert isinstance(est, NormalEstimator)
    rgb = torch.rand(3, 3, 32, 48, generator=torch.Generator().manual_seed(3))
    n = est.estimate(rgb)
    assert n.shape == (3, 3, 32, 48) and torch.allclose(n.norm(dim=1), torch.ones(3, 32, 48), atol=1e-4)
    from depthsync_tasks.geometry import default_intrinsics

    Kd = torch.as_tensor(default_intrinsics(32, 48), dtype=torch.float32)
    vv, uu = torch.meshgrid(torch.arange(32.0), torch.arange(48.0), indexing="ij")
    ray = torch.stack([(uu - Kd[0, 2]) / Kd[0, 0], (vv - Kd[1, 2]) / Kd[1, 1], torch.ones_like(uu)])
    assert bool(((n * ray).sum(1) <= 1e-6).all())  # every normal faces the camera
    raw = est.pipe(rgb, num_inference_steps=2, ensemble_size=1, processing_resolution=32, match_input_resolution=True,
                   generator=torch.Generator().manual_seed(0), output_type="pt").prediction
    flip = torch.tensor([1.0, -1.0, -1.0]).view(1, 3, 1, 1)
    same = ((raw[:1] * flip - n[:1]).abs().amax(1) < 1e-4) | ((raw[:1] * flip + n[:1]).abs().amax(1) < 1e-4)
    assert bool(same.all())  # the pipeline's output, axes converted (and flipped only where it faced away)


def test_missing_weights_one_line(tmp_path, monkeypatch):
    import huggingface_hub.constants as c

    monkeypatch.setattr(c, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    for fn, repo in ((mg.MarigoldDepthModel.from_pretrained, "prs-eth--marigold-depth-v1-1"),
                     (mg.MarigoldNormals.from_pretrained, "prs-eth--marigold-normals-v1-1")):
        with pytest.raises(WeightsNotFoundError) as err:
            fn(device="cpu")
        msg = str(err.value)
        assert "\n" not in msg and f"models--{repo}" in msg and "huggingface-cli download" in msg and "path=DIR" in msg
    with pytest.raises(WeightsNotFoundError, match=r"missing .*unet/config.json"):
        mg.MarigoldDepthModel.from_pretrained(path=str(tmp_path), device="cpu")
