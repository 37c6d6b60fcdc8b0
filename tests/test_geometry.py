"""Camera geometry: hand-computed values, round trips, warping and PnP on analytic scenes."""
import numpy as np
import pytest
import torch
from scenes_helpers import box_tracks, camera_path, render_box, scene_tracks

from depthsync_tasks import geometry as G
from depthsync_tasks.protocols import Tracks

torch.set_num_threads(1)


def pose_error(A, B):
    """(rotation angle in degrees, translation norm) of inv(A) @ B."""
    E = np.linalg.inv(A) @ B
    return np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))), np.linalg.norm(E[:3, 3])


H, W = 36, 48
K = G.default_intrinsics(H, W)


# ---------------------------------------------------------------------- intrinsics
def test_default_intrinsics_hand_computed():
    K0 = G.default_intrinsics(480, 640)
    np.testing.assert_allclose(K0, [[560, 0, 320], [0, 560, 240], [0, 0, 1]])
    assert K0.dtype == np.float64


def test_default_intrinsics_rejects_bad_size():
    with pytest.raises(ValueError, match="height and width must be positive"):
        G.default_intrinsics(0, 10)


def test_scale_intrinsics_half_pixel_convention_and_round_trip():
    K0 = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    K1 = G.scale_intrinsics(K0, (480, 640), (240, 320))
    np.testing.assert_allclose(K1, [[250, 0, 159.5], [0, 255, 119.5], [0, 0, 1]])
    np.testing.assert_allclose(G.scale_intrinsics(K1, (240, 320), (480, 640)), K0)
    with pytest.raises(ValueError, match=r"K \(intrinsics\) must have shape \[3,3\]"):
        G.scale_intrinsics(np.eye(4), (2, 2), (1, 1))


# ---------------------------------------------------------------------- points
def test_depth_to_points_hand_computed():
    Kc = np.array([[2.0, 0, 1.0], [0, 4.0, 1.0], [0, 0, 1]])
    depth = torch.full((1, 2, 3), 2.0, dtype=torch.float64)
    pts = G.depth_to_points(depth, Kc)
    assert pts.shape == (1, 2, 3, 3)
    # pixel (u=2, v=0): x = (2-1)/2*2 = 1, y = (0-1)/4*2 = -0.5, z = 2
    torch.testing.assert_close(pts[0, 0, 2], torch.tensor([1.0, -0.5, 2.0], dtype=torch.float64))
    torch.testing.assert_close(pts[0, 1, 1], torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64))


def test_project_is_inverse_of_back_projection():
    depth = torch.rand(2, H, W, dtype=torch.float64) + 0.5
    uv, z = G.project_points(G.depth_to_points(depth, K), K)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(uv[1], torch.stack([u, v], -1))
    torch.testing.assert_close(z, depth)


def test_transform_points_batched_matches_single():
    P = torch.tensor(camera_path(3, seed=2))
    pts = torch.rand(3, 5, 3, dtype=torch.float64)
    batched = G.transform_points(P, pts)
    for i in range(3):
        torch.testing.assert_close(batched[i], G.transform_points(P[i], pts[i]))
        torch.testing.assert_close(batched[i], pts[i] @ P[i, :3, :3].T + P[i, :3, 3])


def test_input_checks_name_argument_and_shape():
    with pytest.raises(ValueError, match=r"depth must have shape \[T,H,W\], got \(4, 5\)"):
        G.depth_to_points(torch.ones(4, 5), K)
    with pytest.raises(ValueError, match=r"points must have shape \[\.\.\.,3\]"):
        G.project_points(torch.ones(4, 2), K)
    with pytest.raises(ValueError, match=r"K \(intrinsics\) must have shape \[3,3\]"):
        G.depth_to_points(torch.ones(1, 4, 5), np.eye(4))
    with pytest.raises(ValueError, match="depth_source must match depth_target"):
        G.warp_depth(torch.ones(1, 4, 5), torch.ones(1, 4, 6), np.eye(4), K)


# ---------------------------------------------------------------------- warping
def test_warp_depth_exact_scene_reproduces_target_depth():
    c2w = camera_path(4, seed=0)
    depth = torch.tensor(render_box(c2w, K, H, W)[0])
    rel = torch.tensor(G.relative_poses_from_c2w(c2w))  # T_i_to_(i+1)
    warped, valid = G.warp_depth(depth[:-1], depth[1:], rel, K)
    assert valid.float().mean() > 0.8
    rel_err = ((warped - depth[:-1]).abs() / depth[:-1])[valid]
    # only bilinear interpolation error of 1/(au+bv+c) and at the room's edges remains
    assert rel_err.mean() < 1e-4 and rel_err.max() < 2e-2


def test_warp_depth_identity_pose_is_identity_and_detects_outside():
    depth = torch.rand(1, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) + 1.0
    warped, valid = G.warp_depth(depth, depth, torch.eye(4, dtype=torch.float64), K)
    # every interior pixel maps onto itself; a pixel on the last row or column may land a rounding
    # error beyond the border (u = W - 1 + 1e-16) and count as outside, which is harmless
    assert bool(valid[:, 1:-1, 1:-1].all()) and valid.float().mean() > 0.95
    torch.testing.assert_close(warped[valid], depth[valid])
    shift = torch.eye(4, dtype=torch.float64)
    shift[0, 3] = 100.0  # everything lands far outside the source image
    _, valid = G.warp_depth(depth, depth, shift, K)
    assert not bool(valid.any())


def test_warp_depth_gradcheck():
    c2w = camera_path(2, seed=4)
    depth = torch.tensor(render_box(c2w, K, 8, 10)[0]) + 0.01 * torch.rand(2, 8, 10, dtype=torch.float64)
    Ks = G.default_intrinsics(8, 10)
    rel = torch.tensor(G.relative_poses_from_c2w(c2w))
    a = depth[:1].clone().requires_grad_(True)
    b = depth[1:].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, y: G.warp_depth(x, y, rel, Ks)[0], (a, b))


# ---------------------------------------------------------------------- normals
def test_normals_fronto_parallel_plane_face_the_camera():
    n = G.normals_from_depth(torch.full((1, 6, 7), 3.0, dtype=torch.float64), G.default_intrinsics(6, 7))
    assert n.shape == (1, 3, 6, 7)
    torch.testing.assert_close(n, torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1).expand_as(n))


def test_normals_of_tilted_plane_hand_computed():
    # plane Z = z0 + a X  <=>  depth = z0 / (1 - a x_n); normal (a, 0, -1)/sqrt(1 + a^2) (toward the camera)
    Kp = G.default_intrinsics(10, 12)
    v, u = torch.meshgrid(
        torch.arange(10, dtype=torch.float64), torch.arange(12, dtype=torch.float64), indexing="ij"
    )
    x_n = (u - Kp[0, 2]) / Kp[0, 0]
    a, z0 = 0.5, 2.0
    depth = (z0 / (1 - a * x_n))[None]
    n = G.normals_from_depth(depth, Kp)
    expected = torch.tensor([a, 0.0, -1.0], dtype=torch.float64) / np.sqrt(1 + a * a)
    torch.testing.assert_close(n[0].permute(1, 2, 0), expected.expand(10, 12, 3))
    # unit length and n . ray < 0 everywhere
    torch.testing.assert_close(n.norm(dim=1), torch.ones(1, 10, 12, dtype=torch.float64))
    rays = G.depth_to_points(depth, Kp).permute(0, 3, 1, 2)
    assert bool(((n * rays).sum(1) < 0).all())


def test_normals_of_box_room_match_analytic_normals():
    c2w = camera_path(2, seed=1)
    depth, normals = render_box(c2w, K, H, W)
    n = G.normals_from_depth(torch.tensor(depth), K)
    cos = (n * torch.tensor(normals)).sum(1)
    assert (cos > 0.9999).float().mean() > 0.9  # all but the pixels at the room's edges


# ---------------------------------------------------------------------- poses
def test_pose_helpers_round_trip():
    c2w = camera_path(5, seed=3)
    rel = G.relative_poses_from_c2w(c2w)
    chained = G.chain_relative_poses(rel)
    np.testing.assert_allclose(chained, np.linalg.inv(c2w[0]) @ c2w, atol=1e-12)
    np.testing.assert_allclose(G.relative_pose(c2w[1], c2w[3]), np.linalg.inv(c2w[3]) @ c2w[1], atol=1e-12)
    np.testing.assert_allclose(G.invert_pose(c2w) @ c2w, np.tile(np.eye(4), (5, 1, 1)), atol=1e-12)
    assert isinstance(G.chain_relative_poses(torch.tensor(rel)), torch.Tensor)


def test_compose_pair_poses_matches_ground_truth_and_skips_failed_links():
    c2w = camera_path(5, seed=3)
    rel = G.relative_poses_from_c2w(c2w)
    pairs = G.compose_pair_poses(rel, np.ones(4, bool), max_gap=3)
    assert set(pairs) == {(i, j) for i in range(5) for j in range(5) if 0 < abs(i - j) <= 3}
    for (i, j), T in pairs.items():
        np.testing.assert_allclose(T, G.relative_pose(c2w[i], c2w[j]), atol=1e-12)
    pairs = G.compose_pair_poses(rel, np.array([True, False, True, True]), max_gap=3)
    assert (0, 2) not in pairs and (1, 2) not in pairs and (2, 0) not in pairs
    assert (0, 1) in pairs and (2, 4) in pairs


def test_relative_poses_pnp_recovers_true_poses():
    c2w = camera_path(5, seed=0)
    depth = render_box(c2w, K, H, W)[0]
    tracks = box_tracks(c2w, K, H, W)
    rel, ok = G.relative_poses_pnp(torch.tensor(depth, dtype=torch.float32), tracks, K, 2.0, 200, 12)
    assert rel.shape == (4, 4, 4) and ok.dtype == bool and ok.all()
    true = G.relative_poses_from_c2w(c2w)
    for i in range(4):
        ang, dt = pose_error(true[i], rel[i])
        # tolerance: 0.01 degree, 0.1 % of the room's half width
        assert ang < 1e-2 and dt < 2e-3, (i, ang, dt)


def test_relative_poses_pnp_robust_to_outlier_tracks():
    c2w = camera_path(3, seed=5)
    depth = render_box(c2w, K, H, W)[0]
    tracks = box_tracks(c2w, K, H, W, n=400, seed=2)
    rng = np.random.default_rng(0)
    bad = rng.random(400) < 0.3
    pts = tracks.points.copy()
    # 30 % outliers: 5 to 12 pixels off in x and y in frame 1 (well above the 2-pixel RANSAC
    # threshold): wrong 2D points for pair (0, 1), wrong 3D points for pair (1, 2)
    offset = rng.uniform(5, 12, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    pts[bad, 1] += offset.astype(np.float32)
    rel, ok = G.relative_poses_pnp(depth, Tracks(pts, tracks.visible), K, 2.0, 300, 12)
    assert ok.all()
    true = G.relative_poses_from_c2w(c2w)
    for i in range(2):
        ang, dt = pose_error(true[i], rel[i])
        assert ang < 0.05 and dt < 5e-3, (i, ang, dt)


def test_relative_poses_pnp_too_few_points_gives_identity_not_ok():
    c2w = camera_path(3, seed=0)
    depth = render_box(c2w, K, H, W)[0]
    tracks = box_tracks(c2w, K, H, W, n=300)
    vis = tracks.visible.copy()
    vis[8:, 1] = False  # only 8 tracks survive into frame 1
    rel, ok = G.relative_poses_pnp(depth, Tracks(tracks.points, vis), K, 2.0, 200, 12)
    assert ok.tolist() == [False, False]
    np.testing.assert_array_equal(rel[0], np.eye(4))


def test_relative_poses_pnp_checks_inputs():
    depth = np.ones((3, H, W))
    with pytest.raises(ValueError, match=r"tracks.points must be \[N,T,2\] with T=3"):
        G.relative_poses_pnp(depth, Tracks(np.zeros((5, 4, 2), np.float32), np.ones((5, 4), bool)), K)
    with pytest.raises(ValueError, match="min_points must be >= 4"):
        G.relative_poses_pnp(depth, Tracks(np.zeros((5, 3, 2), np.float32), np.ones((5, 3), bool)), K, min_points=3)


def test_relative_poses_pnp_on_synthetic_scene():
    synthetic = pytest.importorskip("depthsync_tasks.inputs.synthetic")
    scene = synthetic.render_scene(3, num_frames=4, height=48, width=64)
    tracks = scene_tracks(scene, 400)
    rel, ok = G.relative_poses_pnp(scene.depth, tracks, scene.intrinsics, 2.0, 200, 12)
    assert ok.all()
    true = G.relative_poses_from_c2w(scene.poses)
    for i in range(3):
        ang, dt = pose_error(true[i], rel[i])
        # depth sampled bilinearly across object edges is wrong for a few tracks: RANSAC drops them
        assert ang < 0.1 and dt < 5e-3 + 0.02 * np.linalg.norm(true[i][:3, 3]), (i, ang, dt)
