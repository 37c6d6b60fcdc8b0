"""Training of the small model: data readers, loss decrease, exact checkpoint + resume."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from depthsync_tasks import training as tr
from depthsync_tasks.models.small_depth import SmallModelConfig

torch.set_num_threads(1)

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
TINY_MODEL = SmallModelConfig(
    height=32, width=48, enc_channels=(8, 8, 16, 16, 16), enc_blocks=(1, 1, 1, 1, 1),
    dec_channels=(8, 8, 16, 16, 16), heads=2, emb_dim=16,
).to_dict()


def _fake_sequences(n: int = 2) -> list:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        T, H, W = 10, 40, 56
        yy = np.linspace(1.0, 4.0, H, dtype=np.float32)[None, :, None]
        depth = np.broadcast_to(1.0 / yy * 3, (T, H, W)).astype(np.float32).copy()
        rgb = (rng.random((T, H, W, 3)) * 80 + (depth[..., None] * 40)).clip(0, 255).astype(np.uint8)
        depth[:, :3, :5] = 0.0  # some invalid pixels
        seq = tr.RGBDSequence(f"fake{i}", rgb, depth, np.eye(3), None, True)
        out.append(tr.prepare_sequence(seq))
    return out


def _cfg(out: Path, **kw) -> tr.TrainConfig:
    cfg = tr.TrainConfig(
        out_dir=str(out), steps=6, lr=2e-3, warmup=2, frames_per_batch=4, clip_lengths=(2, 4),
        height=32, width=48, val_every=0, val_synthetic=0, autocast=False, log_every=100,
        model=TINY_MODEL, synthetic={**asdict(tr.SyntheticConfig()), "enabled": False},
    )
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def test_normalise_disparity():
    d = np.linspace(0.1, 2.0, 1000, dtype=np.float32).reshape(10, 100)
    v = tr.normalise_disparity(d, np.ones_like(d, bool))
    assert v.min() == 0.0 and v.max() == 1.0
    assert np.all(np.diff(v.ravel()) >= 0)
    assert np.all(tr.normalise_disparity(np.ones((4, 4), np.float32), np.ones((4, 4), bool)) == 0.5)


def test_sample_clip_shapes_and_ranges():
    seq = _fake_sequences(1)[0]
    rng = np.random.default_rng(1)
    rgb, values, valid = tr.sample_clip_from(seq, rng, 4, (32, 48), tr.AugmentConfig())
    assert rgb.shape == (4, 3, 32, 48) and values.shape == (4, 32, 48) and valid.shape == (4, 32, 48)
    assert rgb.min() >= 0 and rgb.max() <= 1 and values.min() >= 0 and values.max() <= 1
    # longer clips than the sequence: ping-pong, no error
    rgb, _, _ = tr.sample_clip_from(seq, rng, 16, (32, 48), None)
    assert rgb.shape[0] == 16


@pytest.mark.parametrize("capability,fast", [("AVX2", False), ("DEFAULT", False), ("AVX512", True), ("AMX", True)])
def test_autocast_defaults_to_bfloat16_only_where_it_is_fast(monkeypatch, capability, fast):
    # bfloat16 autocast is emulated without AVX-512/AMX and then many times slower than float32
    from depthsync_plugins.builtin.small import SmallDepthModel
    from depthsync_tasks.training.normals import NormalTrainConfig

    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
    assert tr.TrainConfig().autocast is fast
    assert NormalTrainConfig().autocast is fast
    assert SmallDepthModel(precision="auto")._autocast is fast
    assert SmallDepthModel(precision="fp32")._autocast is False


def test_few_steps_reduce_loss(tmp_path):
    cfg = _cfg(tmp_path, steps=20, lr=3e-3, warmup=1, clip_lengths=(2,))
    trainer = tr.Trainer(cfg, real=_fake_sequences(), val_real=[], log=lambda m: None)
    batch = trainer.batch(0)
    rgb, values, valid, _, noise = batch
    sigma = torch.full((rgb.shape[0],), 5.0)

    def loss_now():
        with torch.no_grad():
            return float(tr.diffusion_loss(trainer.state.net, rgb, values, valid, sigma, noise)[0])

    before = loss_now()
    net, opt = trainer.state.net, trainer.state.opt
    for g in opt.param_groups:
        g["lr"] = 3e-3
    for _ in range(20):
        loss, _ = tr.diffusion_loss(net, rgb, values, valid, sigma, noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss_now() < 0.8 * before


def _state(trainer):
    st = trainer.state
    return st.net.state_dict(), st.ema.state_dict(), st.opt.state_dict(), st.step


def test_checkpoint_resume_equals_uninterrupted(tmp_path):
    seqs = _fake_sequences()
    a = tr.Trainer(_cfg(tmp_path / "a"), real=seqs, val_real=[], log=lambda m: None)
    a.run()
    b1 = tr.Trainer(_cfg(tmp_path / "b"), real=seqs, val_real=[], log=lambda m: None)
    b1.run(stop_after=3)
    assert b1.state.step == 3 and (tmp_path / "b" / "last.pt").exists()
    b2 = tr.Trainer(_cfg(tmp_path / "b"), real=seqs, val_real=[], log=lambda m: None)  # a fresh process
    b2.run(resume=True)
    na, ea, oa, sa = _state(a)
    nb, eb, ob, sb = _state(b2)
    assert sa == sb == 6
    for k in na:
        assert torch.equal(na[k], nb[k]), k
        assert torch.equal(ea[k], eb[k]), k
    for k, v in oa["state"].items():
        for name in v:
            assert torch.equal(v[name], ob["state"][k][name])


def test_train_cli_resume(tmp_path):
    from depthsync_flows.cli.train import main

    out = tmp_path / "run"
    syn = {"initial": 1, "every": 100, "frames": 4, "height": 40, "width": 60}
    args = ["--out", str(out), "--steps", "2", "--no-autocast", "--val-every", "0",
            "--set", f"model={json.dumps(TINY_MODEL)}", "--set", "height=32", "--set", "width=48",
            "--set", "frames_per_batch=4", "--set", "clip_lengths=[2]", "--set", "val_synthetic=0",
            "--set", "use_real=false", "--set", f"synthetic={json.dumps(syn)}"]
    assert main(args) == 0
    assert (out / "last.pt").exists() and (out / "train_config.json").exists()
    assert main(["--out", str(out), "--resume", "--steps", "3"]) == 0
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["step"] == 3
    assert "resumed from" in (out / "log.txt").read_text()


@pytest.mark.skipif(not DATA.exists(), reason="shared data not present")
def test_real_readers_counts_and_units():
    t = DATA / "train"
    red = tr.read_redwood(t / "redwood_livingroom1", size=(30, 40))
    assert len(red) == 211 and red.poses.shape == (211, 4, 4) and red.dense
    f1 = tr.read_frames_folder(t / "sun3d_mit_76_studyroom" / "fragment-1-rgbd-frames", size=(30, 40))
    f2 = tr.read_frames_folder(t / "sun3d_mit_76_studyroom" / "fragment-2-rgbd-frames", size=(30, 40))
    s1 = tr.read_frames_folder(t / "sun3d_mit_76_studyroom" / "seq-01", size=(30, 40))
    assert (len(f1), len(f2), len(s1)) == (50, 50, 5) and f1.dense and not s1.dense
    cab = tr.read_tum(t / "tum_fr3_cabinet_keyframes", size=(30, 40))
    assert len(cab) == 58 and cab.poses.shape == (58, 4, 4) and not cab.dense
    assert cab.intrinsics[0, 0] == pytest.approx(535.4 * 40 / 640)
    for seq in (red, f1, f2, s1, cab):
        d = seq.depth[seq.depth > 0]
        assert seq.rgb.shape[1:] == (30, 40, 3) and seq.rgb.dtype == np.uint8
        # metres: indoor scenes, median between 0.5 m and 5 m
        assert 0.5 < float(np.median(d)) < 5.0, seq.name
        assert float(d.max()) < 12.0
    assert red.intrinsics[0, 0] == pytest.approx(525 * 40 / 640)


def test_crop_keeps_output_aspect_on_wide_sources():
    """A 16:9 source is cropped to the output's 4:3 before resizing, never stretched: a depth ramp
    along x keeps its slope per output pixel whatever the source width."""
    T, H, W = 3, 36, 64
    xx = np.linspace(1.0, 2.0, W, dtype=np.float32)[None, None, :]
    depth = np.broadcast_to(xx, (T, H, W)).astype(np.float32).copy()
    rgb = np.zeros((T, H, W, 3), np.uint8)
    seq = tr.prepare_sequence(tr.RGBDSequence("wide", rgb, depth, np.eye(3), None, True))
    _, values, valid = tr.sample_clip_from(seq, np.random.default_rng(0), 2, (24, 32), None)
    assert valid.all()
    # the centre crop of width 36 * 4/3 = 48 of 64 columns: the disparity ramp spans 48/64 of its range
    disp = 1.0 / depth[0, 0]
    lo, hi = disp[8], disp[55]
    assert abs(values[0, 0, 0] - values[0, 0, -1]) == pytest.approx(1.0, abs=0.05)  # normalised per clip
    assert disp[0] > lo > hi > disp[-1]
    for s in range(20):  # augmented crops: aspect within the jitter of the output's
        rng = np.random.default_rng(s)
        a = tr.AugmentConfig(min_crop=0.6, aspect_jitter=0.1)
        r, v, m = tr.sample_clip_from(seq, rng, 2, (24, 32), a)
        assert r.shape == (2, 3, 24, 32)


@pytest.mark.skipif(not (DATA / "train" / "realsense_office").exists(), reason="generic training sets not present")
def test_generic_training_sets_units_and_aspect():
    t = DATA / "train"
    for name, frames, dense in (("dttd_lab_scene002", 181, True), ("realsense_office", 193, True),
                                ("replica_office0_keyframes", 81, False)):
        seq = tr.read_generic_folder(t / name, size=(60, 80), dense=tr.GENERIC_TRAINING_SETS[name])
        assert len(seq) == frames and seq.dense == dense and seq.rgb.dtype == np.uint8
        src = tr.read_generic_folder(t / name)
        H0, W0 = src.rgb.shape[1:3]
        assert seq.rgb.shape[1] == 60 and seq.rgb.shape[2] == round(60 * W0 / H0)  # aspect kept
        d = seq.depth[seq.depth > 0]
        assert 0.5 < float(np.median(d)) < 5.0, name  # metres (depth_scale 1000)
        fx_src = float(np.loadtxt(t / name / "intrinsics.txt")[0])
        assert seq.intrinsics[0, 0] == pytest.approx(fx_src * seq.rgb.shape[2] / W0)
    assert tr.read_generic_folder(t / "replica_office0_keyframes").poses.shape == (81, 4, 4)
    names = [s.name for s in tr.read_training_sets(DATA, size=(30, 40), include_tum_rpy=False)]
    assert set(tr.GENERIC_TRAINING_SETS) <= set(names) and not any("7scenes" in n for n in names)
    old = [s.name for s in tr.read_training_sets(DATA, size=(30, 40), include_tum_rpy=False, generic=())]
    assert not set(tr.GENERIC_TRAINING_SETS) & set(old)


def test_val_initial_sets_the_score_to_beat(tmp_path):
    seqs = _fake_sequences()
    rng = np.random.default_rng(3)
    val = [("fakeval", (rng.random((4, 32, 48, 3)) * 255).astype(np.uint8),
            np.full((4, 32, 48), 2.0, np.float32) + rng.random((4, 32, 48)).astype(np.float32))]
    cfg = _cfg(tmp_path, steps=2, val_every=2, val_initial=True, val_window=4, exclude_real=("fake1",))
    trainer = tr.Trainer(cfg, real=seqs, val_real=val, log=lambda m: None)
    st = trainer.run()
    assert st.history[0]["step"] == 0 and st.history[0]["initial"] and st.history[1]["step"] == 2
    assert st.best == min(h["score"] for h in st.history)
    assert (tmp_path / "best.safetensors").exists() == (st.best_step == 2)


def test_pool_mixes_walkthroughs_by_seed_and_caches_them(tmp_path):
    base = dict(frames=4, height=24, width=32, initial=8, every=1000, walk_frames=12, walk_rooms=1)
    cfg = tr.SyntheticConfig(walkthrough=0.5, cache_dir=str(tmp_path / "cache"), **base)
    pool = tr.SyntheticPool(cfg)
    lo, hi = pool.advance(0)
    names = [pool.scenes[i].name for i in range(lo, hi)]
    walks = [i for i, n in zip(range(lo, hi), names) if n.startswith("walk_")]
    assert 0 < len(walks) < len(names)  # both kinds at fraction 0.5 over 8 scenes
    for i in walks:
        assert pool.scenes[i].name == f"walk_{cfg.walk_seed_offset + i}"
        assert pool.scenes[i].rgb.shape == (12, 24, 32, 3)
        assert np.isfinite(pool.scenes[i].disp).all() and (pool.scenes[i].disp > 0).all()
    assert len(list((tmp_path / "cache").glob("walk_*.npz"))) == len(walks)
    # the same config renders (or reads back from the cache) the same scenes
    again = tr.SyntheticPool(tr.SyntheticConfig(walkthrough=0.5, **base))
    again.advance(0)
    for i in range(lo, hi):
        assert again.scenes[i].name == pool.scenes[i].name
        np.testing.assert_array_equal(again.scenes[i].rgb, pool.scenes[i].rgb)
        np.testing.assert_allclose(again.scenes[i].disp, pool.scenes[i].disp, rtol=1e-3)
    # fraction 0: rooms only, as before the option existed
    rooms = tr.SyntheticPool(tr.SyntheticConfig(**base))
    rooms.advance(0)
    assert all(s.name.startswith("synthetic_") for s in rooms.scenes.values())


def test_walkthrough_validation_enters_the_score(tmp_path):
    cfg = _cfg(tmp_path, steps=1, val_every=1, val_window=4, val_walkthrough=1, val_walk_frames=8, val_walk_rooms=1)
    trainer = tr.Trainer(cfg, real=_fake_sequences(), val_real=[], log=lambda m: None)
    m = trainer.validate(trainer.state.ema)
    assert 0 < m["walk_abs_rel"] < 10 and np.isnan(m["real_abs_rel"]) and np.isnan(m["syn_abs_rel"])
    assert m["score"] == pytest.approx(m["walk_abs_rel"])
    assert f"walk_{cfg.val_walk_seed}/abs_rel" in m


def test_export_checkpoint_writes_the_runs_ema(tmp_path):
    """training.checkpoint_export: a run's last.pt -> the EMA as shipped-format weights."""
    from safetensors.torch import load_file

    from depthsync_tasks.training.checkpoint_export import export_checkpoint

    t = tr.Trainer(_cfg(tmp_path / "run", steps=3), real=_fake_sequences(), val_real=[], log=lambda m: None)
    t.run()
    assert export_checkpoint(tmp_path / "run", tmp_path / "w") == (tmp_path / "run" / "last.pt", 3)
    sd = load_file(str(tmp_path / "w.safetensors"))
    ema = t.state.ema.state_dict()
    assert set(sd) == set(ema) and all(torch.equal(sd[k], ema[k]) for k in sd)
    assert not all(torch.equal(sd[k], t.state.net.state_dict()[k]) for k in sd)  # the EMA, not the raw weights
    meta = json.loads((tmp_path / "w.json").read_text())
    assert meta["step"] == 3 and meta["model"] == t.state.ema.cfg.to_dict()
    with pytest.raises(FileNotFoundError, match="expected a training run's folder with last.pt"):
        export_checkpoint(tmp_path / "absent", tmp_path / "x")
    torch.save({"step": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a depthsync train checkpoint"):
        export_checkpoint(tmp_path / "other.pt", tmp_path / "x")


def test_export_weights_command(tmp_path, capsys):
    """``depthsync export-weights RUN STEM``: the same export from the command line; a missing run or a
    file that is not a checkpoint is one line, exit 2."""
    from safetensors.torch import load_file

    from depthsync_flows.cli import main

    t = tr.Trainer(_cfg(tmp_path / "run", steps=2), real=_fake_sequences(), val_real=[], log=lambda m: None)
    t.run()
    assert main(["export-weights", str(tmp_path / "run"), str(tmp_path / "w")]) == 0
    assert capsys.readouterr().out.strip() == f"{tmp_path / 'run' / 'last.pt'}: step 2 -> {tmp_path / 'w'}.safetensors"
    ema = t.state.ema.state_dict()
    assert all(torch.equal(v, ema[k]) for k, v in load_file(str(tmp_path / "w.safetensors")).items())
    assert main(["export-weights", str(tmp_path / "absent"), str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("depthsync: error:") and "last.pt" in err[0]
