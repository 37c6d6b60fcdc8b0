"""Exports read by the library a user opens them with (issue #39): OpenEXR and OpenCV for exr,
evo for the TUM trajectory against the input's ground truth, pycolmap for the COLMAP model, plyfile
for the clouds, PyAV (and the atom order) for the mp4; the input's own timestamps kept from the
reader through the store to every time axis; file modes from the umask; pose files a little off
orthonormal; the latest result of a preset by name."""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_exports_streaming import VIDEO, make_store

from depthsync_flows import export as E
from depthsync_flows.export_request import ExportError

TUM = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr1_rpy"
SEVEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes_redkitchen"
TIMES = 1305031229.5 + np.cumsum(np.r_[0.0, np.full(11, 0.03), 0.05, np.full(3, 0.03)])  # uneven, as a camera's


def _far_pixels(disp, poses):
    """Near-zero disparity (sky, far walls) in a corner of every frame: clamped by the conversion."""
    disp[:, -4:, -5:] = 1e-5


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("readers")
    d = make_store(root, len(TIMES), hw=(24, 32), times=TIMES, edit=_far_pixels)
    rec = E.export(d["store"], ["exr", "mp4", "npz", "ply", "cameras"], str(root / "out"),
                   output_resolution="processing", ply_every=4)[0]
    return {**d, "rec": rec, "out": root / "out"}


# ---------------------------------------------------------------------- exr
def test_exr_holds_the_depth_in_y_for_image_readers_and_in_z_for_compositing(exported):
    import OpenEXR

    path = os.path.join(exported["rec"]["files"]["exr"], "000004.exr")
    want = np.load(exported["rec"]["files"]["npz"])["depth"][4]
    with OpenEXR.File(path) as f:
        ch = f.channels()
        assert sorted(ch) == ["Y", "Z"]
        for c in ("Y", "Z"):
            assert ch[c].pixels.dtype == np.float32
            np.testing.assert_array_equal(ch[c].pixels, want)


def test_exr_reads_as_the_depth_in_opencv_and_imageio(exported):
    """OpenCV as a user calls it (its EXR codec is off unless the variable is set before the first
    read), and imageio through its opencv plugin; a file with the depth only in Z reads as zeros."""
    path = os.path.join(exported["rec"]["files"]["exr"], "000004.exr")
    want = np.load(exported["rec"]["files"]["npz"])["depth"][4]
    code = ("import sys, cv2, numpy as np\n"
            "if 'OpenEXR:                     NO' in cv2.getBuildInformation(): sys.exit(3)\n"
            "a = cv2.imread(sys.argv[1], cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)\n"
            "import imageio.v3 as iio\n"
            "b = iio.imread(sys.argv[1], plugin='opencv', flags=cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)\n"
            "np.save(sys.argv[2], np.stack([a, b]))\n")
    out = Path(exported["out"]) / "cv.npy"
    r = subprocess.run([sys.executable, "-c", code, path, str(out)], capture_output=True, text=True,
                       env={**os.environ, "OPENCV_IO_ENABLE_OPENEXR": "1"})
    if r.returncode == 3:
        pytest.skip("this OpenCV build has no EXR codec (opencv-python-headless 5.x wheels); OpenEXR read it")
    assert r.returncode == 0, r.stderr
    a, b = np.load(out)
    assert a.dtype == np.float32 and a.shape == want.shape
    np.testing.assert_array_equal(a, want)  # not the zeros a Z-only file reads as
    np.testing.assert_array_equal(b, want)


# ---------------------------------------------------------------------- time axes
def test_every_time_axis_holds_the_inputs_timestamps_and_their_mean_rate(exported):
    import av

    rate = (len(TIMES) - 1) / (TIMES[-1] - TIMES[0])
    z = np.load(exported["rec"]["files"]["npz"])
    np.testing.assert_array_equal(z["timestamps"], TIMES)
    assert float(z["fps"]) == pytest.approx(rate)
    cams = Path(exported["rec"]["files"]["cameras"])
    doc = json.loads((cams / "cameras.json").read_text())
    assert [f["time"] for f in doc["frames"]] == TIMES.tolist() and doc["fps"] == pytest.approx(rate)
    rows = np.loadtxt(cams / "trajectory_tum.txt")
    np.testing.assert_allclose(rows[:, 0], TIMES, atol=1e-6, rtol=0)
    with av.open(exported["rec"]["files"]["mp4"]) as c:
        s = c.streams.video[0]
        assert float(s.average_rate) == pytest.approx(rate, rel=2e-3)
        assert sum(1 for _ in c.decode(s)) == len(TIMES)


def test_a_store_without_timestamps_exports_index_over_fps(tmp_path):
    d = make_store(tmp_path, 6)
    rec = E.export(d["store"], ["npz", "cameras"], str(tmp_path / "out"), output_resolution="processing")[0]
    z = np.load(rec["files"]["npz"])
    np.testing.assert_allclose(z["timestamps"], np.arange(6) / 24.0)
    assert "frame index / fps" in json.loads(str(z["meta"]))["timestamps"]


def test_video_and_generic_inputs_bring_their_timestamps(tmp_path):
    from depthsync_tasks.inputs import InputError, open_input
    from depthsync_tasks.inputs.synthetic import render_scene
    from depthsync_tasks.outputs.visualize import write_video

    frames = np.zeros((7, 16, 16, 3), np.uint8)
    frames[:, :, :, 0] = np.arange(7)[:, None, None] * 30
    write_video(frames, tmp_path / "v.mp4", fps=24.0)
    for lazy in (False, True):
        vi = open_input(tmp_path / "v.mp4", lazy=lazy, stride=2)
        np.testing.assert_allclose(vi.timestamps, np.arange(0, 7, 2) / 24.0, atol=1e-6)
    folder = tmp_path / "g"
    render_scene(seed=3, num_frames=5, height=16, width=16).write_folder(folder)
    (folder / "timestamps.txt").write_text("# seconds\n" + "".join(f"{t}\n" for t in TIMES[:5]))
    np.testing.assert_array_equal(open_input(folder, stride=2).timestamps, TIMES[:5:2])
    (folder / "timestamps.txt").write_text("1.0\n0.5\n2\n3\n4\n")
    with pytest.raises(InputError, match="timestamps.txt.*increasing"):
        open_input(folder)


@pytest.mark.skipif(not TUM.is_dir(), reason="needs the shared TUM fr1_rpy sample")
def test_tum_trajectory_matches_the_inputs_ground_truth_in_evo(tmp_path):
    """A TUM run's camera export, read by evo against the sequence's groundtruth.txt (as ``evo_ape tum
    groundtruth.txt trajectory_tum.txt -as``): every frame finds its ground-truth sample."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    from depthsync_flows import tasks
    from depthsync_storage import DepthStore
    from depthsync_tasks.inputs.folders import _read_tum_list
    from conftest import small_settings

    T = 16
    store = tmp_path / "tum.zarr"
    s = small_settings(store, resolution=[96, 128], max_frames=T)
    vid = DepthStore.open(store).claim_video("tum_fr1_rpy", str(TUM))
    ref = tasks.decode_frames.fn(s.to_dict(), str(TUM), vid)
    v = DepthStore.open(store).video(vid)
    times = _read_tum_list(TUM / "rgb.txt")[0][:T]
    np.testing.assert_array_equal(v.read(f"{ref['path']}/timestamps"), times)
    assert v.read_attrs(f"{ref['path']}/gt/depth")["invalid"].startswith("0")
    gt = v.read(f"{ref['path']}/gt/depth")
    disp = np.where(gt > 0, 1.0 / np.maximum(gt, 1e-3), 0.0).astype(np.float32)  # a stand-in for the model's
    v.write_group("stitched/" + "k" * 16, {"disparity": disp, "depth": 1.0 / np.maximum(disp, 0.01)},
                  cache_key="k" * 16, attrs={"decode": ref["path"], "space": "disparity",
                                             "conversion": {"shift": 0.0, "min_disparity": 0.01},
                                             "config_json": json.dumps({"preset": "baseline"})},
                  requires={f"{ref['path']}/frames": ref["key"]})
    rec = E.export(str(store), ["cameras"], str(tmp_path / "out"), output_resolution="processing")[0]
    traj = Path(rec["files"]["cameras"]) / "trajectory_tum.txt"
    gt_traj = file_interface.read_tum_trajectory_file(str(TUM / "groundtruth.txt"))
    est = file_interface.read_tum_trajectory_file(str(traj))
    gt_traj, est = sync.associate_trajectories(gt_traj, est, max_diff=0.01)
    assert est.num_poses == T
    est.align(gt_traj, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt_traj, est))
    assert ape.get_statistic(metrics.StatisticsType.rmse) < 0.05  # metres, 16 frames of fr1_rpy


# ---------------------------------------------------------------------- COLMAP
def test_colmap_model_reads_in_pycolmap_and_projects_the_depth_where_it_was(exported):
    import cv2
    import pycolmap

    colmap = Path(exported["rec"]["files"]["cameras"]) / "colmap"
    rec = pycolmap.Reconstruction(str(colmap))
    assert len(rec.images) == len(TIMES) and len(rec.cameras) == 1
    K = exported["K"]
    depth = np.load(exported["rec"]["files"]["npz"])["depth"]
    poses = np.array([f["camera_to_world"] for f in json.loads(
        (colmap.parent / "cameras.json").read_text())["frames"]])
    H, W = depth.shape[1:]
    for image in rec.images.values():
        i = int(image.name.split(".")[0])
        rgb = cv2.imread(str(colmap / "images" / image.name), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(rgb, exported["rgb"][i])  # the frame it names, at the export's size
        v, u = np.mgrid[0:H:5, 0:W:5].reshape(2, -1).astype(np.float64)
        z = depth[i][v.astype(int), u.astype(int)].astype(np.float64)
        ok = z < 50
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)[ok]
        world = cam @ poses[i][:3, :3].T + poses[i][:3, 3]
        camera = rec.cameras[image.camera_id]
        px = np.array([camera.img_from_cam(image.cam_from_world() * p) for p in world])
        # COLMAP's pixel centres are at +0.5 of OpenCV's
        np.testing.assert_allclose(px, np.stack([u[ok] + 0.5, v[ok] + 0.5], -1), atol=1e-3)


# ---------------------------------------------------------------------- ply, mp4
def test_clouds_leave_the_clamped_pixels_out_and_say_which_axes(exported):
    from plyfile import PlyData

    folder = Path(exported["rec"]["files"]["ply"])
    depth = np.load(exported["rec"]["files"]["npz"])["depth"]
    far = depth[0, -1, -1]
    frame = PlyData.read(str(folder / "000003.ply"))
    assert frame["vertex"].count == depth[3].size - 4 * 5  # the clamped corner left out
    assert float(np.max(frame["vertex"]["z"])) < 0.5 * far
    assert any("camera axes" in c for c in frame.comments)
    fused = PlyData.read(str(folder / "fused.ply"))
    text = " ".join(fused.comments)
    assert "world axes" in text and "camera axes" not in text and "depth clamp" in text
    assert float(np.max(np.abs(fused["vertex"]["z"]))) < 0.5 * far


def test_mp4_starts_fast_and_its_colours_ignore_the_clamp(exported):
    import av

    path = exported["rec"]["files"]["mp4"]
    data = Path(path).read_bytes()
    atoms, i = [], 0
    while i + 8 <= len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        atoms.append(data[i + 4:i + 8].decode("latin-1"))
        i += n if n >= 8 else len(data)
    assert atoms.index("moov") < atoms.index("mdat"), atoms
    with av.open(path) as c:
        assert c.streams.video[0].frames == len(TIMES)
    side = json.loads(Path(path + ".json").read_text())
    depth = np.load(exported["rec"]["files"]["npz"])["depth"]
    assert side["vmax"] < 0.5 * depth[0, -1, -1]
    kept = depth[depth < 0.5 * depth[0, -1, -1]]  # every pixel but the clamped corners
    assert kept.size == depth.size - len(TIMES) * 4 * 5
    assert (side["vmin"], side["vmax"]) == pytest.approx(tuple(np.percentile(kept, [2, 98])), rel=1e-6)


# ---------------------------------------------------------------------- modes
@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_exported_files_get_the_modes_of_the_umask(tmp_path, mask):
    d = make_store(tmp_path, 5)
    old = os.umask(mask)
    try:
        rec = E.export(d["store"], ["npz", "png16", "cameras"], str(tmp_path / "out"),
                       output_resolution="processing", align_to_gt=True)[0]
    finally:
        os.umask(old)
    for p in [Path(rec["files"]["npz"]), *Path(rec["files"]["png16"]).rglob("*"), Path(rec["files"]["png16"]),
              *Path(rec["files"]["cameras"]).rglob("*"), Path(rec["files"]["cameras"])]:
        want = (0o777 if p.is_dir() else 0o666) & ~mask
        assert stat.S_IMODE(p.stat().st_mode) == want, (p, oct(p.stat().st_mode))


# ---------------------------------------------------------------------- poses a little off
def _off_orthonormal(disp, poses):
    rng = np.random.default_rng(5)
    poses[:, :3, :3] += rng.uniform(-1.3e-4, 1.3e-4, (len(poses), 3, 3))  # as 7-Scenes' files are


def test_rotations_a_little_off_are_made_rotations_and_said_once(tmp_path, caplog):
    d = make_store(tmp_path, 6, edit=_off_orthonormal)
    with caplog.at_level("WARNING"):
        rec = E.export(d["store"], ["cameras", "ply"], str(tmp_path / "out"), output_resolution="processing",
                       align_to_gt=True)[0]
    said = [r.getMessage() for r in caplog.records if "off orthonormal" in r.getMessage()]
    assert len(said) == 1 and "re-orthonormalised" in said[0]
    P = np.array([f["camera_to_world"] for f in json.loads(
        (Path(rec["files"]["cameras"]) / "cameras.json").read_text())["frames"]])
    R = P[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(R, d["poses"][:, :3, :3], atol=3e-4)
    np.testing.assert_allclose(P[:, :3, 3], d["poses"][:, :3, 3])


def test_a_pose_that_is_no_rotation_is_refused_before_any_work(tmp_path, capsys):
    from depthsync_flows.cli import main

    def bad(disp, poses):
        poses[3, :3, :3] *= 1.5

    d = make_store(tmp_path, 6, edit=bad)
    out = tmp_path / "out"
    with pytest.raises(ExportError, match="pose of frame 3 .*not a rotation"):
        E.export(d["store"], ["npz", "cameras"], str(out), output_resolution="processing", align_to_gt=True)
    assert not out.exists()
    assert main(["export", d["store"], "--format", "cameras", "--align-to-gt", "--output-resolution", "processing",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "frame 3" in err[0] and d["src"] in err[0]


@pytest.mark.skipif(not SEVEN.is_dir(), reason="needs the shared 7-Scenes RedKitchen sample")
def test_seven_scenes_pose_files_pass_as_rotations():
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.outputs.cameras import check_poses, nearest_rotations

    P = open_input(SEVEN, max_frames=40).gt_poses
    fixed, dev = nearest_rotations(P)
    assert 1e-5 < dev < 1e-3  # the files' own rounding
    R = check_poses(P)[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


# ---------------------------------------------------------------------- by preset
def test_export_by_video_name_and_preset(tmp_path, capsys):
    from depthsync_flows import api
    from depthsync_flows.cli import main

    d = make_store(tmp_path, 5)
    out = tmp_path / "out"
    assert main(["export", d["store"], "--video", VIDEO, "--preset", "baseline", "--format", "npz",
                 "--output-resolution", "processing", "--out", str(out)]) == 0
    assert (out / f"{VIDEO}_depth.npz").is_file()
    capsys.readouterr()
    assert main(["export", d["store"], "--video", VIDEO, "--preset", "paper", "--format", "npz",
                 "--output-resolution", "processing", "--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "preset 'paper'" in err[0]
    with pytest.raises(api.RunError, match="of preset 'paper'"):
        api.open_result(d["store"], VIDEO, preset="paper")
