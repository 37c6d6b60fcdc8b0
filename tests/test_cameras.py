"""Camera paths as files (``depthsync_tasks.outputs.cameras``): quaternions against the rotation they
come from, and the COLMAP and TUM files read back into the poses written."""
from __future__ import annotations

import json

import numpy as np
import pytest
from depthsync_tasks.outputs.cameras import (check_poses, quaternion_from_rotation, rotation_from_quaternion,
                                             write_cameras)


def _rotations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    R = rotation_from_quaternion(q)
    # the awkward ones: identity, half turns about each axis (w = 0), a quarter turn
    special = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]),
               np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])]
    return np.concatenate([R, np.stack(special)])


def test_quaternions_round_trip_and_are_unit_with_w_nonnegative():
    R = _rotations(200)
    q = quaternion_from_rotation(R)
    assert q.shape == (len(R), 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(rotation_from_quaternion(q), R, atol=1e-10)
    # a quarter turn about z: w = cos 45 deg, z = sin 45 deg
    np.testing.assert_allclose(q[-1], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)


def _poses(n: int) -> np.ndarray:
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = _rotations(n - 5, seed=1)
    P[:, :3, 3] = np.random.default_rng(2).normal(size=(n, 3))
    return P


def test_colmap_and_tum_files_read_back_into_the_poses(tmp_path):
    P = _poses(12)
    K = np.array([[50.0, 0, 31.5], [0, 52, 23.5], [0, 0, 1]])
    write_cameras(tmp_path, P, K, (48, 64), 25.0, {"poses": "test"})
    doc = json.loads((tmp_path / "cameras.json").read_text())
    assert (doc["width"], doc["height"], doc["fps"]) == (64, 48, 25.0)
    np.testing.assert_allclose([f["camera_to_world"] for f in doc["frames"]], P, atol=1e-12)
    assert doc["frames"][3]["time"] == pytest.approx(3 / 25)
    cam = (tmp_path / "colmap" / "cameras.txt").read_text().splitlines()[-1].split()
    # COLMAP's principal point: OpenCV's (pixel centres at integers) + 0.5
    assert cam[:4] == ["1", "PINHOLE", "64", "48"] and [float(x) for x in cam[4:]] == [50, 52, 32.0, 24.0]
    lines = [ln for ln in (tmp_path / "colmap" / "images.txt").read_text().splitlines()
             if ln and not ln.startswith("#")]
    assert len(lines) == 12
    for i, ln in enumerate(lines):
        f = ln.split()
        assert int(f[0]) == i + 1 and f[8] == "1" and f[9] == f"{i:06d}.png"
        w2c = np.eye(4)
        w2c[:3, :3] = rotation_from_quaternion(np.array([float(x) for x in f[1:5]]))
        w2c[:3, 3] = [float(x) for x in f[5:8]]
        np.testing.assert_allclose(np.linalg.inv(w2c), P[i], atol=1e-7)
    rows = np.loadtxt(tmp_path / "trajectory_tum.txt")
    np.testing.assert_allclose(rows[:, 0], np.arange(12) / 25.0)
    np.testing.assert_allclose(rows[:, 1:4], P[:, :3, 3], atol=1e-8)
    q = rows[:, [7, 4, 5, 6]]  # tx ty tz qx qy qz qw -> (w, x, y, z)
    np.testing.assert_allclose(rotation_from_quaternion(q), P[:, :3, :3], atol=1e-7)
    assert (tmp_path / "colmap" / "points3D.txt").exists()


def test_bad_poses_are_refused_with_what_is_wrong():
    with pytest.raises(ValueError, match=r"must be \[T,4,4\]"):
        check_poses(np.eye(4))
    P = _poses(6)
    P[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match="1 of 6 are not finite"):
        check_poses(P)
    P = _poses(6)
    P[4, :3, :3] *= 2.0
    with pytest.raises(ValueError, match="frame 4 is not a rotation"):
        check_poses(P)
    P = _poses(6)
    P[2, :3, :3] = P[2, :3, :3] @ np.diag([1.0, 1.0, -1.0])  # a reflection: orthonormal, det -1
    with pytest.raises(ValueError, match="frame 2 is not a rotation"):
        check_poses(P)


def test_rotations_a_little_off_orthonormal_become_the_nearest_rotation():
    from depthsync_tasks.outputs.cameras import nearest_rotations

    P = _poses(8)
    noisy = P.copy()
    noisy[:, :3, :3] += np.random.default_rng(3).uniform(-1.4e-4, 1.4e-4, (8, 3, 3))  # 7-Scenes' files
    fixed, dev = nearest_rotations(noisy)
    R = noisy[:, :3, :3]
    assert dev == pytest.approx(np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max())
    assert 1e-4 < dev < 1e-3
    Rf = fixed[:, :3, :3]
    np.testing.assert_allclose(Rf @ np.swapaxes(Rf, 1, 2), np.broadcast_to(np.eye(3), Rf.shape), atol=1e-12)
    assert (np.linalg.det(Rf) > 0).all()
    np.testing.assert_allclose(Rf, P[:, :3, :3], atol=4e-4)  # the rotation the file meant, to its digits
    np.testing.assert_array_equal(fixed[:, :3, 3], noisy[:, :3, 3])
    np.testing.assert_array_equal(check_poses(P), P)  # true rotations pass unchanged
