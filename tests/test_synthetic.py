"""Tests of the procedural scenes: determinism, exact geometry, moving objects, writers."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from depthsync_tasks.inputs.synthetic import TEXTURE_KINDS, render_scene, true_correspondences

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scene():
    return render_scene(7, num_frames=12, height=64, width=80)


@pytest.fixture(scope="module")
def moving_scene():
    return render_scene(11, num_frames=12, height=64, width=80, moving_objects=2)


def _backproject(depth, K):
    H, W = depth.shape
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([(xs - K[0, 2]) / K[0, 0] * depth, (ys - K[1, 2]) / K[1, 1] * depth, depth], -1)


def test_shapes_dtypes_and_units(scene):
    T, H, W = 12, 64, 80
    assert scene.rgb.shape == (T, H, W, 3) and scene.rgb.dtype == np.uint8
    assert scene.depth.shape == (T, H, W) and scene.depth.dtype == np.float32
    assert scene.normals.shape == (T, 3, H, W) and scene.normals.dtype == np.float32
    assert scene.poses.shape == (T, 4, 4) and scene.poses.dtype == np.float64
    assert scene.intrinsics.shape == (3, 3)
    assert scene.motion_mask.shape == (T, H, W) and not scene.motion_mask.any()
    # metres in a room of a few metres
    assert 0.05 < scene.depth.min() and scene.depth.max() < 12.0
    # rotations are orthonormal with det +1
    R = scene.poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    rgbf = scene.rgb_float()
    assert rgbf.shape == (T, 3, H, W) and rgbf.dtype == torch.float32
    assert 0.0 <= float(rgbf.min()) and float(rgbf.max()) <= 1.0
    # images are textured, not flat
    assert scene.rgb.reshape(T, -1).std(axis=1).min() > 10


def test_deterministic_by_seed():
    a = render_scene(3, num_frames=4, height=32, width=40, moving_objects=1)
    b = render_scene(3, num_frames=4, height=32, width=40, moving_objects=1)
    c = render_scene(4, num_frames=4, height=32, width=40, moving_objects=1)
    for name in ("rgb", "depth", "normals", "poses", "intrinsics", "motion_mask"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.rgb, c.rgb)
    assert not np.allclose(a.poses, c.poses)


def test_normals_unit_and_toward_camera(scene):
    n = scene.normals
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    K = scene.intrinsics
    H, W = scene.depth.shape[1:]
    rays = _backproject(np.ones((H, W)), K).transpose(2, 0, 1)  # [3,H,W]
    assert (np.einsum("tchw,chw->thw", n, rays) < 0).all()


def test_normals_agree_with_depth_on_planes(scene):
    K = scene.intrinsics
    angles = []
    for t in range(0, 12, 3):
        X = _backproject(scene.depth[t].astype(np.float64), K)
        dx = X[1:-1, 2:] - X[1:-1, :-2]
        dy = X[2:, 1:-1] - X[:-2, 1:-1]
        nfd = np.cross(dx, dy)
        nfd /= np.linalg.norm(nfd, axis=-1, keepdims=True)
        n = scene.normals[t].transpose(1, 2, 0).astype(np.float64)
        nc = n[1:-1, 1:-1]
        nfd *= np.sign(np.sum(nfd * nc, -1, keepdims=True))
        # planar neighbourhoods: all four neighbours share the centre's normal
        planar = np.ones(nc.shape[:2], bool)
        for sl in (n[1:-1, 2:], n[1:-1, :-2], n[2:, 1:-1], n[:-2, 1:-1]):
            planar &= np.sum(sl * nc, -1) > 1 - 1e-6
        cos = np.clip(np.sum(nfd * nc, -1)[planar], -1, 1)
        angles.append(np.degrees(np.arccos(cos)))
    angles = np.concatenate(angles)
    assert angles.size > 5000
    assert np.median(angles) < 0.5
    assert np.percentile(angles, 95) < 3.0


def test_reprojection_between_frames_matches_depth(scene):
    K, P = scene.intrinsics, scene.poses
    H, W = scene.depth.shape[1:]
    i, j = 2, 8
    X = _backproject(scene.depth[i].astype(np.float64), K).reshape(-1, 3)
    Xw = X @ P[i, :3, :3].T + P[i, :3, 3]
    Xj = (Xw - P[j, :3, 3]) @ P[j, :3, :3]
    u = K[0, 0] * Xj[:, 0] / Xj[:, 2] + K[0, 2]
    v = K[1, 1] * Xj[:, 1] / Xj[:, 2] + K[1, 2]
    ui, vi = np.round(u).astype(int), np.round(v).astype(int)
    ok = (Xj[:, 2] > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    assert ok.mean() > 0.3
    rel = np.abs(scene.depth[j][vi[ok], ui[ok]] - Xj[ok, 2]) / Xj[ok, 2]
    assert np.median(rel) < 0.01
    # the same with a wrong (identity-relative) pose is clearly worse: the test can fail
    rel_bad = np.abs(scene.depth[j][np.clip(vi, 0, H - 1), np.clip(ui, 0, W - 1)] - X[:, 2]) / X[:, 2]
    assert np.median(rel_bad) > 3 * np.median(rel)


def test_true_correspondences_agree_with_depth_and_poses(scene):
    K, P = scene.intrinsics, scene.poses
    rng = np.random.default_rng(0)
    H, W = scene.depth.shape[1:]
    px = np.stack([rng.integers(0, W, 400), rng.integers(0, H, 400)], -1).astype(np.float64)
    i, j = 1, 5
    uv, vis = true_correspondences(scene, i, j, px)
    d = scene.depth[i][px[:, 1].astype(int), px[:, 0].astype(int)].astype(np.float64)
    X = np.stack([(px[:, 0] - K[0, 2]) / K[0, 0] * d, (px[:, 1] - K[1, 2]) / K[1, 1] * d, d], -1)
    Xj = (X @ P[i, :3, :3].T + P[i, :3, 3] - P[j, :3, 3]) @ P[j, :3, :3]
    uvj = np.stack([K[0, 0] * Xj[:, 0] / Xj[:, 2] + K[0, 2], K[1, 1] * Xj[:, 1] / Xj[:, 2] + K[1, 2]], -1)
    assert vis.mean() > 0.5
    np.testing.assert_allclose(uv[vis], uvj[vis], atol=2e-2)
    # identity: every pixel lands on itself and is visible
    uv0, vis0 = true_correspondences(scene, i, i, px)
    assert vis0.all()
    np.testing.assert_allclose(uv0, px, atol=1e-6)


def test_occlusion_and_out_of_view_are_not_visible(scene):
    H, W = scene.depth.shape[1:]
    ys, xs = np.mgrid[0:H:2, 0:W:2]
    px = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    uv, vis = true_correspondences(scene, 0, 11, px)
    inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    assert not vis[~inside].any()
    assert (~inside).any()


def test_moving_objects_in_motion_mask(moving_scene, scene):
    m = moving_scene.motion_mask
    assert m.any(axis=(1, 2)).mean() > 0.5  # visible in most frames
    assert m.mean() > 0.005
    # the mask changes over time (the objects move) and points on them do not follow the camera only
    assert not np.array_equal(m[0], m[-1])
    t0, t1 = 0, 6
    ys, xs = np.nonzero(m[t0])
    px = np.stack([xs, ys], -1).astype(np.float64)
    uv, vis = true_correspondences(moving_scene, t0, t1, px)
    K, P = moving_scene.intrinsics, moving_scene.poses
    d = moving_scene.depth[t0][ys, xs].astype(np.float64)
    X = np.stack([(xs - K[0, 2]) / K[0, 0] * d, (ys - K[1, 2]) / K[1, 1] * d, d], -1)
    Xj = (X @ P[t0, :3, :3].T + P[t0, :3, 3] - P[t1, :3, 3]) @ P[t1, :3, :3]
    static = np.stack([K[0, 0] * Xj[:, 0] / Xj[:, 2] + K[0, 2], K[1, 1] * Xj[:, 1] / Xj[:, 2] + K[1, 2]], -1)
    assert np.median(np.linalg.norm(uv - static, axis=1)) > 1.0
    # visible moving points land on the moving-object mask of frame t1
    ui, vi = np.round(uv[vis]).astype(int).T
    assert m[t1][vi, ui].mean() > 0.9


def test_options_are_validated():
    with pytest.raises(TypeError, match="unknown options"):
        render_scene(0, num_frames=2, height=16, width=16, colour="red")
    with pytest.raises(ValueError, match="textures"):
        render_scene(0, num_frames=2, height=16, width=16, textures=("velvet",))
    with pytest.raises(ValueError, match="num_frames"):
        render_scene(0, num_frames=0)


def test_texture_subsets_and_sensor_options():
    a = render_scene(5, num_frames=2, height=32, width=40, textures=("checker",), noise=0.02, blur=0.8, shadows=False)
    assert a.rgb.shape == (2, 32, 40, 3)
    assert set(TEXTURE_KINDS) >= {"checker", "wood", "tiles"}


def test_write_folder(tmp_path, scene):
    out = scene.write_folder(tmp_path / "scene")
    assert len(list((out / "rgb").glob("*.png"))) == 12
    assert len(list((out / "depth").glob("*.png"))) == 12
    meta = json.loads((out / "meta.json").read_text())
    assert meta["depth_scale"] == 1000.0
    poses = np.loadtxt(out / "poses.txt").reshape(-1, 4, 4)
    np.testing.assert_allclose(poses, scene.poses, atol=1e-8)
    fx, fy, cx, cy = np.loadtxt(out / "intrinsics.txt")
    np.testing.assert_allclose([fx, fy, cx, cy], scene.intrinsics[[0, 1, 0, 1], [0, 1, 2, 2]])
