"""The small base model: protocol, latent space, determinism, shipped weights."""
from __future__ import annotations

import socket

import pytest
import torch

from depthsync_tasks.models.small_depth import (
    SmallModelConfig,
    SmallVideoDepthNet,
    decode_latents,
    encode_values,
    euler_sample,
)
from depthsync_tasks.protocols import BaseDepthModel
from depthsync_tasks.training.common import export_weights

torch.set_num_threads(1)

TINY = SmallModelConfig(
    height=32, width=48, enc_channels=(8, 8, 16, 16, 16), enc_blocks=(1, 1, 1, 1, 1),
    dec_channels=(8, 8, 16, 16, 16), heads=2, emb_dim=16,
)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from depthsync_plugins.builtin.small import SmallDepthModel

    torch.manual_seed(0)
    net = SmallVideoDepthNet(TINY)
    # non-zero output layers so that the test exercises the whole network
    for m in net.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv1d, torch.nn.Linear)) and m.weight.abs().sum() == 0:
            torch.nn.init.normal_(m.weight, std=0.05)
    stem = tmp_path_factory.mktemp("w") / "tiny"
    export_weights(net, {"note": "test"}, stem)
    return SmallDepthModel(weights=stem.with_suffix(".safetensors"), precision="fp32")


def test_satisfies_protocol(tiny_model):
    assert isinstance(tiny_model, BaseDepthModel)
    assert tiny_model.output_space == "disparity" and tiny_model.invariance == "affine"
    assert tiny_model.latent_channels == 64 and tiny_model.latent_scale == 8
    assert tiny_model.resolution_multiple == 16
    s = tiny_model.schedule.sigmas(5)
    assert s.shape == (6,) and s[-1] == 0 and torch.all(s[:-1] > s[1:])


def test_encode_decode_exact_inverse():
    v = torch.rand(3, 32, 48)
    z = encode_values(v, 8)
    assert z.shape == (3, 64, 4, 6)
    assert torch.allclose(decode_latents(z, 8), v, atol=1e-6)
    z2 = torch.randn(2, 64, 4, 6)
    assert torch.allclose(encode_values(decode_latents(z2, 8), 8), z2, atol=1e-6)
    # the space-to-depth rearrangement keeps every pixel: mean over latents = mean over pixels
    assert torch.allclose(z.mean(), (2 * v - 1).mean(), atol=1e-6)


def test_shapes_and_determinism(tiny_model):
    rgb = torch.rand(5, 3, 32, 48)
    cond = tiny_model.encode_condition(rgb)
    z = torch.randn(5, 64, 4, 6) * 3.0
    a = tiny_model.predict_clean(z, 3.0, cond)
    b = tiny_model.predict_clean(z, 3.0, tiny_model.encode_condition(rgb))
    assert a.shape == (5, 64, 4, 6) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert torch.isfinite(a).all()
    # at sigma -> 0 the preconditioning returns (almost) the input
    c = tiny_model.predict_clean(z, 1e-4, cond)
    assert torch.allclose(c, z, atol=1e-3)
    assert tiny_model.decode(a).shape == (5, 32, 48)


def test_temporal_context(tiny_model):
    """Changing one frame changes the prediction of the other frames: it is a video model."""
    rgb = torch.rand(4, 3, 32, 48)
    z = torch.randn(4, 64, 4, 6) * 80.0
    a = tiny_model.predict_clean(z, 80.0, tiny_model.encode_condition(rgb))
    rgb2 = rgb.clone()
    rgb2[3] = torch.rand(3, 32, 48)
    b = tiny_model.predict_clean(z, 80.0, tiny_model.encode_condition(rgb2))
    assert not torch.allclose(a[0], b[0])


def test_bad_inputs_name_what_was_expected(tiny_model):
    with pytest.raises(ValueError, match="multiples of 16"):
        tiny_model.encode_condition(torch.rand(2, 3, 30, 48))
    cond = tiny_model.encode_condition(torch.rand(2, 3, 32, 48))
    with pytest.raises(ValueError, match="z must be"):
        tiny_model.predict_clean(torch.randn(2, 64, 5, 6), 1.0, cond)


def test_missing_weights_clear_error(tmp_path):
    from depthsync_plugins.builtin.small import SmallDepthModel

    with pytest.raises(FileNotFoundError, match="depthsync train"):
        SmallDepthModel(weights=tmp_path / "nothing.safetensors")


def test_runs_in_windowed_sampler(tiny_model):
    sampler = pytest.importorskip("depthsync_tasks.method.sampler")
    stitching = pytest.importorskip("depthsync_tasks.method.stitching")
    from depthsync_tasks.method.presets import get_preset

    rgb = torch.rand(6, 3, 32, 48)
    cfg = get_preset("baseline")
    r0 = sampler.denoise_window(tiny_model, sampler.WindowInputs(rgb[:4], seed=0), cfg)
    r1 = sampler.denoise_window(tiny_model, sampler.WindowInputs(rgb[2:], overlap=2, seed=1), cfg, r0)
    values = stitching.stitch_windows(tiny_model, [r0, r1], [(0, 4), (2, 6)])
    assert values.shape == (6, 32, 48) and torch.isfinite(values).all()


def test_shipped_weights_load_without_network(monkeypatch):
    from depthsync_plugins.builtin.small import SMALL_VERSION, SmallDepthModel, weights_paths

    st, js = weights_paths()
    assert st.exists() and js.exists(), "the package must ship depthsync-small weights"
    assert st.stat().st_size <= 25 * 1024 * 1024

    def no_network(*a, **k):
        raise AssertionError("depthsync-small tried to open a network connection")

    monkeypatch.setattr(socket, "socket", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    model = SmallDepthModel()
    assert isinstance(model, BaseDepthModel)
    assert model.version == SMALL_VERSION and "+" in SMALL_VERSION
    H, W = model.default_resolution
    rgb = torch.rand(3, 3, H, W)
    values = euler_sample(model.net, rgb, 2, generator=torch.Generator().manual_seed(0))
    assert values.shape == (3, H, W) and torch.isfinite(values).all()


def test_registered_as_builtin():
    from depthsync_plugins import builtin

    regs = {r.name: r for r in builtin.depthsync_register_models()}
    assert "depthsync-small" in regs
    assert regs["depthsync-small"].version.startswith("1+")


def test_flip_tta_is_mirror_symmetric(tiny_model):
    from depthsync_plugins.builtin.small import SmallDepthModel

    m = SmallDepthModel(weights=tiny_model.weights_path, precision="fp32", flip_tta=True)
    rgb = torch.rand(2, 3, 32, 48)
    z = torch.randn(2, 64, 4, 6) * 2.0
    a = m.decode(m.predict_clean(z, 2.0, m.encode_condition(rgb)))
    zf = m._flip_latents(z)
    b = m.decode(m.predict_clean(zf, 2.0, m.encode_condition(rgb.flip(-1))))
    assert torch.allclose(a, b.flip(-1), atol=1e-5)
    assert m.version.endswith("+flip")


def test_preconditioning_forms():
    from depthsync_tasks.models.small_depth import edm_coefficients

    s = torch.tensor([1e-3, 0.5, 80.0, 1e4])
    cs, co, ci, cn = edm_coefficients(s, 0.5, "edm")
    xs, xo, xi, xn = edm_coefficients(s, 0.5, "x0")
    assert torch.allclose(cs[0], torch.tensor(1.0), atol=1e-5) and torch.all(xs == 0)
    assert torch.allclose(xo, torch.full_like(s, 0.5))
    # the forms coincide for large sigma (warm start of "x0" from "edm" weights)
    assert abs(float(cs[-1])) < 1e-8 and abs(float(co[-1]) - 0.5) < 1e-6
    assert torch.equal(ci, xi) and torch.equal(cn, xn)
    with pytest.raises(ValueError, match="precond"):
        edm_coefficients(s, 0.5, "eps")


def test_euler_sample_is_deterministic_given_its_noise(tiny_model):
    net = tiny_model.net
    rgb = torch.rand(4, 3, 32, 48, generator=torch.Generator().manual_seed(1))
    s = net.cfg.latent_scale
    noise = torch.randn(4, s * s, 32 // s, 48 // s, generator=torch.Generator().manual_seed(2))
    a = euler_sample(net, rgb, 3, noise=noise)
    b = euler_sample(net, rgb, 3, generator=torch.Generator().manual_seed(9), noise=noise)  # the noise wins
    c = euler_sample(net, rgb, 3, noise=torch.randn(noise.shape, generator=torch.Generator().manual_seed(3)))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    with pytest.raises(ValueError, match="noise must be"):
        euler_sample(net, rgb, 3, noise=noise[:3])
