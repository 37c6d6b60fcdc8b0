"""The toy SVD-family model: DepthCrafter's code path (per-frame embeddings, v-prediction as SVD's
Euler scheduler, channel-mean decode, disparity output) at toy size with a fixed seed."""
import pytest
import torch

from depthsync_plugins.builtin.depthcrafter import precondition
from depthsync_plugins.builtin.svd import SVD_SCHEDULER_CONFIG, TOY_SVD_VERSION, ToySVDDepthModel
from diffusers import EulerDiscreteScheduler, UNetSpatioTemporalConditionModel

from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import denoise_window, initial_noise
from depthsync_tasks.method.windows import WindowInputs
from depthsync_tasks.method.stitching import stitch_windows
from depthsync_tasks.method.windows import plan_windows
from depthsync_tasks.protocols import BaseDepthModel

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model():
    return ToySVDDepthModel(seed=0)


@pytest.fixture(scope="module")
def rgb():
    return torch.rand(8, 3, 64, 64, generator=torch.Generator().manual_seed(0))


def test_protocol_and_attributes(model):
    assert isinstance(model, BaseDepthModel)
    assert (model.name, model.version) == ("toy-svd", TOY_SVD_VERSION)
    assert model.output_space == "disparity" and model.invariance == "affine"
    assert (model.latent_channels, model.latent_scale, model.resolution_multiple) == (4, 8, 16)
    assert model.schedule.sigma_min == 0.002 and model.schedule.sigma_max == 700 and model.schedule.rho == 7
    assert model.unet.config.in_channels == 8 and model.unet.config.out_channels == 4


def test_fixed_seed_builds_identical_weights():
    a, b, c = ToySVDDepthModel(seed=0), ToySVDDepthModel(seed=0), ToySVDDepthModel(seed=1)
    wa, wb, wc = (next(m.unet.parameters()) for m in (a, b, c))
    assert torch.equal(wa, wb) and not torch.equal(wa, wc)


def test_shapes_and_stored_slices(model, rgb):
    cond = model.encode_condition(rgb)
    assert cond.rgb_latents.shape == (8, 4, 8, 8) and cond.embeddings.shape == (8, 32)
    assert cond.added_time_ids.tolist() == [[7.0, 127.0, 0.0]]
    z = torch.randn(8, 4, 8, 8, generator=torch.Generator().manual_seed(1))
    x0 = model.predict_clean(z * 10.0, 10.0, cond)
    values = model.decode(x0)
    assert x0.shape == (8, 4, 8, 8) and values.shape == (8, 64, 64)
    # stored numbers (seed 0 weights, CPU float32)
    tol = dict(atol=2e-4, rtol=0)
    assert torch.allclose(cond.embeddings[0, :4], torch.tensor([-0.456567, 0.388538, 0.452065, 0.911650]), **tol)
    assert torch.allclose(cond.rgb_latents[0, 0, 0, :4], torch.tensor([0.257074, 0.109223, -0.243188, 0.081334]), **tol)
    assert torch.allclose(x0[0, 0, 0, :4], torch.tensor([-0.363424, -0.507534, -0.316372, -0.598168]), **tol)
    assert torch.allclose(x0[-1, -1, -1, -4:], torch.tensor([-0.131419, -0.277114, 0.150775, 0.397747]), **tol)
    assert torch.allclose(values[0, 0, :4], torch.tensor([0.507784, 0.513578, 0.513083, 0.507677]), **tol)
    window_noise = presets()["baseline"].override({"sampler.noise": "window"})  # the numbers were stored with it
    r = denoise_window(model, WindowInputs(rgb, seed=0), window_noise)
    assert torch.allclose(r.values[0, 0, :4], torch.tensor([0.507845, 0.511010, 0.502967, 0.509758]), **tol)
    assert torch.allclose(r.latents[0, 0, 0, :4], torch.tensor([-0.595542, -0.889648, -0.423697, -0.908701]), **tol)


def test_toy_size_so_every_test_runs_it_on_cpu(model, rgb):
    """The toy model stays toy: a few million weights at most (today 1.7M; the real DepthCrafter has
    about 1.5 billion), and one denoise, decode and re-encode of 8 frames keeps every shape. No wall
    time is asserted (the suite runs on loaded machines); ``benchmarks/throughput.py`` measures speed."""
    sizes = {name: sum(p.numel() for p in getattr(model, name).parameters())
             for name in ("unet", "vae", "image_encoder")}
    assert sum(sizes.values()) < 3_000_000, sizes
    cond = model.encode_condition(rgb)
    z = torch.randn(8, 4, 8, 8)
    x0 = model.predict_clean(z, 1.0, cond)
    assert x0.shape == z.shape and torch.isfinite(x0).all()
    decoded = model.decode(x0)
    assert decoded.shape == (8, 64, 64) and torch.isfinite(decoded).all()
    assert model.encode(decoded).shape == z.shape


def test_preconditioning_matches_svd_euler_scheduler(model):
    """Sigmas, c_noise, c_in, x0 and the Euler step as diffusers' EulerDiscreteScheduler with SVD-xt's config."""
    sched = EulerDiscreteScheduler(**SVD_SCHEDULER_CONFIG)
    sched.set_timesteps(5)
    ours = model.schedule.sigmas(5)
    assert torch.allclose(sched.sigmas.double(), ours, rtol=1e-5)
    z = torch.randn(2, 4, 8, 8, generator=torch.Generator().manual_seed(0)) * 3
    v = torch.randn(2, 4, 8, 8, generator=torch.Generator().manual_seed(1))
    for i, t in enumerate(sched.timesteps):
        sigma = float(ours[i])
        c_in, c_noise, c_skip, c_out = precondition(sigma)
        assert float(t) == pytest.approx(c_noise, rel=1e-5, abs=1e-6)
        assert torch.allclose(sched.scale_model_input(z, t), z * c_in, rtol=1e-5)
        out = sched.step(v, t, z)
        x0 = c_skip * z + c_out * v
        assert torch.allclose(out.pred_original_sample, x0, rtol=1e-4, atol=1e-5)
        assert torch.allclose(out.prev_sample, z + (float(ours[i + 1]) - sigma) * (z - x0) / sigma,
                              rtol=1e-4, atol=1e-4)
        z = out.prev_sample


def test_per_frame_embeddings_reduce_to_svd_when_frames_share_one(model):
    """DepthCrafter's UNet with the same embedding for every frame == diffusers' SVD UNet."""
    base = UNetSpatioTemporalConditionModel(**model.unet.config).eval()
    base.load_state_dict(model.unet.state_dict())
    g = torch.Generator().manual_seed(0)
    sample = torch.randn(1, 4, 8, 8, 8, generator=g)
    emb = torch.randn(1, 1, 32, generator=g)
    ids = torch.tensor([[7.0, 127.0, 0.0]])
    t = torch.tensor([0.1])
    with torch.no_grad():
        ours = model.unet(sample, t, emb.expand(1, 4, 32), ids).sample
        svd = base(sample, t, emb, ids).sample
        per_frame = model.unet(sample, t, torch.randn(1, 4, 32, generator=g), ids).sample
    assert torch.allclose(ours, svd, atol=1e-5)
    assert not torch.allclose(per_frame, ours, atol=1e-4)
    with pytest.raises(ValueError, match="per frame"):
        model.unet(sample, t, emb, ids)


def test_encode_decode_are_depthcrafters(model):
    lat = torch.randn(5, 4, 8, 8, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        frames = model.vae.decode(lat / model.scaling_factor, num_frames=5).sample  # [T,3,H,W]
    assert torch.allclose(model.decode(lat), (frames.mean(1) + 1) / 2, atol=1e-5)  # channel mean, [-1,1] -> [0,1]
    values = torch.rand(3, 64, 64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        ref = model.vae.encode((values * 2 - 1)[:, None].expand(-1, 3, -1, -1)).latent_dist.mode() * 0.18215
    assert torch.allclose(model.encode(values), ref, atol=1e-5)
    with pytest.raises(ValueError, match=r"values must be \[T,H,W\]"):
        model.encode(values[None])


def test_decode_chunking_passes_num_frames(monkeypatch):
    m = ToySVDDepthModel(seed=0, decode_chunk_size=3)
    seen = []
    orig = m.vae.decode
    monkeypatch.setattr(m.vae, "decode",
                        lambda z, num_frames: (seen.append((len(z), num_frames)), orig(z, num_frames=num_frames))[1])
    assert m.decode(torch.zeros(7, 4, 8, 8)).shape == (7, 64, 64)
    assert seen == [(3, 3), (3, 3), (1, 1)]


def test_windowed_baseline_follows_depthcrafter(model, monkeypatch):
    rgb = torch.rand(12, 3, 64, 64, generator=torch.Generator().manual_seed(4))
    wins = plan_windows(12, 8, 4)
    first_z = []
    orig = model.predict_clean
    sigma0 = float(model.schedule.sigmas(5)[0])

    def recording(z, sigma, cond):
        if sigma == sigma0:
            first_z.append(z.clone())
        return orig(z, sigma, cond)

    monkeypatch.setattr(model, "predict_clean", recording)
    cfg = presets()["baseline"]
    r0 = denoise_window(model, WindowInputs(rgb[0:8], seed=0), cfg)
    r1 = denoise_window(model, WindowInputs(rgb[4:12], overlap=4, seed=1), cfg, r0)
    noise = initial_noise(cfg.sampler, 1, 4, (8, 4, 8, 8))  # frames 4..11 (sampler.noise = "frame")
    # overlap initialised from the previous window's denoised latents plus noise at the first sigma,
    # the noise those frames had in the previous window (DepthCrafter's rotated noise buffer)
    assert torch.allclose(first_z[1][:4], r0.latents[-4:] + noise[:4] * sigma0)
    assert torch.allclose(first_z[1][4:], noise[4:] * sigma0)
    assert torch.allclose(first_z[0][4:], noise[:4] * sigma0)
    # linear blending of latents 0 -> 1, then one decode (channel mean inside): disparity
    out = stitch_windows(model, [r0, r1], wins)
    w = torch.linspace(0, 1, 4).view(4, 1, 1, 1)
    lat = torch.cat([r0.latents[:4], w * r1.latents[:4] + (1 - w) * r0.latents[4:], r1.latents[4:]])
    assert torch.allclose(out, model.decode(lat), atol=1e-5)
    assert model.output_space == "disparity" and out.shape == (12, 64, 64)
