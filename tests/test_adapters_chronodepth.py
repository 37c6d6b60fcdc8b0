"""ChronoDepth at toy size: SVD-family networks saved in ChronoDepth's layout (UNet at the root,
SVD-xt beside it) load through its loader and run a window; what differs from DepthCrafter
(RGB-first concatenation, scaled sampled RGB latents, discarded CLIP features, fps - 1) is checked."""
import pytest
import torch

from depthsync_plugins import get_registry
from depthsync_plugins.builtin import chronodepth as cd
from depthsync_plugins.builtin.depthcrafter import DepthCrafterUNet, precondition
from depthsync_plugins.builtin.locate import WeightsNotFoundError

from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import denoise_window
from depthsync_tasks.method.windows import WindowInputs

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    return cd.save_toy(tmp_path_factory.mktemp("cd"))


@pytest.fixture(scope="module")
def model(paths):
    unet, svd = paths
    return get_registry().create("model", "chronodepth", unet_path=str(unet), svd_path=str(svd), device="cpu",
                                 default_resolution=(64, 64))


def test_layout_and_loader(model, paths):
    unet, svd = paths
    assert (unet / "config.json").is_file() and not (unet / "unet").exists()
    assert isinstance(model.unet, DepthCrafterUNet) and model.name == "chronodepth"
    assert model.version == cd.version_for(str(unet), str(svd))
    assert (cd.WINDOW, cd.OVERLAP, cd.NUM_STEPS) == (10, 5, 5) and model.output_space == "depth"


def test_conditioning_differs_from_depthcrafter_where_chronodepth_does(model):
    rgb = torch.rand(4, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    cond = model.encode_condition(rgb)
    assert cond.added_time_ids.tolist() == [[6.0, 127.0, 0.0]]
    assert torch.equal(cond.embeddings[0], cond.embeddings[3])  # discarded CLIP features: one embedding
    with torch.no_grad():
        mean = model.vae.encode(rgb * 2 - 1).latent_dist.mean * model.scaling_factor
    assert cond.rgb_latents.shape == mean.shape and not torch.allclose(cond.rgb_latents, mean)  # a scaled sample
    assert torch.equal(model.encode_condition(rgb).rgb_latents, cond.rgb_latents)  # seeded
    z = torch.randn(4, 4, 8, 8, generator=torch.Generator().manual_seed(1)) * 2.0
    c_in, c_noise, c_skip, c_out = precondition(2.0)
    with torch.no_grad():
        v = model.unet(torch.cat([cond.rgb_latents, z * c_in], 1)[None], torch.tensor([c_noise]),
                       cond.embeddings[None], cond.added_time_ids).sample[0]
    assert torch.allclose(model.predict_clean(z, 2.0, cond), c_skip * z + c_out * v, atol=1e-5)


def test_windows_with_chronodepths_defaults_run_with_guidance(model):
    rgb = torch.rand(15, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    cfg = presets()["scale"].override({"scale.lr_mode": "contraction"})
    r0 = denoise_window(model, WindowInputs(rgb[:10], seed=0), cfg)
    r1 = denoise_window(model, WindowInputs(rgb[5:], overlap=cd.OVERLAP, seed=1), cfg, r0)
    assert r1.values.shape == (10, 64, 64) and torch.isfinite(r1.values).all()
    assert [s["scale"]["iters"] > 0 for s in r1.info["steps"]] == [True, True]


def test_missing_weights_one_line_both_repos(tmp_path, monkeypatch):
    import huggingface_hub.constants as c

    monkeypatch.setattr(c, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(WeightsNotFoundError) as err:
        cd.ChronoDepthModel.from_pretrained(device="cpu")
    msg = str(err.value)
    assert "\n" not in msg and "models--jhshao--ChronoDepth-v1" in msg
    assert "models--stabilityai--stable-video-diffusion-img2vid-xt" in msg and "unet_path=DIR" in msg
    with pytest.raises(WeightsNotFoundError, match="missing config.json"):
        cd.locate(unet_path=tmp_path)
