"""Loading DepthCrafter: one clear error when weights are absent, and a toy model saved in the
DepthCrafter / SVD-xt folder layout loads through ``from_pretrained`` and runs one window."""
import pytest
import torch

from depthsync_plugins.builtin.depthcrafter import (
    DEPTHCRAFTER_VERSION,
    DepthCrafterModel,
    DepthCrafterUNet,
    WeightsNotFoundError,
)
from depthsync_plugins.builtin.svd import ToySVDDepthModel

from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import denoise_window
from depthsync_tasks.method.windows import WindowInputs
from depthsync_tasks.protocols import BaseDepthModel

torch.set_num_threads(1)


@pytest.fixture()
def empty_hub(tmp_path, monkeypatch):
    hub = tmp_path / "hub"
    hub.mkdir()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants as c

    monkeypatch.setattr(c, "HF_HUB_CACHE", str(hub))
    return hub


def test_missing_weights_give_one_clear_error(tmp_path, empty_hub):
    with pytest.raises(WeightsNotFoundError) as err:
        DepthCrafterModel.from_pretrained(unet_path=tmp_path / "nope", svd_path=None, device="cpu")
    msg = str(err.value)
    assert isinstance(err.value, FileNotFoundError)
    assert str(tmp_path / "nope") in msg and "missing unet/" in msg
    assert "models--stabilityai--stable-video-diffusion-img2vid-xt" in msg
    assert "huggingface-cli download tencent/DepthCrafter" in msg
    assert "huggingface-cli download stabilityai/stable-video-diffusion-img2vid-xt" in msg
    assert "unet_path=" in msg and "svd_path=" in msg


def test_missing_weights_from_hub_cache_lists_both_repos(empty_hub):
    with pytest.raises(WeightsNotFoundError) as err:
        DepthCrafterModel.from_pretrained(device="cpu")
    msg = str(err.value)
    assert "models--tencent--DepthCrafter" in msg and "models--stabilityai--stable-video-diffusion-img2vid-xt" in msg


def test_toy_model_in_hub_layout_loads_and_runs_one_window(tmp_path):
    toy = ToySVDDepthModel(seed=0)
    unet_path, svd_path = toy.save_pretrained(tmp_path)
    assert (unet_path / "unet" / "config.json").is_file()
    for sub in ("vae", "image_encoder", "feature_extractor", "scheduler"):
        assert (svd_path / sub).is_dir()
    model = DepthCrafterModel.from_pretrained(
        unet_path=unet_path, svd_path=svd_path, device="cpu", decode_chunk_size=8, noise_aug_strength=0.0,
        default_resolution=(64, 64),
    )
    assert isinstance(model, BaseDepthModel) and isinstance(model.unet, DepthCrafterUNet)
    assert (model.name, model.version) == ("depthcrafter", DEPTHCRAFTER_VERSION)
    assert model.dtype == torch.float32  # fp32 on CPU
    assert model.schedule.sigma_min == 0.002 and model.schedule.sigma_max == 700.0
    rgb = torch.rand(8, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    cfg = presets()["baseline"]
    ours = denoise_window(model, WindowInputs(rgb, seed=0), cfg)
    ref = denoise_window(toy, WindowInputs(rgb, seed=0), cfg)
    assert ours.values.shape == (8, 64, 64)
    # same weights, same chunking (the temporal decoder mixes the frames of a chunk): same result
    assert torch.allclose(ours.latents, ref.latents, atol=1e-5) and torch.allclose(ours.values, ref.values, atol=1e-5)
    # the unet folder itself is accepted too, and the condition carries DepthCrafter's noise aug id
    m2 = DepthCrafterModel.from_pretrained(unet_path=unet_path / "unet", svd_path=svd_path, device="cpu")
    assert m2.encode_condition(rgb[:2]).added_time_ids.tolist() == [[7.0, 127.0, pytest.approx(0.02)]]


def test_cpu_offload_keeps_networks_on_cpu_and_gives_same_result(tmp_path):
    toy = ToySVDDepthModel(seed=0, cpu_offload=True)
    rgb = torch.rand(4, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    a = toy.predict_clean(torch.ones(4, 4, 4, 4), 1.0, toy.encode_condition(rgb))
    b_model = ToySVDDepthModel(seed=0)
    b = b_model.predict_clean(torch.ones(4, 4, 4, 4), 1.0, b_model.encode_condition(rgb))
    assert torch.allclose(a, b) and next(toy.unet.parameters()).device.type == "cpu"


def test_run_without_weights_stops_before_any_flow_in_one_line(empty_hub, tmp_path, capsys):
    """``depthsync run --model depthcrafter`` with no weights anywhere: one line naming the paths
    tried and how to get them, exit 2, before any flow starts (nothing in the store)."""
    from depthsync_flows.cli import main
    from depthsync_storage import DepthStore

    from depthsync_tasks.inputs.synthetic import render_scene

    src = tmp_path / "clip"
    render_scene(seed=0, num_frames=4, height=32, width=32).write_folder(src)
    store = tmp_path / "s.zarr"
    rc = main(["run", str(src), "--model", "depthcrafter", "--store", str(store)])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("depthsync: error:")]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert "DepthCrafter weights not found" in lines[0] and "huggingface-cli download tencent/DepthCrafter" in lines[0]
    assert not store.exists() or DepthStore.open(str(store), mode="r").video_ids() == []  # nothing was run
