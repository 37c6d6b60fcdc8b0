"""The pretrained image encoder (EfficientNet-Lite0 from its PyPI package) and how the small model uses it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from depthsync_tasks.models import efficientnet_lite, pretrained
from depthsync_tasks.models.efficientnet_lite import EfficientNetLite0, SameConv, load_efficientnet_lite0
from depthsync_tasks.models.small_depth import SmallModelConfig, SmallVideoDepthNet

torch.set_num_threads(1)

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TINY = dict(
    height=32, width=48, enc_channels=(8, 8, 16, 16, 16), enc_blocks=(1, 1, 1, 1, 1),
    dec_channels=(8, 8, 16, 16, 16), heads=2, emb_dim=16,
)


def test_same_padding_is_tensorflows():
    torch.manual_seed(0)
    for k, s, size in ((3, 2, (13, 16)), (5, 2, (12, 17)), (3, 1, (9, 9)), (5, 1, (8, 10))):
        conv = SameConv(2, 3, k, stride=s, bias=False)
        x = torch.randn(1, 2, *size)
        y = conv(x)
        assert tuple(y.shape[-2:]) == tuple(-(-n // s) for n in size)  # ceil(n / s), TF's "SAME"
        if s == 1:  # odd kernel, stride 1: symmetric padding
            assert torch.allclose(y, F.conv2d(x, conv.weight, padding=k // 2), atol=1e-6)
        else:  # the extra row / column of an even total goes to the bottom / right
            ph = max((-(-size[0] // s) - 1) * s + k - size[0], 0)
            pw = max((-(-size[1] // s) - 1) * s + k - size[1], 0)
            ref = F.conv2d(F.pad(x, (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)), conv.weight, stride=s)
            assert torch.allclose(y, ref, atol=1e-6)


def test_pyramid_shapes_and_loading_checks(tmp_path):
    torch.manual_seed(0)
    net = EfficientNetLite0(with_head=True)
    path = tmp_path / "w.pth"
    torch.save(net.state_dict(), path)
    trunk = load_efficientnet_lite0(path)
    feats = trunk.features(torch.rand(2, 3, 64, 96))
    assert [tuple(f.shape[1:]) for f in feats] == [
        (c, 64 // s, 96 // s) for c, s in zip(efficientnet_lite.PYRAMID_CHANNELS, (4, 8, 16, 32))]
    with pytest.raises(RuntimeError, match="without its head"):
        trunk(torch.rand(1, 3, 32, 32))
    with pytest.raises(ValueError, match="sha256"):
        load_efficientnet_lite0(path, expect_sha256="0" * 64)
    state = net.state_dict()
    del state["_blocks.3._depthwise_conv.weight"]
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="missing.*_blocks.3._depthwise_conv.weight"):
        load_efficientnet_lite0(tmp_path / "bad.pth")
    with pytest.raises(FileNotFoundError, match="no file"):
        load_efficientnet_lite0(tmp_path / "absent.pth")


def test_the_packaged_weights_are_imagenets():
    """The file the dependency ships is the real ImageNet network: a photo of an office desk (a
    training set's frame) is classified as a monitor, a screen or a desktop computer."""
    cv2 = pytest.importorskip("cv2")
    img = SHARED / "train" / "realsense_office" / "rgb" / "000050.jpg"
    if not img.exists():
        pytest.skip(f"{img} not here")
    path = pretrained.efficientnet_lite0_path()
    net = load_efficientnet_lite0(path, with_head=True, expect_sha256=efficientnet_lite.WEIGHTS_SHA256)
    rgb = cv2.resize(cv2.imread(str(img))[:, :, ::-1], (224, 224), interpolation=cv2.INTER_AREA)
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0
    with torch.no_grad():
        top5 = net(x).softmax(1)[0].topk(5).indices.tolist()
    assert top5[0] in (664, 782, 527)  # ImageNet: monitor, screen, desktop computer
    with torch.no_grad():  # random weights give no such answer
        torch.manual_seed(0)
        assert EfficientNetLite0(with_head=True).eval()(x).softmax(1)[0].max() < 0.05


def test_missing_weights_name_the_package(monkeypatch, tmp_path):
    monkeypatch.setenv("DEPTHSYNC_EFFICIENTNET_LITE0", str(tmp_path / "nowhere.pth"))
    monkeypatch.setattr(pretrained, "_CACHE", {})
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        SmallVideoDepthNet(SmallModelConfig(**TINY, pretrained="efficientnet-lite0"))
    with pytest.raises(ValueError, match="pretrained encoder must be one of"):
        SmallVideoDepthNet(SmallModelConfig(**TINY, pretrained="resnet50"))


@pytest.fixture(scope="module")
def pair():
    torch.manual_seed(0)
    plain = SmallVideoDepthNet(SmallModelConfig(**TINY))
    for m in plain.modules():  # non-zero output layers so that the comparison means something
        if isinstance(m, (torch.nn.Conv2d, torch.nn.Conv1d, torch.nn.Linear)) and m.weight.abs().sum() == 0:
            torch.nn.init.normal_(m.weight, std=0.05)
    with_pre = SmallVideoDepthNet(SmallModelConfig(**TINY, pretrained="efficientnet-lite0"))
    return plain, with_pre


def test_warm_start_computes_what_the_plain_model_computes(pair, tmp_path):
    from depthsync_tasks.training.common import export_weights
    from depthsync_tasks.training.depth import TrainConfig, build_state, init_weights

    plain, _ = pair
    stem = tmp_path / "plain"
    export_weights(plain, {"note": "test"}, stem)
    cfg = TrainConfig(model=SmallModelConfig(**TINY, precond="x0", pretrained="efficientnet-lite0").to_dict())
    state = build_state(cfg)
    init_weights(state, stem.with_suffix(".safetensors"))
    net = state.net.eval()
    # the backbone is not part of the trained state: not in the state dict, the optimiser or the EMA copy
    assert not any("backbone" in k or k.startswith("encoder._blocks") for k in net.state_dict())
    n_opt = sum(p.numel() for g in state.opt.param_groups for p in g["params"])
    assert n_opt == sum(p.numel() for p in net.parameters()) < sum(p.numel() for p in plain.parameters()) + 10_000
    rgb = torch.rand(1, 3, 3, 32, 48)
    plain.eval()
    with torch.no_grad():
        # x0 preconditioning differs from the plain fixture's edm, so compare the encoders' features
        fa, fb = plain.condition(rgb), net.condition(rgb)
    assert all(torch.equal(a, b) for a, b in zip(fa, fb))
    # a key the warm start cannot explain is still an error
    sd = {k: v for k, v in plain.state_dict().items() if not k.startswith("denoiser.out.")}
    from safetensors.torch import save_file

    save_file(sd, str(tmp_path / "partial.safetensors"))
    with pytest.raises(ValueError, match="denoiser.out"):
        init_weights(build_state(cfg), tmp_path / "partial.safetensors")


def test_pretrained_features_change_the_output_once_projected(pair):
    _, net = pair
    net = net.eval()
    rgb = torch.rand(1, 3, 3, 32, 48)
    with torch.no_grad():
        before = [f.clone() for f in net.condition(rgb)]
        for conv in net.encoder.pre_proj:
            torch.nn.init.normal_(conv.weight, std=0.1)
        after = net.condition(rgb)
        pre = net.encoder.pretrained_features(rgb[0])
        for conv in net.encoder.pre_proj:
            torch.nn.init.zeros_(conv.weight)
    assert torch.equal(before[0], after[0])  # full resolution: no pretrained level there
    assert all(not torch.allclose(a, b) for a, b in zip(before[1:], after[1:]))
    assert [tuple(f.shape[-2:]) for f in pre] == [(32 >> i, 48 >> i) for i in range(1, 5)]


def test_gradients_stay_out_of_the_backbone_and_dtype_moves_reach_it(pair):
    _, net = pair
    backbone = net.encoder._backbone[0]
    rgb = torch.rand(1, 2, 3, 32, 48)
    net.train()
    out = net(torch.randn(1, 2, 64, 4, 6), torch.tensor([1.0]), rgb)
    out.sum().backward()
    assert all(p.grad is None for p in backbone.parameters())
    assert not backbone.training  # frozen batch norm statistics
    assert net.encoder.pre_proj[0].weight.grad is not None
    net.zero_grad(set_to_none=True)
    net.to(torch.float64)
    try:
        assert next(backbone.parameters()).dtype == torch.float64
    finally:
        net.to(torch.float32)


def test_tuned_blocks_start_as_the_frozen_encoder_and_are_trained_and_saved(tmp_path):
    """``pretrained_tune``: the backbone's last blocks are trained (and saved), its front and batch-norm
    statistics stay frozen, and weights of the frozen model warm-start it to the same function."""
    from depthsync_tasks.training.common import export_weights
    from depthsync_tasks.training.depth import TrainConfig, build_state, init_weights

    torch.manual_seed(0)
    base = dict(TINY, precond="x0", pretrained="efficientnet-lite0")
    frozen = SmallVideoDepthNet(SmallModelConfig(**base))
    for conv in frozen.encoder.pre_proj:  # the pretrained levels in use, so the comparison means something
        torch.nn.init.normal_(conv.weight, std=0.1)
    export_weights(frozen, {"note": "test"}, tmp_path / "frozen")
    cfg = TrainConfig(model=SmallModelConfig(**base, pretrained_tune=3).to_dict(), pretrained_lr_factor=0.2)
    state = build_state(cfg)
    init_weights(state, tmp_path / "frozen.safetensors")
    net = state.net
    tuned = [k for k in net.state_dict() if k.startswith("encoder.pre_tuned.")]
    assert {k.split(".")[2] for k in tuned} == {"0", "1", "2"}
    assert any(k.endswith("running_mean") for k in tuned)
    # the optimiser holds the trained blocks in their own group at the smaller step, without decay
    (group,) = [g for g in state.opt.param_groups if g["lr_factor"] != 1.0]
    assert group["lr_factor"] == 0.2 and group["weight_decay"] == 0.0
    assert sum(p.numel() for p in group["params"]) == sum(p.numel() for p in net.encoder.pre_tuned.parameters())
    rgb = torch.rand(1, 2, 3, 32, 48)
    frozen.eval(), net.eval()
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(frozen.condition(rgb), net.condition(rgb)))
    net.train()
    assert not any(m.training for m in net.encoder.pre_tuned.modules())  # ImageNet batch statistics kept
    out = net(torch.randn(1, 2, 64, 4, 6), torch.tensor([1.0]), rgb)
    out.sum().backward()
    backbone = net.encoder._backbone[0]
    n = len(backbone._blocks)
    assert all(p.grad is None for b in list(backbone._blocks)[: n - 3] for p in b.parameters())
    assert all(p.grad is None for p in backbone._conv_stem.parameters())
    assert all(p.grad is not None for p in net.encoder.pre_tuned.parameters())
    # a trained block is the backbone's own: changing the saved tensor changes what the network computes
    with torch.no_grad():
        net.encoder.pre_tuned[-1]._project_conv.weight.mul_(1.5)
    export_weights(net, {"note": "test"}, tmp_path / "tuned")
    again = SmallVideoDepthNet(SmallModelConfig(**base, pretrained_tune=3))
    from safetensors.torch import load_file

    again.load_state_dict(load_file(str(tmp_path / "tuned.safetensors")))
    again.eval(), net.eval()
    with torch.no_grad():
        fa, fb, fc = again.condition(rgb), net.condition(rgb), frozen.condition(rgb)
    assert all(torch.equal(a, b) for a, b in zip(fa, fb))
    assert not torch.allclose(fa[-1], fc[-1])


def test_tuned_blocks_are_checked():
    with pytest.raises(ValueError, match="pretrained_tune needs a pretrained encoder"):
        SmallModelConfig(**TINY, pretrained_tune=2)
    with pytest.raises(ValueError, match="pretrained_tune must be >= 0"):
        SmallModelConfig(**TINY, pretrained="efficientnet-lite0", pretrained_tune=-1)
    with pytest.raises(ValueError, match="pretrained_tune 17: 'efficientnet-lite0' has 16 blocks"):
        SmallVideoDepthNet(SmallModelConfig(**TINY, pretrained="efficientnet-lite0", pretrained_tune=17))
