"""Estimated cameras (issue 42 parts 2 and 3): the gates that leave a window as predicted when its cameras
are poor (few registered frames, tracks the cameras do not explain), the ``tracks`` estimator (the odometry
over the whole video), and the cameras' ATE / RPE against ground truth."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from scenes_helpers import turning_camera

H, W = 48, 64


def _moving_camera(n=16, step=0.05, seed=3):
    """Cameras moving ``step`` along x and turning slowly (0.3 degrees a frame), exact tracks of points 2-3
    units in front of them, and the true disparity at every pixel (``scenes_helpers.turning_camera``)."""
    return turning_camera(0.3, step, H, W, n=n, seed=seed)


def _jittered(c2w, sigma, seed=0):
    """``c2w`` with each camera's position moved by Gaussian noise of ``sigma`` (the cameras' own error)."""
    out = c2w.copy()
    out[:, :3, 3] += np.random.default_rng(seed).normal(0, sigma, (len(c2w), 3))
    return out


# ---------------------------------------------------------------- the reprojection of the tracks
def test_the_tracks_reproject_exactly_under_true_cameras_and_not_under_wrong_ones():
    from depthsync_tasks.geometry.camera_quality import track_reprojection
    from depthsync_tasks.geometry.poses import invert_pose

    K, c2w, tr, _ = _moving_camera()
    posed = np.ones(len(c2w), bool)
    true = track_reprojection(tr.points, tr.visible, K, invert_pose(c2w), posed)
    assert true["tracks"] > 500 and true["median_px"] < 1e-6
    # 2 cm of position error against 5 cm steps: the tracks no longer meet in one point
    wrong = track_reprojection(tr.points, tr.visible, K, invert_pose(_jittered(c2w, 0.02)), posed)
    assert wrong["median_px"] > 0.3, wrong
    # the unposed frames' rows are not read, whatever they hold
    half = posed.copy()
    half[::2] = False
    P = invert_pose(c2w)
    P[~half] = np.nan
    assert track_reprojection(tr.points, tr.visible, K, P, half)["median_px"] < 1e-6
    with pytest.raises(ValueError, match=r"w2c must be \[T,4,4\] and posed \[T\] bool"):
        track_reprojection(tr.points, tr.visible, K, P, half[:-1])


def test_the_gate_says_why_in_one_line():
    from types import SimpleNamespace

    from depthsync_tasks.geometry.camera_quality import camera_gate

    post = SimpleNamespace(anchor_min_registered=0.5, anchor_max_reprojection=1.0)
    few = np.array([True] * 3 + [False] * 5)
    assert camera_gate(few, post, None) == ("3 of the window's 8 frames have a camera (post.anchor_min_registered "
                                            "0.5): too few registered to anchor to")
    assert camera_gate(np.ones(8, bool), post, {"median_px": 0.4, "tracks": 100}) is None
    why = camera_gate(np.ones(8, bool), post, {"median_px": 2.5, "tracks": 100})
    assert why.startswith("the tracks reproject under the cameras with a median error of 2.5 px") and "\n" not in why
    # each check off at 0
    off = SimpleNamespace(anchor_min_registered=0.0, anchor_max_reprojection=0.0)
    assert camera_gate(few, off, {"median_px": 99.0, "tracks": 100}) is None


# ---------------------------------------------------------------- the gates in the anchoring
def test_the_anchoring_leaves_a_window_with_poor_cameras_as_predicted():
    from depthsync_tasks.method.anchoring import anchor_window
    from depthsync_tasks.method.presets import presets, with_camera_gates

    K, c2w, tr, values = _moving_camera()
    gated = with_camera_gates(presets()["known-cameras"]).post
    plain = presets()["known-cameras"].post
    # true cameras: anchored under the gates, the same result as without them
    out, info = anchor_window(values, "disparity", tr, K, torch.from_numpy(c2w), gated, None)
    ref, ref_info = anchor_window(values, "disparity", tr, K, torch.from_numpy(c2w), plain, None)
    assert info["anchored"] and info["reprojection_px"] < 1e-6
    assert torch.equal(out, ref) and "reprojection_px" not in ref_info
    # cameras that do not explain the tracks (3 cm of error: 0.75 px at 48x64, against the gate at 0.5 px)
    bad = torch.from_numpy(_jittered(c2w, 0.03))
    strict = dataclasses.replace(gated, anchor_max_reprojection=0.5)
    out, info = anchor_window(values, "disparity", tr, K, bad, strict, None)
    assert not info["anchored"] and "the cameras do not explain the tracks" in info["why"], info
    assert 0.5 < info["reprojection_px"] < 1.0
    assert torch.equal(out, values)
    _, info = anchor_window(values, "disparity", tr, K, bad, plain, None)  # without the gate they are used
    assert info["anchored"]
    # most frames unregistered (NaN rows): too few to anchor to
    sparse = c2w.copy()
    sparse[3:13] = np.nan
    out, info = anchor_window(values, "disparity", tr, K, torch.from_numpy(sparse), gated, None)
    assert not info["anchored"] and "6 of the window's 16 frames have a camera" in info["why"]
    assert torch.equal(out, values)
    _, info = anchor_window(values, "disparity", tr, K, torch.from_numpy(sparse),
                            dataclasses.replace(gated, anchor_min_registered=0.25), None)
    assert info["anchored"], info.get("why")


# ---------------------------------------------------------------- the relative motion against PnP on the depth
def _drifting(c2w, deg_per_frame):
    """``c2w`` with camera ``t`` turned by a further ``deg_per_frame * t`` about its x axis: a relative rotation
    that is wrong by ``deg_per_frame`` a frame, the positions untouched."""
    out = c2w.copy()
    for t in range(len(c2w)):
        a = np.radians(deg_per_frame * t)
        out[t, :3, :3] = out[t, :3, :3] @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    return out


def _creeping_camera():
    """The issue's case: a camera that moves 5 mm a frame at 2-3 units (1.2 degrees of parallax over 10 frames)
    while it turns 0.3 degrees a frame."""
    return turning_camera(0.3, 0.005, H, W, n=24, seed=3)


def test_the_relative_motion_reads_a_wrong_rotation_against_the_parallax():
    from depthsync_tasks.geometry.alignment import depth_from_disparity
    from depthsync_tasks.geometry.camera_quality import relative_motion_check, track_reprojection
    from depthsync_tasks.geometry.poses import invert_pose

    K, c2w, tr, values = _creeping_camera()
    depth = depth_from_disparity(values.numpy().astype(np.float64))
    posed = np.ones(len(c2w), bool)
    true = relative_motion_check(depth, tr.points, tr.visible, K, invert_pose(c2w), posed)
    assert true["pairs"] == 14 and true["gap"] == 10
    assert true["rotation_deg"] < 0.1 and 1.0 < true["parallax_deg"] < 1.5 and true["ratio"] < 0.1, true
    assert true["direction_deg"] < 1.0 and true["size_spread"] < 1.1, true
    # steps that jump in scale half-way (an odometry's chunks badly linked): the spread of the steps shows it
    jump = c2w.copy()
    jump[12:, :3, 3] = jump[11, :3, 3] + 3.0 * (jump[12:, :3, 3] - jump[11, :3, 3])
    assert relative_motion_check(depth, tr.points, tr.visible, K, invert_pose(jump), posed)["size_spread"] > 1.5
    # 0.1 degrees a frame of rotation error: 1 degree over the 10 frames, against 1.2 of parallax ...
    bad = invert_pose(_drifting(c2w, 0.1))
    wrong = relative_motion_check(depth, tr.points, tr.visible, K, bad, posed)
    assert 0.9 < wrong["rotation_deg"] < 1.1 and 0.7 < wrong["ratio"] < 1.0, wrong
    # ... which the tracks' reprojection does not see (0.6 px: the points move to fit the wrong cameras)
    assert track_reprojection(tr.points, tr.visible, K, bad, posed, min_parallax_deg=0.5)["median_px"] < 1.0
    # the depth's units do not matter; unposed frames are skipped (each frame pairs with the first posed one
    # 10 or more frames on)
    assert relative_motion_check(7.0 * depth, tr.points, tr.visible, K, bad, posed)["ratio"] == pytest.approx(
        wrong["ratio"], rel=1e-3)
    few = posed.copy()
    few[5:15] = False
    part = relative_motion_check(depth, tr.points, tr.visible, K, bad, few)
    assert part["pairs"] == 5 and part["ratio"] > 0.7  # frames 0-4, each with frame 15
    # a depth with holes (a sensor's invalid pixels): the points on them are left out, the parallax still read
    holed = depth.copy()
    holed[:, ::4] = np.nan
    part = relative_motion_check(holed, tr.points, tr.visible, K, invert_pose(c2w), posed)
    assert part["pairs"] == 14 and 1.0 < part["parallax_deg"] < 1.5 and part["ratio"] < 0.1, part
    none = relative_motion_check(depth, tr.points, tr.visible, K, bad, np.arange(24) < 5)
    assert none["pairs"] == 0 and np.isnan(none["ratio"])
    with pytest.raises(ValueError, match=r"depth must be \[T,H,W\], w2c \[T,4,4\] and posed \[T\] bool"):
        relative_motion_check(depth[:-1], tr.points, tr.visible, K, bad, posed)


def test_the_anchoring_leaves_a_window_whose_relative_rotation_is_wrong_as_predicted():
    """The motion gate (``post.anchor_max_motion_error``, on for estimated cameras): cameras whose rotation
    drifts by 0.1 degrees a frame explain the tracks (under the 1-pixel gate) and pass the rotation check, and
    are used without the gate; with it the window is left as predicted, and the true cameras are kept."""
    from depthsync_tasks.method.anchoring import anchor_window
    from depthsync_tasks.method.presets import ESTIMATED_CAMERA_GATES, presets, with_camera_gates

    K, c2w, tr, values = _creeping_camera()
    gated = with_camera_gates(presets()["known-cameras"]).post
    assert gated.anchor_max_motion_error == ESTIMATED_CAMERA_GATES["post.anchor_max_motion_error"] > 0
    out, info = anchor_window(values, "disparity", tr, K, torch.from_numpy(c2w), gated, None)
    assert info["anchored"], info.get("why")
    # read over frames 10 (14 pairs), 20 (4) and 23 (1: the window's longest baseline) apart
    assert info["motion"]["ratio"] < 0.1 and info["motion"]["pairs"] == 19
    bad = torch.from_numpy(_drifting(c2w, 0.1))
    out, info = anchor_window(values, "disparity", tr, K, bad, gated, None)
    assert not info["anchored"] and torch.equal(out, values)
    assert info["why"].startswith("the cameras' rotation over 10+ frames differs from PnP's on the predicted depth by")
    most = ESTIMATED_CAMERA_GATES["post.anchor_max_motion_error"]
    assert f"post.anchor_max_motion_error {most:g}" in info["why"] and "\n" not in info["why"]
    assert info["reprojection_px"] < 1.0 and info["motion"]["ratio"] > most
    # the gate off: the same cameras pass every other check and are anchored to
    _, info = anchor_window(values, "disparity", tr, K, bad, dataclasses.replace(gated, anchor_max_motion_error=0.0),
                            None)
    assert info["anchored"] and "motion" not in info, info.get("why")
    # nothing to read the motion from (the posed frames all fewer than 10 apart): left as predicted
    sparse = c2w.copy()
    sparse[6:] = np.nan
    out, info = anchor_window(values, "disparity", tr, K, torch.from_numpy(sparse),
                              dataclasses.replace(gated, anchor_min_registered=0.25), None)
    assert not info["anchored"] and "the cameras' relative motion cannot be checked" in info["why"]
    # a prediction with no positive disparity has no depth to read the motion from: left as predicted, no error
    flat = torch.zeros_like(values)
    out, info = anchor_window(flat, "disparity", tr, K, torch.from_numpy(c2w), gated, None)
    assert not info["anchored"] and "cannot be checked" in info["why"] and torch.equal(out, flat)


# ---------------------------------------------------------------- the size of the translation
def _jumping(c2w, factor, at):
    """``c2w`` whose steps from frame ``at`` on are ``factor`` times as long (an odometry's chunks linked with
    the wrong scale), the rotations untouched."""
    out = c2w.copy()
    out[at:, :3, 3] = out[at - 1, :3, 3] + factor * (out[at:, :3, 3] - out[at - 1, :3, 3])
    return out


def _stepping_camera():
    """A camera moving 2 cm a frame sideways at 2-3 units while it turns 0.3 degrees a frame, 24 frames."""
    return turning_camera(0.3, 0.02, H, W, n=24, seed=3)


def test_the_translation_size_check_reads_steps_that_change_size():
    from depthsync_tasks.geometry.camera_quality import translation_size_check
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import triangulate_tracks

    K, c2w, tr, values = _stepping_camera()
    v = values.numpy().astype(np.float64)

    def spread(cams, vals=v):
        P = invert_pose(cams)
        X, ok = triangulate_tracks(tr.points, tr.visible, K, P, min_parallax_deg=2.0)
        return translation_size_check(vals, tr.points, tr.visible, P, X, ok)

    true = spread(c2w)
    assert true["frames"] == 24 and true["points"] > 500 and true["spread"] < 1.01 and true["range"] < 1.01, true
    # the steps 4 times as long from frame 12 on: the second half's points twice as far, or more
    jump = spread(_jumping(c2w, 4.0, 12))
    assert jump["spread"] > 2.5 and jump["range"] >= jump["spread"], jump
    # neither the cameras' units nor the prediction's affine units matter, only the steps' consistency
    wider = c2w.copy()
    wider[:, :3, 3] *= 3.0
    assert spread(wider)["spread"] == pytest.approx(true["spread"], abs=1e-6)
    assert spread(_jumping(c2w, 4.0, 12), 7.0 * v + 0.5)["spread"] == pytest.approx(jump["spread"], rel=1e-3)
    # depth space: the same reading of depths
    P = invert_pose(c2w)
    X, ok = triangulate_tracks(tr.points, tr.visible, K, P, min_parallax_deg=2.0)
    assert translation_size_check(1.0 / v, tr.points, tr.visible, P, X, ok, space="depth")["spread"] < 1.01
    # too few frames see points: no reading
    few = translation_size_check(v, tr.points, tr.visible, P, X, ok, min_frames=25)
    assert few["frames"] == 24 and np.isnan(few["spread"])
    with pytest.raises(ValueError, match=r"values must be \[T,H,W\] and w2c \[T,4,4\] with one T"):
        translation_size_check(v[:-1], tr.points, tr.visible, P, X, ok)
    with pytest.raises(ValueError, match="space must be 'disparity' or 'depth'"):
        translation_size_check(v, tr.points, tr.visible, P, X, ok, space="metres")


def test_the_anchoring_leaves_a_window_whose_translation_changes_size_as_predicted():
    """The size gate (``post.anchor_max_size_spread``, on for estimated cameras): cameras whose steps are 4 times
    as long from the middle of the window on explain the tracks under the 1-pixel gate, read a right relative
    rotation and turn little enough for the rotation check, and are anchored to without the gate; with it the
    window is left as predicted, and the true cameras are kept."""
    from depthsync_tasks.method.anchoring import anchor_window
    from depthsync_tasks.method.presets import ESTIMATED_CAMERA_GATES, presets, with_camera_gates

    K, c2w, tr, values = _stepping_camera()
    gated = with_camera_gates(presets()["known-cameras"]).post
    widest = ESTIMATED_CAMERA_GATES["post.anchor_max_size_spread"]
    assert gated.anchor_max_size_spread == widest > 0
    out, info = anchor_window(values, "disparity", tr, K, torch.from_numpy(c2w), gated, None)
    assert info["anchored"], info.get("why")
    assert info["size"]["spread"] < 1.01 and info["size"]["frames"] == 24
    bad = torch.from_numpy(_jumping(c2w, 4.0, 12))
    out, info = anchor_window(values, "disparity", tr, K, bad, gated, None)
    assert not info["anchored"] and torch.equal(out, values), info
    assert info["why"].startswith("the triangulated points over the prediction, after the window's one affine map")
    assert f"post.anchor_max_size_spread {widest:g}" in info["why"] and "\n" not in info["why"]
    # every other gate passes
    assert info["reprojection_px"] < gated.anchor_max_reprojection
    assert info["motion"]["ratio"] < gated.anchor_max_motion_error and info["size"]["spread"] > widest
    # the gate off: the same cameras pass every other check and are anchored to
    _, info = anchor_window(values, "disparity", tr, K, bad, dataclasses.replace(gated, anchor_max_size_spread=0.0),
                            None)
    assert info["anchored"] and "size" not in info, info.get("why")


def test_estimated_cameras_get_the_gates_and_the_presets_keep_their_keys():
    from depthsync_tasks.method.presets import ESTIMATED_CAMERA_GATES, get_preset, presets, with_camera_gates

    for name, cfg in presets().items():
        # no preset sets the gates: the keys of every preset are those of before (tests/test_layout.py)
        assert cfg.post.anchor_min_registered == 0 and cfg.post.anchor_max_reprojection == 0, name
        assert cfg.post.anchor_max_motion_error == 0 and cfg.post.anchor_motion_pool == 0, name
        assert cfg.post.anchor_max_size_spread == 0, name
        assert cfg.window_hash() == cfg.override({"post.anchor_min_registered": 0.0}).window_hash()
        assert cfg.window_hash() == cfg.override({"post.anchor_max_motion_error": 0.0}).window_hash()
        assert cfg.window_hash() == cfg.override({"post.anchor_max_size_spread": 0.0,
                                                  "post.anchor_motion_pool": 0}).window_hash()
    g = with_camera_gates(get_preset("known-cameras"))
    assert g.post.anchor_min_registered == ESTIMATED_CAMERA_GATES["post.anchor_min_registered"]
    assert g.post.anchor_max_reprojection == ESTIMATED_CAMERA_GATES["post.anchor_max_reprojection"]
    assert g.post.anchor_max_size_spread == ESTIMATED_CAMERA_GATES["post.anchor_max_size_spread"]
    assert g.post.anchor_motion_pool == ESTIMATED_CAMERA_GATES["post.anchor_motion_pool"]
    assert g.window_hash() != get_preset("known-cameras").window_hash()
    # a gate the user set is kept
    mine = with_camera_gates(get_preset("known-cameras").override({"post.anchor_max_reprojection": 3.0}))
    assert mine.post.anchor_max_reprojection == 3.0 and mine.post.anchor_min_registered == 0.5


# ---------------------------------------------------------------- the cameras against the truth
def test_camera_accuracy_is_free_of_the_similarity_and_reads_registered_frames_only():
    from scipy.spatial.transform import Rotation

    from depthsync_tasks.evaluation.camera_accuracy import camera_accuracy

    _, c2w, _, _ = _moving_camera(n=20)
    exact = camera_accuracy(c2w, np.ones(20, bool), c2w)
    assert exact["ate"] < 1e-9 and exact["rpe_trans"] < 1e-9 and exact["registered"] == 20
    assert exact["gt_step"] == pytest.approx(0.05) and exact["gt_path"] == pytest.approx(0.95)
    # the same cameras in another world frame and scale (an SfM's): the same figures
    S = np.eye(4)
    S[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    S[:3, 3] = [1.0, 2.0, -3.0]
    other = np.einsum("ij,tjk->tik", S, c2w)
    other[:, :3, 3] *= 0.1
    moved = camera_accuracy(other, np.ones(20, bool), c2w)
    assert moved["ate"] < 1e-9 and moved["rpe_trans"] < 1e-9 and moved["scale"] == pytest.approx(10.0)
    # unregistered frames (NaN rows) are not compared
    reg = np.ones(20, bool)
    reg[5:9] = False
    other[~reg] = np.nan
    part = camera_accuracy(other, reg, c2w)
    assert part["compared"] == 16 and part["ate"] < 1e-9
    # noisy cameras: an ATE of the noise's order
    noisy = camera_accuracy(_jittered(c2w, 0.01), np.ones(20, bool), c2w)
    assert 0.003 < noisy["ate"] < 0.03
    few = camera_accuracy(c2w, np.arange(20) < 2, c2w)
    assert few["ate"] is None and few["why"].startswith("2 registered frames")


# ---------------------------------------------------------------- the tracks estimator
def _room(T=40):
    from test_cameras_estimators import _textured_room

    return _textured_room(T=T, H=96, W=128)


def test_the_tracks_estimator_poses_a_walking_camera():
    from depthsync_tasks.evaluation.camera_accuracy import camera_accuracy

    from depthsync_plugins.builtin.cameras_tracks import TrackCameras

    frames, truth, K = _room()
    cams = TrackCameras(window=16, overlap=6).estimate(frames, K)
    assert cams.registered.sum() >= 30, cams.info
    assert len(cams.info["chunks"]) > 3 and cams.info["intrinsics"] == "input"
    np.testing.assert_array_equal(cams.intrinsics, K)
    acc = camera_accuracy(cams.poses, cams.registered, truth)
    # chained over the chunks in one scale: the error is a small part of the path
    assert acc["ate"] < 0.05 * acc["gt_path"], acc
    assert np.isnan(cams.poses[~cams.registered]).all()


def test_the_tracks_estimator_on_a_camera_that_only_turns_registers_nothing():
    import cv2

    from depthsync_plugins.builtin.cameras_tracks import TrackCameras

    frames, _, K = _room(T=2)
    # the first frame seen by a camera that turns about its centre (0.5 degrees a frame, the image warped by
    # the rotation's homography K R K^-1): no translation parallax, no essential matrix
    turning = []
    for t in range(24):
        R = cv2.Rodrigues(np.array([0.0, np.radians(0.5 * t), 0.0]))[0]
        turning.append(cv2.warpPerspective(frames[0], K @ R @ np.linalg.inv(K), (128, 96),
                                           borderMode=cv2.BORDER_REFLECT))
    turning = np.stack(turning)
    cams = TrackCameras(window=12, overlap=4).estimate(turning, K)
    assert cams.registered.sum() == 0 and cams.info["why"]
    with pytest.raises(ValueError, match="tracks: overlap \\(30\\) must be smaller than window \\(20\\)"):
        TrackCameras(window=20)
    with pytest.raises(ValueError, match="tracks: tracker must be 'dis' or 'lk'"):
        TrackCameras(tracker="sift")


def test_the_tracks_estimator_is_a_builtin_plugin():
    from depthsync_flows import components
    from depthsync_flows.components import ComponentSpec

    est = components.load(ComponentSpec.from_dict({"kind": "cameras", "name": "tracks", "options": {"window": 40}}))
    assert est.name == "tracks" and est.window == 40 and est.overlap == 30


# ---------------------------------------------------------------- through the flow
def test_eval_reports_the_estimated_cameras_against_the_truth(scene_folder, tmp_path, capsys):
    """``--cameras file`` of the input's own poses: the gates are on (each window's record has the tracks'
    reprojection error) and pass, the evaluation compares the cameras with the ground truth (ATE 0), and
    ``depthsync eval`` shows them; ``--cameras tracks`` runs the odometry as an estimator."""
    from depthsync_flows.cli import main
    from depthsync_flows.video import run_video
    from depthsync_storage import DepthStore

    from conftest import SMALL, small_settings

    store = tmp_path / "store.zarr"
    cams = {"kind": "cameras", "name": "file", "options": {"path": str(scene_folder / "poses.txt")}}
    r = run_video(str(scene_folder), small_settings(store, preset="known-cameras", cameras=cams).to_dict(), plain=True)
    m = r["metrics"]
    assert m["cameras.registered"] == SMALL["frames"] and m["cameras.ate"] < 1e-6 and m["cameras.rpe_trans"] < 1e-6
    # the input's own poses: no camera figures, the keys of before
    plain = run_video(str(scene_folder), small_settings(store, preset="known-cameras").to_dict(), plain=True)
    assert not any(k.startswith("cameras.") for k in plain["metrics"])
    v = DepthStore.open(store).video(r["video"])
    for i in range(r["windows"]):
        a = v.record(f"windows/{r['internals']['windows_set']}/w{i:03d}")["info"]["post"]["anchor"]
        b = v.record(f"windows/{plain['internals']['windows_set']}/w{i:03d}")["info"]["post"]["anchor"]
        # the gates pass the true cameras: each window anchored or not as under the input's poses (one whose
        # few tracks reproject badly, from too little texture, may be refused by the gate before the count)
        assert "reprojection_px" in a and "reprojection_px" not in b
        assert a["anchored"] == b["anchored"], (a, b)
        assert not a["anchored"] or a["reprojection_px"] < 1.0
    np.testing.assert_array_equal(v.read(f"{r['stitched']}/depth"), v.read(f"{plain['stitched']}/depth"))
    assert main(["eval", str(store)]) == 0
    out = capsys.readouterr().out
    assert "cam-ATE" in out and "cam-reg" in out
    header = next(line for line in out.splitlines() if "cam-ATE" in line).split()
    rows = [line.split() for line in out.splitlines() if "known-cameras" in line]
    assert len(rows) == 2
    with_cams = [row for row in rows if len(row) == len(header)]
    assert len(with_cams) == 1 and with_cams[0][header.index("cam-reg")] == str(SMALL["frames"])
    tracks = {"kind": "cameras", "name": "tracks", "options": {"window": 12, "overlap": 4}}
    t = run_video(str(scene_folder), small_settings(store, preset="known-cameras", cameras=tracks).to_dict(),
                  plain=True)
    assert t["status"] == "completed" and t["cameras"]["estimator"] == "tracks"
    assert t["metrics"]["cameras.registered"] == t["cameras"]["registered"]
