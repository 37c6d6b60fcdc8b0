"""Visual odometry on point tracks (``depthsync_tasks.geometry.odometry``) and the experimental
``post.anchor_cameras = "tracks"`` built on it: the anchoring of ``known-cameras`` with cameras from the
tracks alone (no poses needed)."""
from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from test_anchoring import T, DriftingOracle, _abs_rel, _run, _walk

from depthsync_tasks.geometry.alignment import umeyama
from depthsync_tasks.geometry.odometry import track_odometry
from depthsync_tasks.method.windows import WindowInputs
from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.windows import plan_windows
from depthsync_tasks.protocols import Tracks

torch.set_num_threads(1)

#: known-cameras with the odometry's cameras (``--preset known-cameras --set post.anchor_cameras=tracks``)
TRACK_CAMERAS = presets()["known-cameras"].override({"post.anchor_cameras": "tracks"})


@pytest.fixture(scope="module")
def walk():
    return _walk()


def _similarity_error(est, gt):
    """Largest camera-centre error after the best similarity, relative to the path's extent."""
    s, R, t = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=True)
    fitted = s * est[:, :3, 3] @ R.T + t
    extent = np.linalg.norm(gt[:, :3, 3] - gt[:, :3, 3].mean(0), axis=1).max()
    return float(np.linalg.norm(fitted - gt[:, :3, 3], axis=1).max() / extent), float(s)


def test_exact_tracks_give_the_true_cameras_up_to_a_similarity(walk):
    sc, tr = walk
    c2w, info = track_odometry(tr.points[:, :16], tr.visible[:, :16], sc.intrinsics)
    assert info["posed"] == 16 and info["segments"] == 1 and "why" not in info, info
    assert info["reprojection_median"] < 1e-3
    err, _ = _similarity_error(c2w, sc.poses[:16])
    assert err < 1e-3, err
    # rotations too: the relative rotation of every frame to frame 0 matches the truth's
    for t in range(16):
        R_est = c2w[0, :3, :3].T @ c2w[t, :3, :3]
        R_gt = sc.poses[0, :3, :3].T @ sc.poses[t, :3, :3]
        assert np.abs(R_est - R_gt).max() < 1e-4


def test_known_frames_fix_the_world_frame_and_the_scale(walk):
    sc, tr = walk
    known = np.full((16, 4, 4), np.nan)
    known[:6] = sc.poses[10:16]  # the overlap with the previous window, as that window posed it
    c2w, info = track_odometry(tr.points[:, 10:26], tr.visible[:, 10:26], sc.intrinsics, known_c2w=known)
    assert info["start"] == "known" and info["posed"] == 16
    np.testing.assert_allclose(c2w[:6], sc.poses[10:16])  # kept as given
    np.testing.assert_allclose(c2w[:, :3, 3], sc.poses[10:26, :3, 3], atol=1e-5)  # no similarity needed


def test_a_camera_that_only_turns_gets_no_poses(walk):
    sc, _ = walk
    from scenes_helpers import tracks_from_world

    still = sc.poses[:16].copy()
    still[:, :3, 3] = still[:1, :3, 3]
    rng = np.random.default_rng(1)
    Xw = still[0, :3, 3] + rng.normal(size=(300, 3)) * 2.0
    tr = tracks_from_world(still, sc.intrinsics, Xw, 32, 48)
    c2w, info = track_odometry(tr.points, tr.visible, sc.intrinsics)
    assert np.isnan(c2w).all() and info["posed"] == 0
    assert "parallax" in info["why"]


def test_a_frame_that_sees_few_points_is_left_unposed(walk):
    """A frame that sees few of the reconstruction's points is a weak pose and is left unposed; the
    tracks go on past it, so the frames on either side stay one reconstruction (one scale)."""
    sc, tr = walk
    vis = tr.visible[:, :16].copy()
    seen = np.nonzero(vis[:, 9])[0]
    vis[seen[40:], 9] = False  # frame 9: 40 of its ~300 tracks survive
    c2w, info = track_odometry(tr.points[:, :16], vis, sc.intrinsics)
    assert info["support"][9] < 0.4 * np.median(info["support"])
    assert info["segment"][9] == -1 and np.isnan(c2w[9]).all()
    assert info["segments"] == 1 and set(info["segment"][:9]) == set(info["segment"][10:]) == {0}
    # without the test the weak frame stays posed
    _, info0 = track_odometry(tr.points[:, :16], vis, sc.intrinsics, weak_fraction=0)
    assert info0["segments"] == 1 and info0["segment"][9] == 0
    # a frame PnP cannot pose at all (5 tracks) does not stop the frames after it
    vis[seen[5:], 9] = False
    c2w, info = track_odometry(tr.points[:, :16], vis, sc.intrinsics)
    assert info["segment"][9] == -1 and info["posed"] == 15 and info["segments"] == 1


def test_a_cut_few_points_span_splits_the_reconstruction(walk):
    """Where few points are seen on both sides of a cut between frames (the tracks break: a fast turn,
    an occlusion), the scale can jump there: the frames on either side become separate segments."""
    sc, tr = walk
    vis = tr.visible[:, :16].copy()
    both = np.nonzero(vis[:, 8] & vis[:, 9])[0]
    vis[both[:len(both) // 2], 9:] = False  # half the tracks end at frame 8 ...
    vis[both[len(both) // 2:-25], :9] = False  # ... and the others start at frame 9, but 25
    c2w, info = track_odometry(tr.points[:, :16], vis, sc.intrinsics)
    j = int(np.nonzero(np.asarray(info["segment"]) >= 0)[0].tolist().index(8))
    assert info["span"][j] < 0.4 * np.median(info["span"]), info["span"]
    assert info["segments"] == 2 and set(info["segment"][:9]) == {0} and set(info["segment"][9:]) == {1}
    # the cut is not made between frames whose poses are known (they share the caller's scale)
    known = np.full((16, 4, 4), np.nan)
    known[:12] = sc.poses[:12]
    _, info = track_odometry(tr.points[:, :16], vis, sc.intrinsics, known_c2w=known)
    assert info["segments"] == 1, info["segment"]


@pytest.mark.parametrize("bad, message", [
    ({"points": np.zeros((3, 4))}, r"points must be \[N,T,2\]"),
    ({"K": np.eye(2)}, r"K \(intrinsics\) must be a finite \[3,3\] matrix"),
    ({"known_c2w": np.full((5, 4, 4), np.nan)}, r"known_c2w must be \[T,4,4\] with T=16"),
    ({"known_c2w": np.full((16, 4, 4), np.nan)}, r"known_c2w must give at least two frames' poses"),
    ({"min_points": 3}, r"min_points must be >= 6"),
])
def test_bad_inputs_are_named(walk, bad, message):
    sc, tr = walk
    kw = {"points": tr.points[:, :16], "visible": tr.visible[:, :16], "K": sc.intrinsics, **bad}
    if "points" in bad:
        kw["visible"] = np.zeros((3,), bool)
    with pytest.raises(ValueError, match=message):
        track_odometry(**kw)


def test_odometry_cameras_remove_the_drift_without_poses(walk):
    sc, tr = walk
    model = DriftingOracle(sc)
    windows = plan_windows(T, 16, 6)
    _, base_disp = _run(model, sc, tr, presets()["baseline"], windows)
    res, disp = _run(model, sc, tr, TRACK_CAMERAS, windows, poses=False)
    before, after = _abs_rel(base_disp, sc.depth), _abs_rel(disp, sc.depth)
    assert before > 0.1 and after < 0.03, (before, after)
    infos = [r.info["post"]["anchor"] for r in res]
    assert all(i["anchored"] for i in infos)
    # the first window starts the reconstruction; every later one goes on from the overlap's cameras
    assert infos[0]["odometry"]["start"] != "known" and all(i["odometry"]["start"] == "known" for i in infos[1:])
    assert all(i["unit_from"] == "overlap cameras" for i in infos[1:])
    assert all(i["map"] == infos[0]["map"] for i in infos)
    # the post geometry ran under the odometry's cameras, in the anchored depth's units
    assert all(i["geometry"]["poses_from"] == "input" for i in infos)


def test_odometry_cameras_restart_where_the_chain_breaks(walk):
    """A window whose overlap frames have no cameras (the previous window could not pose them) starts a
    new reconstruction; its scale is fitted to the previous window's anchored overlap."""
    sc, tr = walk
    model = DriftingOracle(sc)
    windows = plan_windows(T, 16, 6)
    cfg = TRACK_CAMERAS.override({"post.geometry": False, "geometry.poses": "pnp"})
    res, disp = _run(model, sc, tr, cfg, windows, poses=False)
    assert res[1].info["post"]["anchor"]["unit_from"] == "overlap cameras"
    # drop window 0's cameras of the overlap and rerun window 1 from it
    from depthsync_tasks.method.sampler import denoise_window

    broken = res[0]
    broken.info["post"]["anchor"]["cameras"] = [None] * 16
    rgb = torch.from_numpy(sc.rgb).permute(0, 3, 1, 2).float() / 255
    s, e = windows[1]
    r = denoise_window(model, WindowInputs(rgb[s:e], overlap=6, intrinsics=sc.intrinsics,
                                           tracks=Tracks(tr.points[:, s:e], tr.visible[:, s:e]), seed=0),
                       cfg, broken)
    info = r.info["post"]["anchor"]
    assert info["anchored"] and info["odometry"]["start"] != "known" and info["unit_from"] == "overlap values (restart)"
    # the restarted window lands on the same scale as the chained one (exact tracks: within 2 %)
    np.testing.assert_allclose(r.values.numpy(), res[1].values.numpy(), rtol=0.02,
                               atol=0.02 * float(res[1].values.abs().max()))


@pytest.mark.parametrize("kept, chained", [(4, True), (2, False)])
def test_a_partly_posed_overlap_carries_the_chain_from_half_its_frames(walk, kept, chained):
    """The previous window's last segment may not reach back over the whole overlap (its first frames
    were split off, or unposed): with cameras for at least half the overlap frames the odometry goes on
    from those (the chain's scale kept), with fewer it restarts."""
    sc, tr = walk
    model = DriftingOracle(sc)
    windows = plan_windows(T, 16, 6)
    cfg = TRACK_CAMERAS.override({"post.geometry": False, "geometry.poses": "pnp"})
    res, _ = _run(model, sc, tr, cfg, windows, poses=False)
    from depthsync_tasks.method.sampler import denoise_window

    part = res[0]
    rows = list(part.info["post"]["anchor"]["cameras"])
    part.info["post"]["anchor"]["cameras"] = [None] * (16 - kept) + rows[16 - kept:]  # the overlap's last `kept`
    rgb = torch.from_numpy(sc.rgb).permute(0, 3, 1, 2).float() / 255
    s, e = windows[1]
    r = denoise_window(model, WindowInputs(rgb[s:e], overlap=6, intrinsics=sc.intrinsics,
                                           tracks=Tracks(tr.points[:, s:e], tr.visible[:, s:e]), seed=0),
                       cfg, part)
    info = r.info["post"]["anchor"]
    assert info["anchored"]
    if chained:
        assert info["odometry"]["start"] == "known" and info["odometry"]["known_frames"] == [2, 3, 4, 5]
        assert info["unit_from"] == "overlap cameras"
    else:
        assert info["odometry"]["start"] != "known" and info["unit_from"] == "overlap values (restart)"
    np.testing.assert_allclose(r.values.numpy(), res[1].values.numpy(), rtol=0.02,
                               atol=0.02 * float(res[1].values.abs().max()))


def test_odometry_cameras_need_no_poses_in_the_input():
    from depthsync_flows.tasks.windows import anchor_poses_missing

    no_poses = {"has_gt_poses": False}
    assert anchor_poses_missing(TRACK_CAMERAS, no_poses, "v") is None
    assert "needs the input's camera poses" in anchor_poses_missing(presets()["known-cameras"], no_poses, "v")


def test_chaining_by_the_overlap_values_instead_of_the_cameras(walk):
    sc, tr = walk
    model = DriftingOracle(sc)
    windows = plan_windows(T, 16, 6)
    cfg = TRACK_CAMERAS.override({"post.anchor_chain": "overlap"})
    res, disp = _run(model, sc, tr, cfg, windows, poses=False)
    infos = [r.info["post"]["anchor"] for r in res]
    assert all(i["odometry"]["start"] != "known" for i in infos)  # every window reconstructs afresh
    assert all(i["unit_from"] == "overlap values (restart)" for i in infos[1:])
    assert _abs_rel(disp, sc.depth) < 0.03


class InvertedOracle(DriftingOracle):
    """Gets the depth order backwards: its disparity falls where the true one rises."""

    def predict(self, rgb):
        return 1.0 - super().predict(rgb)


def test_a_first_window_that_runs_against_the_reconstruction_keeps_its_prediction(walk):
    sc, tr = walk
    model = InvertedOracle(sc)
    rgb = torch.from_numpy(sc.rgb[:16]).permute(0, 3, 1, 2).float() / 255
    from depthsync_tasks.method.sampler import denoise_window

    r = denoise_window(model, WindowInputs(rgb, intrinsics=sc.intrinsics,
                                           tracks=Tracks(tr.points[:, :16], tr.visible[:, :16]), seed=0),
                       TRACK_CAMERAS)
    info = r.info["post"]["anchor"]
    assert not info["anchored"] and "non-positive scale" in info["why"] and info["map"] is None
    np.testing.assert_allclose(r.values.numpy(), model.predict(rgb).numpy(), rtol=1e-6)


@pytest.mark.parametrize("overrides, message", [
    ({"post.anchor_cameras": "tracks"}, r"post.anchor_cameras='tracks' .* needs post.anchor=true"),
    ({"post.anchor_chain": "overlap"}, r"post.anchor_chain='overlap' .* needs post.anchor_cameras='tracks'"),
])
def test_odometry_keys_without_what_they_need_are_refused(overrides, message):
    from depthsync_tasks.method.conflicts import config_conflict

    why = config_conflict(presets()["baseline"].override(overrides))
    assert why is not None and re.search(message, why), why


def _rotation_errors(c2w, gt):
    out = []
    for t in range(len(gt)):
        R = (c2w[0, :3, :3].T @ c2w[t, :3, :3]).T @ (gt[0, :3, :3].T @ gt[t, :3, :3])
        out.append(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return np.array(out)


def test_the_start_takes_a_wide_baseline_when_the_window_allows(walk):
    sc, tr = walk
    _, info = track_odometry(tr.points, tr.visible, sc.intrinsics)
    assert info["start"][1] - info["start"][0] >= 24, info["start"]
    # a window too short for the wide tier still starts, from the short one
    _, info = track_odometry(tr.points[:, :20], tr.visible[:, :20], sc.intrinsics)
    assert info["posed"] == 20 and info["start"][1] - info["start"][0] <= 16


def test_noisy_tracks_keep_the_rotations_on_a_validation_walk(validation_walk):
    """The first window of validation walk 9,100,001 (96x128): with 0.2 px of noise on exact tracks, a
    start 4-16 frames wide posed frame 60 34 degrees off
    (``benchmarks/studies/odometry/odometry_rotation.py`` before the wide tier); the wide start keeps every
    frame's rotation within a degree."""
    sc, exact_tracks = validation_walk
    pts, vis = exact_tracks(sc, 0, 90, 0.2, seed=0)
    c2w, info = track_odometry(pts, vis, sc.intrinsics)
    assert info["posed"] == 90 and info["start"][1] - info["start"][0] >= 24, info["start"]
    assert _rotation_errors(c2w, sc.poses[:90]).max() < 1.0


@pytest.fixture(scope="module")
def validation_walk():
    """Validation walk 9,100,001 at 96x128 and the exact-track maker the odometry studies use."""
    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough
    from depthsync_tasks.tracking.exact import exact_tracks

    return render_walkthrough(9_100_001, num_frames=510, height=96, width=128, rooms=2), exact_tracks


def test_the_bundle_adjustment_converges_to_the_truth(walk):
    """Exact tracks, every free pose and point perturbed: the adjustment brings them back to the truth (the
    former 100 L-BFGS iterations stopped short, which left noisy reconstructions biased)."""
    from depthsync_tasks.geometry.odometry import _bundle_adjust_lbfgs, _bundle_adjust_lm
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import triangulate_tracks

    sc, tr = walk
    pts, vis = np.asarray(tr.points[:, :16], np.float64), np.asarray(tr.visible[:, :16])
    w2c = invert_pose(sc.poses[:16])
    X, ok = triangulate_tracks(pts, vis, sc.intrinsics, w2c, min_parallax_deg=1.0)
    assert ok.sum() > 50
    rng = np.random.default_rng(3)
    bad = w2c.copy()
    bad[2:, :3, 3] += rng.normal(scale=0.02, size=(14, 3))
    Xb = X + rng.normal(scale=0.02, size=X.shape) * ok[:, None]
    fixed = np.zeros(16, bool)
    fixed[:2] = True  # two known frames fix the world frame and the scale
    out, Xo = _bundle_adjust_lm(pts, vis, sc.intrinsics, bad, np.ones(16, bool), fixed, Xb, ok, 50, huber=1.0)
    np.testing.assert_array_equal(out[:2], bad[:2])
    c_out, c_gt = invert_pose(out)[:, :3, 3], sc.poses[:16, :3, 3]
    assert np.abs(c_out - c_gt).max() < 1e-5, np.abs(c_out - c_gt).max()
    assert np.abs(Xo[ok] - X[ok]).max() < 1e-4
    # the L-BFGS adjustment (tracked-cameras' own) stops short: the perturbation mostly stays
    out, _ = _bundle_adjust_lbfgs(pts, vis, sc.intrinsics, bad, np.ones(16, bool), fixed, Xb, ok, 100, huber=1.0)
    assert np.abs(invert_pose(out)[:, :3, 3] - c_gt).max() > 1e-3


def test_noisy_tracks_carry_the_overlaps_scale_past_it(validation_walk):
    """Windows of validation walk 9,100,001 with their overlap's true cameras and 0.2 px of noise on exact
    tracks: with ``adjustment="lm"`` the frames past the overlap keep the overlap's scale (their path from the
    last overlap frame came out 4.6, 4.1 and 7.3 % short with L-BFGS; a chain of windows compounds that)."""
    sc, exact_tracks = validation_walk
    ratios = []
    for a in (60, 120, 420):
        pts, vis = exact_tracks(sc, a, 90, 0.2, seed=a)
        known = np.full((90, 4, 4), np.nan)
        known[:30] = sc.poses[a:a + 30]
        c2w, info = track_odometry(pts, vis, sc.intrinsics, known_c2w=known, adjustment="lm")
        assert info["posed"] == 90, info
        c0 = sc.poses[a + 29, :3, 3]
        est = np.linalg.norm(c2w[30:, :3, 3] - c0, axis=1)
        true = np.linalg.norm(sc.poses[a + 30:a + 90, :3, 3] - c0, axis=1)
        ratios.append(float(np.median(est[true > 0.05] / true[true > 0.05])))
    assert np.abs(np.log(ratios)).max() < 0.01, ratios


class WindowScaledOracle(DriftingOracle):
    """Its windows come out in scales of their own: the window starting at frame ``s`` is ``1 + s / 5`` times
    the normalised disparity (a real model's per-window scale, left as it comes)."""

    def predict(self, rgb):
        start = int(np.argmin([float((self.rgb[s] - rgb[0]).abs().max()) for s in range(len(self.rgb))]))
        return super().predict(rgb) * (1.0 + start / 5.0)


def _run_blind(model, sc, tr, cfg, windows, blind):
    """``_run`` with window ``blind`` given no visible tracks (left as predicted)."""
    from depthsync_tasks.method.video import run_windows

    rgb = torch.from_numpy(sc.rgb).permute(0, 3, 1, 2).float() / 255
    tracks = [Tracks(tr.points[:, s:e], tr.visible[:, s:e] & (k != blind)) for k, (s, e) in enumerate(windows)]
    out = run_windows(model, rgb, cfg, intrinsics=sc.intrinsics, tracks=tracks, windows=windows)
    return out.results, out.values.numpy()


@pytest.mark.parametrize("bridge", [True, False])
def test_a_window_left_as_predicted_is_bridged_to_the_previous_one(walk, bridge):
    """A window the anchoring leaves as predicted (here: it sees no track) is fitted, scale and shift, to
    the previous window's values on the overlap (``post.anchor_bridge``), so the next window's restart goes
    on in the video's units; without it that window keeps the model's own scale for it, and the restart
    carries that scale on."""
    sc, tr = walk
    model = WindowScaledOracle(sc)
    windows = plan_windows(T, 16, 6)
    cfg = TRACK_CAMERAS.override({"post.geometry": False, "geometry.poses": "pnp", "post.anchor_bridge": bridge})
    res, disp = _run_blind(model, sc, tr, cfg, windows, blind=1)
    infos = [r.info["post"]["anchor"] for r in res]
    assert not infos[1]["anchored"] and infos[2]["unit_from"] == "overlap values (restart)"
    if bridge:
        a, b = infos[1]["bridge"]
        assert a > 0
        o = windows[0][1] - windows[1][0]
        # one scale and shift over the overlap: the overlap's level (its mean) is the previous window's
        np.testing.assert_allclose(float(res[1].values[:o].mean()), float(res[0].values[-o:].mean()), rtol=1e-3)
        assert _abs_rel(disp, sc.depth) < 0.03
    else:
        assert "bridge" not in infos[1]
        np.testing.assert_allclose(res[1].values.numpy(),
                                   model.predict(torch.from_numpy(sc.rgb[windows[1][0]:windows[1][1]])
                                                 .permute(0, 3, 1, 2).float() / 255).numpy(), rtol=1e-6)
        assert _abs_rel(disp, sc.depth) > 0.1


@pytest.mark.parametrize("shortest", [0, 8])
def test_segments_are_linked_by_their_fits_and_short_ones_left_out(walk, shortest):
    """A window the odometry splits in two (few points span frames 8-9): with ``post.anchor_link = "fits"``
    the second segment's unit comes from the two segments' pooled fits next to the split, applied to the
    prediction around it; a segment shorter than ``post.anchor_min_segment_frames`` is not anchored (its
    frames take the pooled fit of the last anchored frames). Either way the second segment lands near the
    first one's scale (the drifting oracle's own per-frame wander, 15 % over these frames, bounds how near)."""
    from depthsync_tasks.method.anchoring import anchor_window

    sc, tr = walk
    vis = tr.visible[:, :16].copy()
    both = np.nonzero(vis[:, 8] & vis[:, 9])[0]
    vis[both[:len(both) // 2], 9:] = False
    vis[both[len(both) // 2:-25], :9] = False
    rgb = torch.from_numpy(sc.rgb[:16]).permute(0, 3, 1, 2).float() / 255
    raw = DriftingOracle(sc).predict(rgb).double()
    cfg = presets()["tracked-cameras"].override({"post.anchor_min_segment_frames": shortest, "post.anchor_link": "fits",
                                                 "post.anchor_adjustment": "lm"})
    out, info = anchor_window(raw, "disparity", Tracks(tr.points[:, :16], vis), sc.intrinsics, None, cfg.post, None)
    segs = info["segments"]
    assert info["anchored"] and info["odometry"]["segments"] == 2 and segs[0]["anchored"]
    if shortest:
        assert not segs[1]["anchored"] and "post.anchor_min_segment_frames 8" in segs[1]["why"]
    else:
        assert segs[1]["anchored"] and segs[1]["unit"] > 0
    m = info["map"]
    ref = (out.numpy() - m[1]) / m[0]  # in the reconstruction's inverse-depth units
    per_frame = np.median(ref * sc.depth[:16], axis=(1, 2))
    assert np.abs(np.log(per_frame / np.median(per_frame))).max() < 0.3, per_frame
