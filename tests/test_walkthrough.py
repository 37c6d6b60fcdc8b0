"""The long synthetic regime: walkthroughs through connected rooms (determinism, exact geometry, the
camera stays inside and visits every room, depth range changes), and the benchmark's built-in
``synthetic-walk=SEED:FRAMES[:ROOMS]`` dataset (rendered once, marker, reused, held-out seeds)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from depthsync_tasks.inputs.synthetic import render_scene, render_walkthrough, true_correspondences

torch.set_num_threads(1)

SEED = 910001  # the benchmark's walkthrough (docs/results.md, "Long videos, in short")


@pytest.fixture(scope="module")
def walk():
    return render_walkthrough(SEED, num_frames=60, height=24, width=32, rooms=3)


def test_shapes_units_and_determinism(walk):
    T, H, W = 60, 24, 32
    assert walk.rgb.shape == (T, H, W, 3) and walk.rgb.dtype == np.uint8
    assert walk.depth.shape == (T, H, W) and walk.depth.dtype == np.float32 and walk.depth.min() > 0.01
    assert walk.normals.shape == (T, 3, H, W)
    np.testing.assert_allclose(np.linalg.norm(walk.normals, axis=1), 1.0, atol=1e-4)
    R = walk.poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    assert not walk.motion_mask.any()
    assert walk.rgb.std() > 10  # textured and lit, not a blank frame
    again = render_walkthrough(SEED, num_frames=60, height=24, width=32, rooms=3)
    for k in ("rgb", "depth", "normals", "poses", "intrinsics"):
        assert np.array_equal(getattr(walk, k), getattr(again, k)), k
    other = render_walkthrough(SEED + 1, num_frames=60, height=24, width=32, rooms=3)
    assert not np.array_equal(walk.rgb, other.rgb)
    # its own random stream: not the room render_scene makes from the same seed
    assert not np.array_equal(walk.poses, render_scene(SEED, num_frames=60, height=24, width=32).poses)


def test_camera_walks_through_every_room_and_stays_inside(walk):
    from depthsync_tasks.inputs.synthetic.walkthrough import _inside_ok, _layout

    changes = walk.settings["room_of_frame_changes"]
    assert len(changes) == 2 and 0 < changes[0] < changes[1] < 60  # room 0 -> 1 -> 2, in order
    boxes, doors = _layout(np.random.default_rng([SEED, 0x57A1C]), 3)
    pos = walk.poses[:, :3, 3]
    assert _inside_ok(pos, boxes, doors, clearance=0.15).all()
    assert pos[0, 0] < boxes[0][1][0] and pos[-1, 0] > boxes[2][0][0]
    # the walk is smooth: no jumps between frames
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert step.max() < 3 * np.median(step) + 0.02


def test_depth_range_and_content_change_over_the_walk():
    s = render_walkthrough(SEED, num_frames=120, height=24, width=32, rooms=4)
    med = np.median(s.depth.reshape(len(s.depth), -1), axis=1)
    assert med.max() / med.min() > 1.5
    far = s.depth.reshape(len(s.depth), -1).max(1)
    assert far.max() > 2 * med.min()  # views through a doorway into the next room


def test_depth_is_exact_against_the_analytic_scene(walk):
    """Rendered depth equals a re-cast ray, and back-projected depth lands where true_correspondences
    says (the poses and depth agree)."""
    ys, xs = np.mgrid[0:24:3, 0:32:3]
    pix = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    for fr in (0, 31, 59):
        z, _, _ = walk.cast(fr, pix)
        np.testing.assert_allclose(z, walk.depth[fr][ys.ravel(), xs.ravel()], rtol=1e-4, atol=1e-4)
    i, j = 20, 21
    uv, vis = true_correspondences(walk, i, j, pix)
    assert vis.mean() > 0.3
    K, Pi, Pj = walk.intrinsics, walk.poses[i], walk.poses[j]
    d = walk.depth[i][ys.ravel(), xs.ravel()].astype(np.float64)
    Xc = np.stack([(pix[:, 0] - K[0, 2]) / K[0, 0] * d, (pix[:, 1] - K[1, 2]) / K[1, 1] * d, d], -1)
    Xw = Xc @ Pi[:3, :3].T + Pi[:3, 3]
    Xj = (Xw - Pj[:3, 3]) @ Pj[:3, :3]
    proj = np.stack([K[0, 0] * Xj[:, 0] / Xj[:, 2] + K[0, 2], K[1, 1] * Xj[:, 1] / Xj[:, 2] + K[1, 2]], -1)
    np.testing.assert_allclose(proj[vis], uv[vis], atol=1e-2)


def test_bad_arguments():
    with pytest.raises(TypeError, match="unknown options.*moving"):
        render_walkthrough(1, num_frames=4, height=8, width=8, moving=1)
    with pytest.raises(ValueError, match="rooms"):
        render_walkthrough(1, num_frames=4, height=8, width=8, rooms=0)


def test_synthetic_walk_dataset_is_rendered_once_and_reused(tmp_path):
    from depthsync_flows import benchmark as B

    from depthsync_tasks.inputs import open_input

    ds = B.parse_dataset("synthetic-walk=910002:12:2", str(tmp_path))
    assert ds.name == "synthetic_walk_910002" and ds.max_frames == 12
    assert os.path.exists(os.path.join(ds.path, ".complete"))
    v = open_input(ds.path)
    assert v.frames.shape == (12, *B.WALK_SIZE, 3) and v.kind == "generic"
    assert v.gt_depth.shape == (12, *B.WALK_SIZE) and (v.gt_depth > 0).all() and v.gt_poses.shape == (12, 4, 4)
    assert json.loads(open(os.path.join(ds.path, "meta.json")).read())["settings"]["generator"] == "walkthrough"
    stamp = os.stat(os.path.join(ds.path, "rgb", "000000.png")).st_mtime_ns
    again = B.parse_dataset("synthetic-walk=910002:12:2", str(tmp_path))
    assert again.path == ds.path and os.stat(os.path.join(ds.path, "rgb", "000000.png")).st_mtime_ns == stamp
    # a folder without its marker (an interrupted render) is rendered again
    os.remove(os.path.join(ds.path, ".complete"))
    os.remove(os.path.join(ds.path, "rgb", "000005.png"))
    B.parse_dataset("synthetic-walk=910002:12:2", str(tmp_path))
    assert (os.path.exists(os.path.join(ds.path, "rgb", "000005.png"))
            and os.path.exists(os.path.join(ds.path, ".complete")))
    assert B.walk_rooms(1000) == 4 and B.walk_rooms(100) == 2 and B.walk_rooms(10**5) == 8
    for bad in ("synthetic-walk=12", "synthetic-walk=a:12", "synthetic-walk=1:2:3:4", "synthetic-walk=1:1"):
        with pytest.raises(ValueError, match="synthetic-walk"):
            B.parse_dataset(bad, str(tmp_path))


def test_synthetic_walk_at_a_source_resolution(tmp_path):
    """``@HxW``: the same walk rendered larger (a camera's resolution above the processing one), in its
    own folder and under its own name; bad sizes refused naming the text."""
    from depthsync_flows import benchmark as B

    from depthsync_tasks.inputs import open_input

    big = B.parse_dataset("synthetic-walk=910002:6:2@24x32", str(tmp_path))
    small = B.parse_dataset("synthetic-walk=910002:6:2@12x16", str(tmp_path))
    assert big.name == "synthetic_walk_910002_24x32" and big.path != small.path
    vb, vs = open_input(big.path), open_input(small.path)
    assert vb.frames.shape == (6, 24, 32, 3) and vs.frames.shape == (6, 12, 16, 3)
    np.testing.assert_allclose(vb.gt_poses, vs.gt_poses)  # the same camera path
    assert np.isclose(vb.intrinsics[0, 0], 2 * vs.intrinsics[0, 0])  # the same field of view
    assert B.parse_dataset("synthetic-walk=910002:6:2", str(tmp_path), render=False).name == "synthetic_walk_910002"
    for bad in ("synthetic-walk=1:6@big", "synthetic-walk=1:6@4x4", "synthetic-walk=1:6@24x"):
        with pytest.raises(ValueError, match="@HxW"):
            B.parse_dataset(bad, str(tmp_path), render=False)


@pytest.mark.parametrize("lineage", ["plugins/weights/depthsync-small.json",
                                     "benchmarks/report/long-synthetic/walk-weights/weights.json"])
def test_benchmark_walk_seed_is_held_out_of_the_measured_weights_training(lineage):
    """The seed of the measured walkthrough is outside the synthetic seeds (rooms and walkthroughs)
    that the shipped weights and the walkthrough report's weights were trained and validated on
    (their lineage files say which)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = json.loads(open(os.path.join(root, lineage)).read())["train_config"]
    syn = cfg["synthetic"]
    train = range(syn["seed_offset"], syn["seed_offset"] + syn["max_scenes"])
    val = range(cfg["val_synthetic_seed"], cfg["val_synthetic_seed"] + cfg.get("val_synthetic", 4))
    assert SEED not in train and SEED not in val
    if syn.get("walkthrough", 0) > 0:  # walkthrough i of the pool: seed walk_seed_offset + seed_offset + i
        walk_train = range(syn["walk_seed_offset"] + syn["seed_offset"],
                           syn["walk_seed_offset"] + syn["seed_offset"] + syn["max_scenes"])
        walk_val = range(cfg["val_walk_seed"], cfg["val_walk_seed"] + cfg["val_walkthrough"])
        assert SEED not in walk_train and SEED not in walk_val
        assert not set(walk_val) & set(walk_train)


def test_cli_refuses_a_bad_walk_spec_in_one_line(tmp_path, capsys):
    from depthsync_flows import cli

    rc = cli.main(["benchmark", "--dataset", "synthetic-walk=7", "--store", str(tmp_path / "s.zarr"),
                   "--out", str(tmp_path / "report")])
    err = capsys.readouterr().err
    assert rc == 2 and "depthsync: error:" in err and "synthetic-walk=SEED:FRAMES" in err
    assert not (tmp_path / "synthetic").exists() and not (tmp_path / "report").exists()


def test_cli_refuses_lengths_that_are_no_prefix_before_rendering(tmp_path, capsys):
    """A --lengths value the windows cannot answer is refused in one line before the walkthrough is
    rendered (a 2000-frame render took 15 minutes before the refusal came)."""
    from depthsync_flows import benchmark as B
    from depthsync_flows import cli

    rc = cli.main(["benchmark", "--dataset", "synthetic-walk=7:400", "--lengths", "200,400", "--store",
                   str(tmp_path / "s.zarr"), "--out", str(tmp_path / "report")])
    err = capsys.readouterr().err
    assert rc == 2 and "depthsync: error: --lengths: 200 frames is not a prefix of the windows" in err
    assert not (tmp_path / "synthetic").exists() and not (tmp_path / "report").exists()
    assert B.parse_dataset("synthetic-walk=7:400", str(tmp_path), render=False).max_frames == 400
    assert not (tmp_path / "synthetic").exists()


def test_two_runs_rendering_one_walk_keep_the_first_complete_folder(tmp_path, monkeypatch):
    """A second process that finishes the same render later keeps the first one's folder (which the
    first may be reading) and leaves no temporary folder; a folder without its marker (an interrupted
    render) is replaced."""
    from depthsync_flows import benchmark as B
    from depthsync_tasks.inputs.synthetic import walkthrough as W

    monkeypatch.setattr(B, "WALK_SIZE", (12, 16))
    root = str(tmp_path / "synthetic")
    real = W.render_walkthrough

    def slow_render(*a, **kw):  # the other process finishes while this one renders
        monkeypatch.setattr(W, "render_walkthrough", real)
        first = B.synthetic_walk_folder(5, 8, 1, root)
        open(os.path.join(first, "first.txt"), "w").close()
        return real(*a, **kw)

    monkeypatch.setattr(W, "render_walkthrough", slow_render)
    path = B.synthetic_walk_folder(5, 8, 1, root)
    assert os.path.exists(os.path.join(path, "first.txt")) and os.path.exists(os.path.join(path, ".complete"))
    assert sorted(os.listdir(root)) == [os.path.basename(path)]
    # an interrupted render (no marker) is redone
    os.remove(os.path.join(path, ".complete"))
    again = B.synthetic_walk_folder(5, 8, 1, root)
    assert (again == path and os.path.exists(os.path.join(path, ".complete"))
            and not os.path.exists(os.path.join(path, "first.txt")))
    assert len(os.listdir(os.path.join(path, "rgb"))) == 8
