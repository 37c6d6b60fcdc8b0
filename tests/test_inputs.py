"""Tests of video and dataset reading: real TUM / 7-Scenes folders, round trips, bad input."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from depthsync_tasks.inputs import InputError, VideoInput, open_input
from depthsync_tasks.inputs.synthetic import render_scene

torch.set_num_threads(1)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TUM = DATA / "tum_fr1_rpy"
SEVEN = DATA / "7scenes_redkitchen"
needs_tum = pytest.mark.skipif(not (TUM / "rgb.txt").is_file(), reason=f"TUM fr1_rpy not found at {TUM}")
needs_seven = pytest.mark.skipif(not SEVEN.is_dir(), reason=f"7-Scenes RedKitchen not found at {SEVEN}")


@pytest.fixture(scope="module")
def scene():
    return render_scene(21, num_frames=8, height=48, width=64)


def reprojection_error(depth_i, depth_j, pose_i, pose_j, K):
    """Median relative depth error of frame i's depth projected into frame j."""
    H, W = depth_i.shape
    ys, xs = np.mgrid[0:H:2, 0:W:2]
    d = depth_i[ys, xs].astype(np.float64)
    ok = d > 0
    xs, ys, d = xs[ok], ys[ok], d[ok]
    X = np.stack([(xs - K[0, 2]) / K[0, 0] * d, (ys - K[1, 2]) / K[1, 1] * d, d], -1)
    Xj = (X @ pose_i[:3, :3].T + pose_i[:3, 3] - pose_j[:3, 3]) @ pose_j[:3, :3]
    z = Xj[:, 2]
    u = np.round(K[0, 0] * Xj[:, 0] / z + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * Xj[:, 1] / z + K[1, 2]).astype(int)
    ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    dj = depth_j[v[ok], u[ok]]
    good = dj > 0
    return float(np.median(np.abs(dj[good] - z[ok][good]) / z[ok][good]))


def _quat_xyzw(R):
    rvec, _ = cv2.Rodrigues(R)
    theta = float(np.linalg.norm(rvec))
    axis = rvec.ravel() / theta if theta > 0 else np.zeros(3)
    return np.r_[axis * np.sin(theta / 2), np.cos(theta / 2)]


# ---------------------------------------------------------------------------------------------
# real data
# ---------------------------------------------------------------------------------------------
@needs_tum
def test_tum_fr1_rpy_counts_units_and_poses():
    vi = open_input(TUM, stride=3, max_frames=8)
    assert isinstance(vi, VideoInput) and vi.kind == "tum"
    assert vi.frames.shape == (8, 480, 640, 3) and vi.frames.dtype == np.uint8
    assert vi.gt_depth.shape == (8, 480, 640) and vi.gt_depth.dtype == np.float32
    valid = vi.gt_depth[vi.gt_depth > 0]
    assert 0.5 < np.median(valid) < 4.0  # metres (value / 5000), indoor desk scene
    assert valid.max() < 12.0
    np.testing.assert_allclose(vi.intrinsics[[0, 1, 0, 1], [0, 1, 2, 2]], [517.3, 516.5, 318.6, 255.3])
    assert vi.gt_poses.shape == (8, 4, 4)
    R = vi.gt_poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    assert np.all(np.diff(vi.timestamps) > 0)
    assert 9.0 < vi.fps < 11.0  # 30 Hz / stride 3
    full = open_input(TUM, stride=60)
    assert full.num_frames == 5  # 300 frames listed
    # the poses are camera-to-world: projecting depth with them beats identity poses clearly
    with_pose = reprojection_error(vi.gt_depth[0], vi.gt_depth[2], vi.gt_poses[0], vi.gt_poses[2], vi.intrinsics)
    ident = reprojection_error(vi.gt_depth[0], vi.gt_depth[2], np.eye(4), np.eye(4), vi.intrinsics)
    assert with_pose < 0.03 and ident > 5 * with_pose


@needs_seven
def test_7scenes_counts_units_and_reprojection():
    vi = open_input(SEVEN, stride=20, max_frames=3)
    assert vi.kind == "7scenes"
    assert vi.frames.shape == (3, 480, 640, 3)
    assert vi.gt_depth.shape == (3, 480, 640)
    np.testing.assert_allclose(vi.intrinsics[[0, 1, 0, 1], [0, 1, 2, 2]], [585, 585, 320, 240])
    valid = vi.gt_depth[vi.gt_depth > 0]
    assert valid.max() < 10.0  # 65535 (invalid) became 0, millimetres became metres
    assert 0.5 < np.median(valid) < 4.0
    assert vi.gt_poses.shape == (3, 4, 4)
    # frames 0 and 40: small median relative error with the poses (data README: 0.3-2 %)
    err = reprojection_error(vi.gt_depth[0], vi.gt_depth[2], vi.gt_poses[0], vi.gt_poses[2], vi.intrinsics)
    ident = reprojection_error(vi.gt_depth[0], vi.gt_depth[2], np.eye(4), np.eye(4), vi.intrinsics)
    assert err < 0.02 and ident > 5 * err
    assert open_input(SEVEN, stride=100).num_frames == 6  # 600 frames


@needs_seven
def test_resolution_scales_frames_depth_and_intrinsics():
    vi = open_input(SEVEN, resolution=160, max_frames=2)
    assert vi.frames.shape == (2, 120, 160, 3) and vi.gt_depth.shape == (2, 120, 160)
    np.testing.assert_allclose(vi.intrinsics[0, 0], 585 / 4)
    np.testing.assert_allclose(vi.intrinsics[0, 2], (320 + 0.5) / 4 - 0.5)
    # nearest-neighbour depth: every value exists in the full-resolution map
    full = open_input(SEVEN, max_frames=1)
    assert np.isin(vi.gt_depth[0], full.gt_depth[0]).all()
    vi2 = open_input(SEVEN, resolution=(96, 128), max_frames=1)
    assert vi2.frames.shape == (1, 96, 128, 3)


# ---------------------------------------------------------------------------------------------
# round trips of our own writers
# ---------------------------------------------------------------------------------------------
def test_generic_folder_round_trip(tmp_path, scene):
    folder = scene.write_folder(tmp_path / "gen")
    vi = open_input(folder)
    assert vi.kind == "generic" and vi.num_frames == 8
    np.testing.assert_array_equal(vi.frames, scene.rgb)
    np.testing.assert_allclose(vi.gt_depth, scene.depth, atol=5.1e-4)
    np.testing.assert_allclose(vi.gt_poses, scene.poses, atol=1e-8)
    np.testing.assert_allclose(vi.intrinsics, scene.intrinsics, atol=1e-8)
    assert vi.fps == scene.fps
    sub = open_input(folder, stride=3, max_frames=2)
    np.testing.assert_array_equal(sub.frames, scene.rgb[[0, 3]])
    np.testing.assert_allclose(sub.gt_poses, scene.poses[[0, 3]], atol=1e-8)
    assert sub.fps == scene.fps / 3
    assert torch.equal(sub.rgb_float(), scene.rgb_float()[[0, 3]])


def test_generic_folder_depth_scale_and_color_dir(tmp_path, scene):
    folder = scene.write_folder(tmp_path / "gen")
    (folder / "rgb").rename(folder / "color")
    (folder / "meta.json").write_text(json.dumps({"depth_scale": 500.0}))
    vi = open_input(folder)
    np.testing.assert_allclose(vi.gt_depth, 2 * scene.depth, atol=2e-3)


def test_mp4_round_trip(tmp_path, scene):
    path = scene.write_video(tmp_path / "v.mp4", fps=12)
    vi = open_input(path)
    assert vi.kind == "video" and vi.frames.shape == scene.rgb.shape
    assert np.abs(vi.frames.astype(int) - scene.rgb).mean() < 6
    assert abs(vi.fps - 12) < 1e-6
    assert vi.intrinsics is None and vi.gt_depth is None and vi.gt_poses is None
    assert open_input(path, stride=2, max_frames=3).num_frames == 3
    assert open_input(path, resolution=32).frames.shape == (8, 24, 32, 3)


def _set_display_matrix(path: Path, matrix: list[int]) -> None:
    """Write ``matrix`` (the 3x3 of an mp4 track header: 16.16 fixed point, the last column 2.30) into the
    video track's ``tkhd`` box, as a phone does for a video filmed upright."""
    import struct

    b = bytearray(path.read_bytes())
    i = b.index(b"tkhd")
    assert b[i + 4] == 0, "expected a version-0 track header"
    b[i + 44:i + 80] = struct.pack(">9i", *matrix)
    path.write_bytes(bytes(b))


@pytest.mark.parametrize("matrix, turns", [
    ([0, 0x10000, 0, -0x10000, 0, 0, 0, 0, 0x40000000], -1),  # shown turned 90 degrees clockwise
    ([-0x10000, 0, 0, 0, -0x10000, 0, 0, 0, 0x40000000], 2),
    ([0, -0x10000, 0, 0x10000, 0, 0, 0, 0, 0x40000000], 1),
])
def test_video_with_a_display_rotation_reads_upright(tmp_path, scene, matrix, turns):
    """A video whose container says to show it turned (a phone's portrait video) is read turned, eagerly
    and lazily, as OpenCV's decoder (which applies the rotation itself) shows it."""
    path = scene.write_video(tmp_path / "v.mp4", fps=12)
    stored = open_input(path).frames
    _set_display_matrix(path, matrix)
    vi = open_input(path)
    want = np.rot90(stored, turns, axes=(1, 2))
    assert vi.frames.shape == want.shape and np.array_equal(vi.frames, want)
    assert np.array_equal(np.asarray(open_input(path, lazy=True).frames[0:3]), want[:3])
    cap = cv2.VideoCapture(str(path))
    ok, shown = cap.read()
    cap.release()
    assert ok and np.abs(shown[..., ::-1].astype(int) - vi.frames[0]).mean() < 1
    if turns == -1:  # the stored top row is shown on the right
        assert np.array_equal(vi.frames[0][:, -1], stored[0][0])
    # the turns enter the content hash (every cache key follows it); a video shown as stored has none
    assert vi.settings["upright_turns"] == turns % 4
    assert open_input(path, lazy=True).settings["upright_turns"] == turns % 4
    assert "upright_turns" not in open_input(scene.write_video(tmp_path / "plain.mp4", fps=12)).settings


def test_a_turned_video_decoded_by_opencv_records_the_same_turns(tmp_path, scene, monkeypatch):
    """Where PyAV gives nothing, OpenCV decodes (and turns the frames itself): the frames and the turns that
    enter the content hash are the ones PyAV's path gives."""
    import av

    path = scene.write_video(tmp_path / "v.mp4", fps=12)
    _set_display_matrix(path, [0, 0x10000, 0, -0x10000, 0, 0, 0, 0, 0x40000000])
    by_pyav = open_input(path)

    def no_pyav(*a, **k):
        raise av.error.InvalidDataError(1094995529, "test: PyAV disabled")

    monkeypatch.setattr(av, "open", no_pyav)
    by_cv2 = open_input(path)
    assert by_cv2.settings["upright_turns"] == by_pyav.settings["upright_turns"] == 3
    assert by_cv2.frames.shape == by_pyav.frames.shape and np.abs(by_cv2.frames.astype(int) - by_pyav.frames).mean() < 1


def test_tum_format_round_trip(tmp_path, scene):
    """A TUM folder built from a synthetic scene: depth / 5000, quaternion poses, timestamps."""
    folder = tmp_path / "rgbd_dataset_freiburg1_synthetic"
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    t0 = 1000.0
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for t in range(scene.num_frames):
        ts = t0 + t / 30.0
        cv2.imwrite(str(folder / "rgb" / f"{ts:.6f}.png"), scene.rgb[t][..., ::-1])
        cv2.imwrite(str(folder / "depth" / f"{ts + 0.004:.6f}.png"), np.round(scene.depth[t] * 5000).astype(np.uint16))
        rgb_lines.append(f"{ts:.6f} rgb/{ts:.6f}.png")
        depth_lines.append(f"{ts + 0.004:.6f} depth/{ts + 0.004:.6f}.png")
        q = _quat_xyzw(scene.poses[t, :3, :3])
        gt_lines.append(f"{ts:.6f} " + " ".join(f"{v:.9f}" for v in (*scene.poses[t, :3, 3], *q)))
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    vi = open_input(folder)
    assert vi.kind == "tum" and vi.num_frames == scene.num_frames
    np.testing.assert_array_equal(vi.frames, scene.rgb)
    np.testing.assert_allclose(vi.gt_depth, scene.depth, atol=1.1e-4)
    np.testing.assert_allclose(vi.gt_poses, scene.poses, atol=1e-6)
    np.testing.assert_allclose(vi.intrinsics[0, 0], 517.3)  # freiburg1 from the folder name
    assert abs(vi.fps - 30.0) < 0.1
    (folder / "intrinsics.txt").write_text("100 101 30 20\n")
    vi = open_input(folder)
    np.testing.assert_allclose(vi.intrinsics[[0, 1, 0, 1], [0, 1, 2, 2]], [100, 101, 30, 20])
    other = folder.rename(tmp_path / "some_recording")
    (other / "intrinsics.txt").unlink()
    np.testing.assert_allclose(open_input(other).intrinsics[0, 0], 525.0)  # ROS default


def test_7scenes_format_invalid_depth_is_zero(tmp_path, scene):
    folder = tmp_path / "seq-01"
    folder.mkdir()
    for t in range(3):
        cv2.imwrite(str(folder / f"frame-{t:06d}.color.png"), scene.rgb[t][..., ::-1])
        mm = np.round(scene.depth[t] * 1000).astype(np.uint16)
        mm[0, :5] = 65535
        mm[1, :5] = 0
        cv2.imwrite(str(folder / f"frame-{t:06d}.depth.png"), mm)
        np.savetxt(folder / f"frame-{t:06d}.pose.txt", scene.poses[t])
    vi = open_input(folder)
    assert vi.kind == "7scenes" and vi.num_frames == 3
    assert (vi.gt_depth[:, :2, :5] == 0).all()
    np.testing.assert_allclose(vi.gt_depth[:, 2:], scene.depth[:3, 2:], atol=5.1e-4)
    np.testing.assert_allclose(vi.intrinsics[0, 0], 585.0)
    np.testing.assert_allclose(vi.gt_poses, scene.poses[:3], atol=1e-8)
    (folder / "frame-000002.depth.png").unlink()
    with pytest.raises(InputError, match="2 depth frames for 3 colour frames"):
        open_input(folder)


def test_image_folder(tmp_path, scene):
    for t in range(5):
        cv2.imwrite(str(tmp_path / f"img{t + 8}.jpg"), scene.rgb[t][..., ::-1])  # natural order: img8 < img10
    vi = open_input(tmp_path)
    assert vi.kind == "images" and vi.frames.shape == (5, 48, 64, 3)
    assert np.abs(vi.frames[2].astype(int) - scene.rgb[2]).mean() < 8
    assert vi.intrinsics is None


def test_content_hash(tmp_path, scene):
    folder = scene.write_folder(tmp_path / "gen")
    a = open_input(folder)
    assert a._hash is None  # lazy
    h = a.content_hash()
    assert len(h) == 64 and a.content_hash() == h
    assert open_input(folder).content_hash() == h
    assert open_input(folder, stride=2).content_hash() != h
    assert open_input(folder, resolution=32).content_hash() != h
    depth0 = folder / "depth" / "000000.png"
    d = cv2.imread(str(depth0), cv2.IMREAD_UNCHANGED)
    d[0, 0] += 1
    cv2.imwrite(str(depth0), d)
    assert open_input(folder).content_hash() != h
    v = scene.write_video(tmp_path / "v.mp4")
    hv = open_input(v).content_hash()
    assert hv != h and open_input(v, max_frames=2).content_hash() != hv


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def _raises_with_path(path, match, named=None, **kw):
    """open_input(path) raises InputError matching ``match`` whose message names ``named`` (or path)."""
    with pytest.raises(InputError, match=match) as info:
        open_input(path, **kw)
    assert str(named or path) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_missing_path(tmp_path):
    _raises_with_path(tmp_path / "nope.mp4", "no such file or folder")


def test_corrupt_video(tmp_path):
    p = tmp_path / "broken.mp4"
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    _raises_with_path(p, "corrupt")
    empty = tmp_path / "empty.mkv"
    empty.write_bytes(b"")
    _raises_with_path(empty, "corrupt or empty video")


def test_empty_folder_and_non_video_file(tmp_path):
    (tmp_path / "empty").mkdir()
    _raises_with_path(tmp_path / "empty", "folder with no frames")
    notes = tmp_path / "notes.txt"
    notes.write_text("hello")
    _raises_with_path(notes, "not a video file")
    (tmp_path / "gen" / "rgb").mkdir(parents=True)
    _raises_with_path(tmp_path / "gen" / "rgb", "folder with no frames")
    _raises_with_path(tmp_path / "gen", "no frames")


def test_inconsistent_generic_folder(tmp_path, scene):
    folder = scene.write_folder(tmp_path / "gen")
    (folder / "depth" / "000003.png").unlink()
    _raises_with_path(folder, "7 depth frames for 8 colour frames", named=folder / "depth")
    folder = scene.write_folder(tmp_path / "gen2")
    lines = (folder / "poses.txt").read_text().splitlines()
    (folder / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    _raises_with_path(folder, "7 lines for 8 colour frames", named=folder / "poses.txt")
    (folder / "poses.txt").unlink()
    (folder / "rgb" / "000002.png").write_bytes(b"not a png")
    _raises_with_path(folder, "unreadable image", named=folder / "rgb" / "000002.png")


def test_bad_arguments(tmp_path, scene):
    folder = scene.write_folder(tmp_path / "gen")
    _raises_with_path(folder, "stride", stride=0)
    _raises_with_path(folder, "max_frames", max_frames=0)
    _raises_with_path(folder, "resolution", resolution=(10,))


# ---------------------------------------------------------------------------------------------
# visualisation writers read back through open_input
# ---------------------------------------------------------------------------------------------
def test_write_video_pads_odd_sizes_and_reads_back(tmp_path):
    from depthsync_tasks.outputs.visualize import colorize, side_by_side, write_video

    depth = np.linspace(1.0, 5.0, 3 * 33 * 45, dtype=np.float32).reshape(3, 33, 45)
    col = colorize(depth)
    assert col.shape == (3, 33, 45, 3) and col.dtype == np.uint8
    # invert flips the map: the same as colouring the negated values
    assert np.abs(colorize(depth, invert=True).astype(int) - colorize(-depth)).max() <= 1
    assert not np.array_equal(col[0, 0, 0], col[-1, -1, -1])
    fixed = colorize(depth, vmin=0.0, vmax=10.0)
    assert not np.array_equal(fixed, col)
    nan = depth.copy()
    nan[0, 0, 0] = np.nan
    assert (colorize(nan)[0, 0, 0] == 0).all()
    both = side_by_side(col, torch.rand(3, 3, 33, 45))
    assert both.shape == (3, 33, 45 + 2 + 45, 3)
    path = write_video(both, tmp_path / "vis.mp4", fps=10)
    vi = open_input(path)
    assert vi.frames.shape == (3, 34, 92, 3)  # padded to even
    assert np.abs(vi.frames[:, :33, :45].astype(int) - col).mean() < 8
    with pytest.raises(ValueError, match=r"\[T,H,W\]"):
        colorize(np.zeros((2, 3, 4, 5)))
