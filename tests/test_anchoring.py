"""``post.anchor`` (the ``known-cameras`` preset) in the window sampler: each frame's disparity fitted to
the window's tracks triangulated with known cameras, one affine map shared by all windows."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scenes_helpers import tracks_from_world, turning_camera

from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough
from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import denoise_window
from depthsync_tasks.method.video import run_windows
from depthsync_tasks.method.windows import WindowInputs
from depthsync_tasks.method.windows import plan_windows
from depthsync_tasks.protocols import Tracks

torch.set_num_threads(1)
T, H, W = 40, 32, 48


def _walk():
    sc = render_walkthrough(4, num_frames=T, height=H, width=W, rooms=1)
    K = sc.intrinsics
    # exact tracks: frame-0 and frame-20 pixels at their true depth, projected into every frame
    rng = np.random.default_rng(0)
    Xw = []
    for f in (0, 20):
        uv = np.stack([rng.uniform(0, W - 1, 200), rng.uniform(0, H - 1, 200)], -1)
        z = sc.depth[f][np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
        Xc = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T * z[:, None]
        Xw.append(Xc @ sc.poses[f][:3, :3].T + sc.poses[f][:3, 3])
    Xw = np.concatenate(Xw)
    tr = tracks_from_world(sc.poses, K, Xw, H, W)
    # hidden behind something nearer: not visible
    Xc = np.einsum("tji,ntj->nti", sc.poses[:, :3, :3], Xw[:, None, :] - sc.poses[None, :, :3, 3])
    px = np.clip(np.round(tr.points).astype(int), 0, [W - 1, H - 1])
    seen = sc.depth[np.arange(T)[None, :], px[..., 1], px[..., 0]]
    return sc, Tracks(tr.points, tr.visible & (np.abs(Xc[..., 2] - seen) < 0.03 * seen))


@pytest.fixture(scope="module")
def walk():
    return _walk()


class DriftingOracle:
    """A regression "model" that returns the true disparity of the frames it is given, with a scale
    and shift that wander from frame to frame, normalised per window as a real model's output is."""

    name, version, output_space, invariance = "drifting-oracle", "1", "disparity", "affine"
    resolution_multiple, default_resolution, schedule = 1, (H, W), None
    latent_channels = latent_scale = 1

    def __init__(self, sc):
        self.rgb = torch.from_numpy(sc.rgb).permute(0, 3, 1, 2).float() / 255
        t = np.arange(sc.rgb.shape[0])
        disp = 1.0 / sc.depth
        self.values = (np.exp(0.5 * np.sin(t / 10.0))[:, None, None] * disp
                       + 0.3 * disp.mean() * (t / len(t))[:, None, None])

    def predict(self, rgb):
        start = int(np.argmin([float((self.rgb[s] - rgb[0]).abs().max()) for s in range(len(self.rgb))]))
        v = self.values[start : start + rgb.shape[0]]
        return torch.from_numpy((v - v.min()) / (v.max() - v.min())).float()


def _run(model, sc, tr, cfg, windows, poses=True):
    rgb = torch.from_numpy(sc.rgb).permute(0, 3, 1, 2).float() / 255
    out = run_windows(model, rgb, cfg, intrinsics=sc.intrinsics, windows=windows,
                      tracks=lambda s, e: Tracks(tr.points[:, s:e], tr.visible[:, s:e]),
                      poses=sc.poses if poses else None)
    return out.results, out.values.numpy()


def _abs_rel(disp, depth):
    A = np.stack([disp.ravel(), np.ones(disp.size)], 1)
    (a, b), *_ = np.linalg.lstsq(A, 1 / depth.ravel(), rcond=None)
    return float(np.mean(np.abs(1 / np.clip(a * disp + b, 1e-6, None) - depth) / depth))


def test_known_cameras_remove_the_drift_across_windows(walk):
    sc, tr = walk
    model = DriftingOracle(sc)
    windows = plan_windows(T, 16, 6)
    base, base_disp = _run(model, sc, tr, presets()["baseline"], windows)
    anch, anch_disp = _run(model, sc, tr, presets()["known-cameras"], windows)
    before, after = _abs_rel(base_disp, sc.depth), _abs_rel(anch_disp, sc.depth)
    assert before > 0.1, before
    assert after < 0.02, (before, after)
    infos = [r.info["post"]["anchor"] for r in anch]
    assert all(i["anchored"] for i in infos) and infos[0]["triangulated"] > 50
    # one map for the video: fixed by the first window, read by every later one from its predecessor
    assert all(i["map"] == infos[0]["map"] for i in infos)
    # the stored latents are the anchored values (a regression model's latents are its values)
    np.testing.assert_allclose(anch[1].latents[:, 0].numpy(), anch[1].values.numpy(), rtol=1e-6)


def test_known_cameras_need_poses_and_tracks(walk):
    sc, tr = walk
    with pytest.raises(ValueError, match="post.anchor .* needs the window's point tracks and the input's camera poses"):
        _run(DriftingOracle(sc), sc, tr, presets()["known-cameras"], [(0, 16)], poses=False)
    rgb = torch.from_numpy(sc.rgb[:16]).permute(0, 3, 1, 2).float() / 255
    with pytest.raises(ValueError, match=r"poses must be \[T,4,4\] camera-to-world matrices with T=16"):
        denoise_window(DriftingOracle(sc),
                       WindowInputs(rgb, intrinsics=sc.intrinsics,
                                    tracks=Tracks(tr.points[:, :16], tr.visible[:, :16]), poses=sc.poses[:15], seed=0),
                       presets()["known-cameras"])


def test_frames_without_a_pose_see_no_track(walk):
    sc, tr = walk
    poses = sc.poses.copy()
    poses[5:9] = np.nan  # a dataset's pose file with missing rows
    model = DriftingOracle(sc)
    rgb = torch.from_numpy(sc.rgb[:16]).permute(0, 3, 1, 2).float() / 255
    tracks = Tracks(tr.points[:, :16], tr.visible[:, :16])
    r = denoise_window(model, WindowInputs(rgb, intrinsics=sc.intrinsics, tracks=tracks, poses=poses[:16], seed=0),
                       presets()["known-cameras"])
    info = r.info["post"]["anchor"]
    assert info["anchored"] and info["frames_without_pose"] == 4
    assert torch.isfinite(r.values).all()


def test_a_window_without_baseline_is_left_as_predicted(walk):
    sc, tr = walk
    still = sc.poses.copy()
    still[:, :3, 3] = still[:1, :3, 3]  # the camera only turns: no parallax, nothing triangulates
    model = DriftingOracle(sc)
    rgb = torch.from_numpy(sc.rgb[:16]).permute(0, 3, 1, 2).float() / 255
    tracks = Tracks(tr.points[:, :16], tr.visible[:, :16])
    r = denoise_window(model, WindowInputs(rgb, intrinsics=sc.intrinsics, tracks=tracks, poses=still[:16], seed=0),
                       presets()["known-cameras"])
    info = r.info["post"]["anchor"]
    assert not info["anchored"] and "no frame sees a triangulated point" in info["why"]
    np.testing.assert_allclose(r.values.numpy(), model.predict(rgb).numpy(), rtol=1e-6)


def test_known_cameras_on_the_toy_diffusion_model(walk):
    """The diffusion path: decode, anchor, re-encode; the next window reads the first one's map."""
    from depthsync_plugins.builtin.svd import ToySVDDepthModel

    sc, tr = walk
    toy = ToySVDDepthModel(seed=0)
    small = type(sc)(rgb=sc.rgb[:, :32, :32], depth=sc.depth[:, :32, :32], normals=sc.normals[:, :, :32, :32],
                     poses=sc.poses, intrinsics=sc.intrinsics, motion_mask=sc.motion_mask[:, :32, :32])
    inside = (tr.points[..., 0] <= 31) & (tr.points[..., 1] <= 31)
    tr32 = Tracks(tr.points, tr.visible & inside)
    windows = plan_windows(T, 16, 6)[:2]
    cfg = presets()["known-cameras"]
    res, disp = _run(toy, small, tr32, cfg, windows)
    base, _ = _run(toy, small, tr32, presets()["baseline"], windows)
    assert np.isfinite(disp).all() and disp.shape == (windows[-1][1], 32, 32)
    assert (res[0].info["post"]["anchor"]["anchored"]
            and res[1].info["post"]["anchor"]["map"] == res[0].info["post"]["anchor"]["map"])
    assert not np.allclose(res[0].values.numpy(), base[0].values.numpy())


def test_post_geometry_runs_on_the_anchored_depth_under_the_input_poses(walk):
    """known-cameras with post.geometry: the geometry losses get the input's poses and optimise the
    anchored depth (the poses' units) before the window is mapped into the model's range."""
    sc, tr = walk
    model = DriftingOracle(sc)
    windows = plan_windows(T, 16, 6)
    cfg = presets()["known-cameras"].override({"post.geometry_iters": 20})
    assert cfg.post.geometry and cfg.geometry.poses == "input"  # the preset's own setting
    anchor_only = presets()["known-cameras"].override({"post.geometry": False, "geometry.poses": "pnp"})
    plain, plain_disp = _run(model, sc, tr, anchor_only, windows)
    res, disp = _run(model, sc, tr, cfg, windows)
    infos = [r.info["post"]["anchor"] for r in res]
    assert all(i["anchored"] and i["geometry"]["poses_from"] == "input" for i in infos)
    assert all(i["geometry"]["pairs"] > 0 and i["geometry"]["final"]["total"] <= i["geometry"]["initial"]["total"]
               for i in infos)
    assert "geometry" not in res[0].info["post"]  # run once, inside the anchoring, not again after it
    assert all(i["map"] == infos[0]["map"] for i in infos)
    assert not np.allclose(disp, plain_disp)
    # exact tracks and poses: the geometry keeps the anchored accuracy (measured 0.012 both ways)
    assert _abs_rel(disp, sc.depth) < max(0.02, 1.2 * _abs_rel(plain_disp, sc.depth))
    # the same with PnP poses (geometry.poses = "pnp") also runs on the anchored depth
    pnp, _ = _run(model, sc, tr, cfg.override({"geometry.poses": "pnp"}), windows[:1])
    assert pnp[0].info["post"]["anchor"]["geometry"]["poses_from"] == "pnp"


@pytest.mark.parametrize("overrides, message", [
    ({"geometry.poses": "input"},
     r"post.anchor=true and post.geometry=true .* got post.anchor=true, post.geometry=false"),
    ({"geometry.poses": "input", "post.geometry": True, "geometry.enabled": True},
     r"in-loop geometry guidance \(geometry.enabled\) .* set geometry.enabled=false or geometry.poses=pnp"),
])
def test_input_poses_only_for_the_anchored_post_geometry(walk, overrides, message):
    sc, tr = walk
    cfg = presets()["known-cameras"].override({"post.geometry": False, **overrides})
    with pytest.raises(ValueError, match=message):
        _run(DriftingOracle(sc), sc, tr, cfg, [(0, 16)])


def _turning_camera(turn_deg_per_frame, step, n=16, seed=3):
    """``scenes_helpers.turning_camera`` at this module's frame size."""
    return turning_camera(turn_deg_per_frame, step, H, W, n=n, seed=seed)


def test_parallax_ratio_reads_the_translation_against_the_rotation():
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import parallax_ratio, triangulate_tracks

    K, c2w, tr, _ = _turning_camera(1.5, 0.01)
    w2c = invert_pose(c2w)
    X, ok = triangulate_tracks(tr.points, tr.visible, K, w2c, min_parallax_deg=1.0)
    assert ok.sum() > 50
    ratio, info = parallax_ratio(w2c, X, ok, tr.visible)
    assert info["path"] == pytest.approx(0.15) and info["rotation_deg"] == pytest.approx(22.5)
    assert 2.0 < info["median_depth"] < 3.0
    assert ratio == pytest.approx((0.15 / info["median_depth"]) / np.radians(22.5))
    # the same points seen from cameras that do not turn: no rotation, an unbounded ratio
    _, c2, tr2, _ = _turning_camera(0.0, 0.05)
    X2, ok2 = triangulate_tracks(tr2.points, tr2.visible, K, invert_pose(c2), min_parallax_deg=1.0)
    assert parallax_ratio(invert_pose(c2), X2, ok2, tr2.visible)[0] == float("inf")
    # frames without a pose are left out of the path and the rotation; one posed frame says nothing
    w2 = w2c.copy()
    w2[8:] = np.nan
    assert parallax_ratio(w2, X, ok, tr.visible)[1]["path"] == pytest.approx(0.07)
    w2[1:] = np.nan
    assert np.isnan(parallax_ratio(w2, X, ok, tr.visible)[0])


@pytest.mark.parametrize("preset", ["known-cameras", "tracked-cameras"])
def test_a_camera_that_mostly_turns_is_left_as_predicted(preset):
    """Both camera sources: a window whose cameras turn 1.5 degrees a frame and move 0.01 (ratio about 0.15
    for the input's poses) is anchored with the check off and left as predicted with it at 0.3."""
    from depthsync_tasks.method.anchoring import anchor_window

    K, c2w, tr, values = _turning_camera(1.5, 0.01)
    post = presets()[preset].post
    poses = torch.from_numpy(c2w)
    off = dataclasses.replace(post, anchor_min_parallax_ratio=0.0)
    _, info = anchor_window(values, "disparity", tr, K, poses, off, None)
    assert info["anchored"], info.get("why")
    assert 0.05 < info["parallax_ratio"] < 0.3
    on = dataclasses.replace(post, anchor_min_parallax_ratio=0.3)
    out, info = anchor_window(values, "disparity", tr, K, poses, on, None)
    assert not info["anchored"] and "the cameras mostly turn" in info["why"] and "0.3" in info["why"]
    assert torch.equal(out, values)
    # moving four times faster with the same turn: anchored under the same check
    K, c2w, tr, values = _turning_camera(1.5, 0.04)
    _, info = anchor_window(values, "disparity", tr, K, torch.from_numpy(c2w), on, None)
    assert info["anchored"] and info["parallax_ratio"] > 0.3, info
