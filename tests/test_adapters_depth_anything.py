"""Depth Anything V2 (transformers) as a regression base model: a toy checkpoint saved in the hub
layout loads through the real loader, runs windows (baseline, post-scale) through the sampler and
stitching, and in-loop guidance is refused with one line."""
import pytest
import torch

from depthsync_plugins import get_registry
from depthsync_plugins.builtin import depth_anything as da
from depthsync_plugins.builtin.locate import WeightsNotFoundError

from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import InLoopGuidanceError, denoise_window
from depthsync_tasks.method.windows import WindowInputs
from depthsync_tasks.method.stitching import stitch_windows
from depthsync_tasks.method.windows import plan_windows
from depthsync_tasks.protocols import BaseDepthModel, RegressionDepthModel, is_regression

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def toy_dir(tmp_path_factory):
    return da.save_toy(tmp_path_factory.mktemp("da") / "Depth-Anything-V2-Small-hf", seed=0)


@pytest.fixture(scope="module")
def model(toy_dir):
    return get_registry().create("model", "depth-anything-v2", path=str(toy_dir), device="cpu")


def test_loads_through_the_registry_as_a_regression_model(model, toy_dir):
    assert sorted(p.name for p in toy_dir.iterdir()) == ["config.json", "model.safetensors", "preprocessor_config.json"]
    assert isinstance(model, RegressionDepthModel) and isinstance(model, BaseDepthModel) and is_regression(model)
    assert model.schedule is None and (model.output_space, model.invariance) == ("disparity", "affine")
    assert model.version == da.version_for(path=str(toy_dir)) != da.DEPTH_ANYTHING_VERSION
    assert model.input_size(48, 64) == (42, 56)  # DPT's rule: keep aspect, multiple of 14
    from depthsync_plugins.builtin import DEPTH_ANYTHING_VERSION

    assert DEPTH_ANYTHING_VERSION == da.DEPTH_ANYTHING_VERSION


def test_predict_is_the_transformers_model_on_normalised_resized_frames(model):
    rgb = torch.rand(3, 3, 48, 64, generator=torch.Generator().manual_seed(0))
    out = model.predict(rgb)
    assert out.shape == (3, 48, 64) and torch.isfinite(out).all() and out.std() > 0
    x = torch.nn.functional.interpolate(rgb, size=(42, 56), mode="bicubic", align_corners=False).clamp(0, 1)
    x = ((x - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
         / torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
    with torch.no_grad():
        ref = model.net(pixel_values=x).predicted_depth
    ref = torch.nn.functional.interpolate(ref[:, None], size=(48, 64), mode="bilinear", align_corners=False)[:, 0]
    assert torch.allclose(out, ref, atol=1e-5)


def test_windows_post_scale_and_stitching(model):
    rgb = torch.rand(10, 3, 48, 64, generator=torch.Generator().manual_seed(1))
    wins = plan_windows(10, 6, 2)
    out = {}
    for preset in ("baseline", "post-scale"):
        cfg = presets()[preset]
        r0 = denoise_window(model, WindowInputs(rgb[0:6], seed=0), cfg)
        # a second window on brighter frames: the network's disparity moves, post-scale pulls it back
        r1 = denoise_window(model, WindowInputs(rgb[4:10] * 0.5 + 0.5, overlap=2, seed=1), cfg, r0)
        assert r1.latents.shape == (6, 1, 48, 64) and torch.equal(r1.latents[:, 0], r1.values)
        out[preset] = float((r1.values[:2] - r0.values[-2:]).abs().mean())
        video = stitch_windows(model, [r0, r1], wins)
        assert video.shape == (10, 48, 64)
    assert r1.info["post"]["scale"]["scale"] != 1.0
    assert out["post-scale"] < out["baseline"], out


@pytest.mark.parametrize("preset", ["paper", "scale", "geometry", "lite"])
def test_in_loop_guidance_is_refused_in_one_line(model, preset):
    rgb = torch.rand(4, 3, 48, 64)
    with pytest.raises(InLoopGuidanceError) as err:
        denoise_window(model, WindowInputs(rgb, seed=0), presets()[preset])
    msg = str(err.value)
    assert "\n" not in msg and "without a diffusion schedule" in msg and "post-both" in msg


def test_missing_weights_one_line_naming_every_path(tmp_path, monkeypatch):
    import huggingface_hub.constants as c

    monkeypatch.setattr(c, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(WeightsNotFoundError) as err:
        da.DepthAnythingModel.from_pretrained(device="cpu")
    msg = str(err.value)
    assert "\n" not in msg and isinstance(err.value, FileNotFoundError)
    assert "models--depth-anything--Depth-Anything-V2-Small-hf" in msg and "huggingface-cli download" in msg
    with pytest.raises(WeightsNotFoundError, match="nope.*no such folder.*path=DIR"):
        da.version_for(path=str(tmp_path / "nope"))
