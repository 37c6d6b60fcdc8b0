"""The small normal estimator: network, ground-truth normals of real depth, augmentation, training
(seeded, resumable), the built-in plugin with its shipped weights, and geometry guidance running
all four losses with it."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from depthsync_tasks.models.small_normals import (
    SmallNormalConfig,
    SmallNormalNet,
    camera_facing,
    normal_metrics,
    predict_normals,
)

TINY = SmallNormalConfig(height=32, width=32, channels=(8, 16), blocks=(1, 1), heads=2)


@pytest.fixture(scope="module")
def scene():
    from depthsync_tasks.inputs.synthetic import render_scene

    return render_scene(seed=4, num_frames=4, height=96, width=128)


def test_net_gives_unit_camera_facing_normals():
    torch.manual_seed(0)
    net = SmallNormalNet(TINY)
    n = net(torch.rand(3, 3, 32, 48))
    assert n.shape == (3, 3, 32, 48)
    assert torch.allclose(n.norm(dim=1), torch.ones(3, 32, 48), atol=1e-5)
    # freshly initialised, the output is the camera-facing normal (the head starts near zero)
    assert float((n[:, 2] < 0).float().mean()) > 0.9


def test_net_rejects_bad_shapes():
    net = SmallNormalNet(TINY)
    with pytest.raises(ValueError, match=r"\[N,3,H,W\]"):
        net(torch.rand(3, 32, 32))
    with pytest.raises(ValueError, match="multiples of 2"):
        net(torch.rand(1, 3, 33, 32))
    with pytest.raises(ValueError, match=r"\[T,3,H,W\]"):
        predict_normals(net, np.zeros((2, 3, 8, 8)))


def test_predict_normals_any_size_is_unit_and_keeps_size():
    net = SmallNormalNet(TINY)
    out = predict_normals(net, torch.rand(5, 3, 50, 70), chunk=2)
    assert out.shape == (5, 3, 50, 70) and out.dtype == torch.float32
    assert torch.allclose(out.norm(dim=1), torch.ones(5, 50, 70), atol=1e-4)


def test_normal_metrics_hand_computed():
    gt = torch.zeros(1, 3, 1, 2)
    gt[:, 2] = -1.0
    pred = gt.clone()
    pred[0, :, 0, 1] = torch.tensor([np.sin(np.radians(30.0)), 0.0, -np.cos(np.radians(30.0))])
    m = normal_metrics(pred, gt)
    assert m["mean_deg"] == pytest.approx(15.0, abs=1e-3) and m["median_deg"] == pytest.approx(15.0, abs=1e-3)
    assert m["within_11.25"] == 0.5 and m["within_22.5"] == 0.5 and m["within_30"] == 0.5
    with pytest.raises(ValueError, match="no valid pixels"):
        normal_metrics(pred, gt, torch.zeros(1, 1, 2, dtype=torch.bool))


def test_ground_truth_normals_of_depth_match_exact_synthetic_normals(scene):
    from depthsync_tasks.training.normals import normals_from_gt_depth

    n, ok = normals_from_gt_depth(scene.depth, scene.intrinsics)
    assert ok.mean() > 0.7  # edges and the image border are left out
    m = normal_metrics(n, scene.normals, ok)
    assert m["median_deg"] < 1.0 and m["within_11.25"] > 0.9
    # a depth hole is left out, with its neighbourhood
    d = scene.depth.copy()
    d[0, 40:44, 60:64] = 0
    _, ok2 = normals_from_gt_depth(d, scene.intrinsics)
    assert not ok2[0, 39:45, 59:65].any()


def test_flip_augmentation_negates_x(scene):
    from depthsync_tasks.training import AugmentConfig
    from depthsync_tasks.training.normals import NormalSample, sample_frame

    s = NormalSample("s", scene.rgb, scene.normals, np.ones(scene.depth.shape, bool))
    aug = AugmentConfig(min_crop=1.0, aspect_jitter=0.0, flip=1.0, brightness=0, contrast=0, saturation=0,
                        channel_gain=0, gamma=0, noise=0, grayscale=0, blur=0)
    _, n, v = sample_frame(s, 1, np.random.default_rng(0), (96, 128), aug)
    ref = scene.normals[1][:, :, ::-1] * np.array([-1.0, 1.0, 1.0])[:, None, None]
    assert v.all() and np.allclose(n, ref, atol=1e-5)
    _, n0, _ = sample_frame(s, 1, np.random.default_rng(0), (96, 128), None)
    assert np.allclose(n0, scene.normals[1], atol=1e-5)


def _tiny_cfg(out, **kw):
    from depthsync_tasks.training.normals import NormalTrainConfig

    base = dict(out_dir=str(out), steps=6, batch=2, height=32, width=32, use_real=False, val_synthetic=1, val_every=3,
                synthetic_scenes=3, synthetic_frames=2, synthetic_size=(40, 40), log_every=3, ckpt_minutes=100.0,
                warmup=2, autocast=False, model=TINY.to_dict())
    base.update(kw)
    return NormalTrainConfig(**base)


def test_training_resume_equals_uninterrupted(tmp_path):
    from depthsync_tasks.training.normals import NormalTrainer

    a = NormalTrainer(_tiny_cfg(tmp_path / "a"), log=lambda m: None).run()
    b1 = NormalTrainer(_tiny_cfg(tmp_path / "b"), log=lambda m: None)
    b1.run(stop_after=4)
    assert b1.step == 4 and (tmp_path / "b" / "last.pt").exists()
    b2 = NormalTrainer(_tiny_cfg(tmp_path / "b"), log=lambda m: None).run(resume=True)
    assert b2.step == 6
    for (k, pa), pb in zip(a.ema.state_dict().items(), b2.ema.state_dict().values()):
        assert torch.equal(pa, pb), k
    assert [h["score"] for h in a.history] == [h["score"] for h in b2.history]
    meta = json.loads((tmp_path / "a" / "best.json").read_text())
    assert meta["model"]["channels"] == [8, 16] and meta["train_config"]["steps"] == 6
    assert (tmp_path / "a" / "train_config.json").exists() and (tmp_path / "a" / "history.json").exists()


def test_training_lowers_the_angle_on_a_fixed_scene(tmp_path):
    from depthsync_tasks.training.normals import NormalTrainer

    cfg = _tiny_cfg(tmp_path / "fit", steps=40, synthetic_scenes=1, val_every=0, lr=3e-3,
                    augment={"flip": 0.0, "min_crop": 1.0, "aspect_jitter": 0.0, "blur": 0.0, "noise": 0.0})
    tr = NormalTrainer(cfg, log=lambda m: None)
    before = tr.validate(tr.net)
    tr.val_syn = [tr._scene(0)]
    first = tr.validate(tr.net)["syn_mean_deg"]
    tr.run()
    after = tr.validate(tr.net)["syn_mean_deg"]
    assert np.isfinite(before["score"])
    assert after < 0.8 * first, (first, after)


def test_train_normals_cli_errors_and_export(tmp_path, monkeypatch):
    from depthsync_flows.cli import train_normals

    assert train_normals.main(["--out", str(tmp_path / "r"), "--set", "nosuch=1"]) == 2
    assert train_normals.main(["--out", str(tmp_path / "r"), "--set", "steps"]) == 2
    assert train_normals.main(["--out", str(tmp_path / "empty"), "--export"]) == 2


# ---------------------------------------------------------------------- the shipped estimator
def test_builtin_estimator_is_registered_and_beats_the_camera_facing_prior(scene):
    from depthsync_plugins.manager import get_registry

    reg = get_registry()
    est = reg.create("normals", "depthsync-small-normals")
    assert est.version.startswith("1+") and "noweights" not in est.version
    rgb = torch.from_numpy(scene.rgb).permute(0, 3, 1, 2).float() / 255.0
    n = est.estimate(rgb)
    assert n.shape == (4, 3, 96, 128)
    assert torch.allclose(n.norm(dim=1), torch.ones(4, 96, 128), atol=1e-4)
    learned = normal_metrics(n, scene.normals)["mean_deg"]
    prior = normal_metrics(camera_facing(n), scene.normals)["mean_deg"]
    assert learned < 0.8 * prior, (learned, prior)


def test_builtin_estimator_bad_options(tmp_path):
    from depthsync_plugins.builtin.normals import SmallNormals

    with pytest.raises(FileNotFoundError, match="train-normals"):
        SmallNormals(weights=tmp_path / "none.safetensors")
    with pytest.raises(ValueError, match="precision"):
        SmallNormals(precision="fp8")
    with pytest.raises(ValueError, match="chunk"):
        SmallNormals(chunk=0)


def test_geometry_guidance_runs_all_four_losses_with_learned_normals(scene):
    from depthsync_plugins.builtin.normals import SmallNormals

    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.losses import optimize_depth
    from depthsync_tasks.tracking import LucasKanadeTracker

    rgb = torch.from_numpy(scene.rgb).permute(0, 3, 1, 2).float() / 255.0
    normals = SmallNormals().estimate(rgb)
    tracks = LucasKanadeTracker().track(rgb)
    depth = torch.from_numpy(scene.depth).float() * 1.1
    cfg = get_preset("paper").geometry
    _, info = optimize_depth(depth, rgb, torch.from_numpy(scene.intrinsics).float(), tracks, normals, cfg, 0.01, 3)
    assert set(info["initial"]) >= {"reprojection", "tracking", "normal", "smoothness"}, info["initial"]
    assert all(np.isfinite(v) and v > 0 for k, v in info["initial"].items() if k != "total"), info["initial"]


def test_normals_task_stores_learned_normals_and_caches_them(tmp_path, scene_folder):
    from conftest import small_settings
    from depthsync_flows import tasks
    from depthsync_storage import DepthStore

    s = small_settings(tmp_path / "store.zarr",
                       normals={"kind": "normals", "name": "depthsync-small-normals", "options": {}})
    settings = s.to_dict()
    vid = DepthStore.open(s.store).claim_video("room", str(scene_folder))
    frames = tasks.decode_frames.fn(settings, str(scene_folder), vid)
    ref = tasks.estimate_normals.fn(settings, vid, frames)
    v = DepthStore.open(s.store, mode="r").video(vid)
    assert v.is_complete(ref["path"], ref["key"]) and ref["available"]
    n = torch.from_numpy(np.asarray(v.read(ref["path"], slice(0, frames["frames"])), np.float32))
    assert n.shape[0] == frames["frames"] and n.shape[1] == 3
    assert torch.allclose(n.norm(dim=1), torch.ones_like(n[:, 0]), atol=1e-3)
    assert tasks.estimate_normals.fn(settings, vid, frames)["cached"]
    # a different estimator is a different cache entry
    none = tasks.estimate_normals.fn(small_settings(s.store).to_dict(), vid, frames)
    assert none["key"] != ref["key"] and not none["available"]
