"""Geometry-guidance losses and the depth optimisation."""
import json

import numpy as np
import pytest
import torch
from scenes_helpers import box_tracks, camera_path, render_box

from depthsync_tasks import geometry as G
from depthsync_tasks.method.config import GeometryGuidanceConfig
from depthsync_tasks.method.losses import (
    geometry_loss,
    normal_loss,
    optimize_depth,
    reprojection_loss,
    smoothness_loss,
    tracking_loss,
)
from depthsync_tasks.protocols import Tracks

torch.set_num_threads(1)


def scene(T=4, H=24, W=32, seed=0):
    K = G.default_intrinsics(H, W)
    c2w = camera_path(T, seed=seed)
    depth, normals = render_box(c2w, K, H, W)
    rel = G.relative_poses_from_c2w(c2w)
    return dict(
        K=K,
        c2w=c2w,
        depth=torch.tensor(depth),
        normals=torch.tensor(normals),
        rel=rel,
        pairs=G.compose_pair_poses(rel, np.ones(T - 1, bool), 3),
        tracks=box_tracks(c2w, K, H, W),
    )


def smooth_noise(shape, seed, amp):
    g = torch.Generator().manual_seed(seed)
    T, H, W = shape
    coarse = torch.randn(T, 1, 3, 4, generator=g, dtype=torch.float64)
    return amp * torch.nn.functional.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=True)[:, 0]


# ---------------------------------------------------------------------- smoothness
def test_smoothness_hand_computed_on_planes():
    v, u = torch.meshgrid(torch.arange(5, dtype=torch.float64), torch.arange(6, dtype=torch.float64), indexing="ij")
    depth = (0.3 * u - 0.2 * v + 2.0)[None].repeat(2, 1, 1)
    flat = torch.full((2, 3, 5, 6), 0.5, dtype=torch.float64)
    assert float(smoothness_loss(depth, flat)) == pytest.approx(0.3 + 0.2)
    # image ramps in x by 0.1, 0.2, 0.6 per pixel in the three channels: |dx I| = mean = 0.3
    ramp = torch.stack([0.1 * u, 0.2 * u, 0.6 * u])[None].repeat(2, 1, 1, 1)
    assert float(smoothness_loss(depth, ramp)) == pytest.approx(0.3 * np.exp(-0.3) + 0.2)


def test_smoothness_checks_rgb_shape():
    with pytest.raises(ValueError, match=r"rgb must be a torch.Tensor \[T,C,H,W\] with T,H,W = \(2, 5, 6\)"):
        smoothness_loss(torch.ones(2, 5, 6), torch.ones(2, 5, 6, 3))


# ---------------------------------------------------------------------- normals
def test_normal_loss_hand_computed_on_tilted_plane():
    K = G.default_intrinsics(10, 12)
    v, u = torch.meshgrid(torch.arange(10, dtype=torch.float64), torch.arange(12, dtype=torch.float64), indexing="ij")
    a = 0.5
    depth = (2.0 / (1 - a * (u - K[0, 2]) / K[0, 0]))[None]
    true_n = ((torch.tensor([a, 0.0, -1.0], dtype=torch.float64) / np.sqrt(1 + a * a))
              .view(1, 3, 1, 1).expand(1, 3, 10, 12))
    assert float(normal_loss(depth, K, true_n)) == pytest.approx(0.0, abs=1e-12)
    facing = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1).expand(1, 3, 10, 12)
    assert float(normal_loss(depth, K, facing)) == pytest.approx(1 - 1 / np.sqrt(1 + a * a), rel=1e-9)
    # zero vectors (no estimate) are left out; the non-unit estimate is normalised
    partial = 3.0 * true_n.clone()
    partial[..., :5] = 0.0
    assert float(normal_loss(depth, K, partial)) == pytest.approx(0.0, abs=1e-12)


def test_normal_loss_zero_for_box_room_analytic_normals():
    s = scene()
    interior = normal_loss(s["depth"], s["K"], s["normals"])
    assert float(interior) < 0.02  # only the pixels at the room's edges disagree


# ---------------------------------------------------------------------- reprojection
def test_reprojection_loss_vanishes_for_true_depth_and_poses_and_grows_with_perturbation():
    s = scene()
    d = s["depth"]
    base = float(reprojection_loss(d, s["K"], s["pairs"], max_gap=3))
    assert base < 1e-3 * float(d.mean())
    losses = []
    for amp in (0.01, 0.03, 0.1):
        losses.append(float(reprojection_loss(d + smooth_noise(d.shape, 0, amp), s["K"], s["pairs"])))
    assert base < 0.1 * losses[0] and losses[0] < losses[1] < losses[2]
    # wrong poses also show: translate every pair by 5 cm
    bad = {k: v @ np.array([[1, 0, 0, 0.05], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
           for k, v in s["pairs"].items()}
    assert float(reprojection_loss(d, s["K"], bad)) > 10 * base


def test_reprojection_loss_pairs_as_list_and_max_gap():
    s = scene(T=5)
    d = s["depth"] + smooth_noise((5, 24, 32), 1, 0.05)
    as_list = [(i, j, T) for (i, j), T in s["pairs"].items()]
    torch.testing.assert_close(reprojection_loss(d, s["K"], as_list), reprojection_loss(d, s["K"], s["pairs"]))
    gap1 = {k: v for k, v in s["pairs"].items() if abs(k[0] - k[1]) == 1}
    torch.testing.assert_close(reprojection_loss(d, s["K"], s["pairs"], max_gap=1), reprojection_loss(d, s["K"], gap1))
    with pytest.raises(ValueError, match=r"pair \(0, 7\) is outside frames 0..4"):
        reprojection_loss(d, s["K"], [(0, 7, np.eye(4))])


def test_reprojection_loss_without_pairs_is_attached_zero():
    d = torch.ones(2, 4, 5, requires_grad=True)
    loss = reprojection_loss(d, G.default_intrinsics(4, 5), {})
    loss.backward()
    assert loss.item() == 0.0 and d.grad is not None


# ---------------------------------------------------------------------- tracking
def test_tracking_loss_vanishes_for_true_depth_and_poses_and_grows_with_perturbation():
    s = scene()
    d = s["depth"]
    base = float(tracking_loss(d, s["tracks"], s["K"], s["rel"]))
    assert base < 1e-3
    losses = [float(tracking_loss(d * (1 + amp * torch.arange(4.0).double()[:, None, None]), s["tracks"], s["K"],
                                  s["rel"]))
              for amp in (0.01, 0.05, 0.2)]
    assert base < 0.1 * losses[0] and losses[0] < losses[1] < losses[2]


def test_tracking_loss_hand_computed_shift():
    # identity poses, frame 1 is 0.5 further away everywhere: each track's 3D points differ by
    # 0.5 * |K^-1 p| (the ray through its pixel at unit depth)
    K = G.default_intrinsics(8, 8)
    depth = torch.stack([torch.full((8, 8), 2.0), torch.full((8, 8), 2.5)]).double()
    pts = np.array([[[3.5, 3.5], [3.5, 3.5]], [[0.0, 4.0], [0.0, 4.0]]], np.float32)  # [N=2,T=2,2]
    tracks = Tracks(pts, np.ones((2, 2), bool))
    rays = np.c_[pts[:, 0], np.ones(2)] @ np.linalg.inv(K).T
    expected = 0.5 * np.linalg.norm(rays, axis=1).mean()
    assert float(tracking_loss(depth, tracks, K, np.eye(4)[None])) == pytest.approx(expected, rel=1e-9)
    # a pair that is not ok, or tracks not visible in both frames, do not count
    assert float(tracking_loss(depth, tracks, K, np.eye(4)[None], ok=[False])) == 0.0
    assert float(tracking_loss(depth, Tracks(pts, np.array([[True, False], [False, True]])), K, np.eye(4)[None])) == 0.0


# ---------------------------------------------------------------------- gradcheck
def _small():
    s = scene(T=3, H=6, W=8, seed=2)
    d = (s["depth"] + smooth_noise((3, 6, 8), 3, 0.02)).requires_grad_(True)
    return s, d


def test_gradcheck_reprojection():
    s, d = _small()
    assert torch.autograd.gradcheck(lambda x: reprojection_loss(x, s["K"], s["pairs"]), (d,))


def test_gradcheck_tracking():
    s, d = _small()
    assert torch.autograd.gradcheck(lambda x: tracking_loss(x, s["tracks"], s["K"], s["rel"]), (d,))


def test_gradcheck_normal():
    s, d = _small()
    n_pre = torch.nn.functional.normalize(s["normals"] + 0.1 * torch.randn(3, 3, 6, 8, dtype=torch.float64), dim=1)
    assert torch.autograd.gradcheck(lambda x: normal_loss(x, s["K"], n_pre), (d,))


def test_gradcheck_smoothness():
    _, d = _small()
    rgb = torch.rand(3, 3, 6, 8, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: smoothness_loss(x, rgb), (d,))


# ---------------------------------------------------------------------- combined and optimisation
def test_geometry_loss_is_weighted_sum_with_config_weights():
    s = scene()
    d = s["depth"] + smooth_noise((4, 24, 32), 4, 0.05)
    rgb = torch.rand(4, 3, 24, 32, dtype=torch.float64)
    cfg = GeometryGuidanceConfig()
    total, terms = geometry_loss(
        d, rgb, s["K"], cfg, pair_poses=s["pairs"], tracks=s["tracks"], rel=s["rel"], normals=s["normals"]
    )
    assert set(terms) == {"reprojection", "tracking", "normal", "smoothness"}
    expected = 35 * terms["reprojection"] + 2 * terms["tracking"] + 0.1 * terms["normal"] + 1 * terms["smoothness"]
    torch.testing.assert_close(total, expected)
    total, terms = geometry_loss(d, rgb, s["K"], cfg)
    assert set(terms) == {"smoothness"}


def test_optimize_depth_improves_noisy_depth_with_pnp_poses():
    s = scene(T=4, H=24, W=32)
    noisy = (s["depth"] + smooth_noise((4, 24, 32), 5, 0.1)).float()
    rgb = torch.full((4, 3, 24, 32), 0.5)
    cfg = GeometryGuidanceConfig()
    out, info = optimize_depth(noisy, rgb, s["K"], s["tracks"], s["normals"].float(), cfg, lr=0.02)
    assert out.shape == noisy.shape and out.dtype == noisy.dtype and not out.requires_grad
    json.dumps(info)
    assert info["iters"] == cfg.iters and info["poses_found"] == 3 and info["pairs"] == 12
    assert set(info["initial"]) == {"reprojection", "tracking", "normal", "smoothness", "total"}
    assert info["final"]["total"] < 0.5 * info["initial"]["total"]
    assert info["final"]["reprojection"] < info["initial"]["reprojection"]
    err_before = (noisy - s["depth"].float()).abs().mean()
    err_after = (out - s["depth"].float()).abs().mean()
    assert err_after < 0.7 * err_before


def test_optimize_depth_without_tracks_or_normals_skips_those_terms_and_keeps_depth_positive():
    s = scene(T=3, H=12, W=16)
    rgb = torch.rand(3, 3, 12, 16)
    depth = s["depth"].float()
    cfg = GeometryGuidanceConfig()
    with torch.no_grad():  # the sampler may call it inside no_grad: it must still optimise
        rough = depth + 0.2 * torch.rand(depth.shape, generator=torch.Generator().manual_seed(0))
        _, info = optimize_depth(rough, rgb, s["K"], None, None, cfg, lr=0.01, iters=5)
    assert info["final"]["smoothness"] < info["initial"]["smoothness"]
    out, info = optimize_depth(depth, rgb, s["K"], None, None, cfg, lr=50.0, iters=5)  # huge steps: clamp
    assert set(info["final"]) == {"smoothness", "total"} and info["poses_found"] == 0 and info["iters"] == 5
    assert float(out.min()) >= info["min_depth"] == pytest.approx(0.1 * float(depth.min()))
    # tracks that give no pose: tracking and reprojection are skipped as well
    none_visible = Tracks(s["tracks"].points[:, :3], np.zeros_like(s["tracks"].visible[:, :3]))
    _, info = optimize_depth(depth, rgb, s["K"], none_visible, s["normals"].float(), cfg, lr=0.01, iters=2)
    assert set(info["final"]) == {"normal", "smoothness", "total"} and info["poses_found"] == 0


def test_optimize_depth_zero_iterations_returns_input_and_checks_inputs():
    s = scene(T=2, H=8, W=10)
    d = s["depth"].float()
    out, info = optimize_depth(d, torch.rand(2, 3, 8, 10), s["K"], None, None, GeometryGuidanceConfig(), 0.01, iters=0)
    torch.testing.assert_close(out, d)
    assert info["initial"] == info["final"]
    with pytest.raises(ValueError, match="depth must be finite and positive"):
        optimize_depth(d - 100, torch.rand(2, 3, 8, 10), s["K"], None, None, GeometryGuidanceConfig(), 0.01)
    with pytest.raises(ValueError, match=r"depth must be a torch.Tensor \[T,H,W\]"):
        optimize_depth(d[0], torch.rand(2, 3, 8, 10), s["K"], None, None, GeometryGuidanceConfig(), 0.01)
