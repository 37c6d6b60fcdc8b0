"""The fused geometry losses (``losses._*Plan``, with and without the C kernels) against a
straightforward autograd reference: the per-pair ``geometry.warp_depth`` formulation the losses
were first written in. Same values and gradients in float64, including chunked evaluation
(pairs split into row blocks), masks, skewed intrinsics, pixels that leave the image, missing
normal estimates and invisible tracks."""
import cv2
import numpy as np
import pytest
import torch
from test_losses import scene, smooth_noise

from depthsync_tasks import geometry as G
from depthsync_tasks.method import losses as L
from depthsync_tasks.method.config import GeometryGuidanceConfig
from depthsync_tasks.method.losses import _kernels as _geometry_kernels
from depthsync_tasks.protocols import Tracks

torch.set_num_threads(1)


# ---------------------------------------------------------------------- reference (autograd, per pair)
def ref_reprojection(depth, K, pair_poses, max_gap=3, mask=None):
    T = depth.shape[0]
    pairs = L.pair_list(pair_poses, T, max_gap)
    if not pairs:
        return depth.sum() * 0.0
    per_pair = []
    for i, j, P in pairs:
        warped, valid = G.warp_depth(depth[i : i + 1], depth[j : j + 1], torch.as_tensor(np.asarray(P)), K)
        if mask is not None:
            valid = valid & mask[i : i + 1]
        w = valid.to(depth.dtype)
        if float(w.sum()) > 0:
            per_pair.append(((depth[i : i + 1] - warped).abs() * w).sum() / w.sum())
    if not per_pair:
        return depth.sum() * 0.0
    return torch.stack(per_pair).mean()


def ref_tracking(depth, tracks, K, rel, ok=None, eps=1e-12):
    T, H, W = depth.shape
    relt = torch.as_tensor(np.asarray(rel)).to(depth)
    okt = torch.ones(T - 1, dtype=torch.bool) if ok is None else torch.as_tensor(np.asarray(ok, dtype=bool))
    xy = torch.as_tensor(np.asarray(tracks.points)).to(depth).transpose(0, 1)
    vis = torch.as_tensor(np.asarray(tracks.visible, dtype=bool)).transpose(0, 1)
    inside = G.inside_image(xy, H, W) & torch.isfinite(xy).all(dim=-1)
    xy_safe = torch.where(inside[..., None], xy, torch.zeros_like(xy))
    z = G.sample_bilinear(depth, xy_safe)
    pts = G.pixels_to_points(xy_safe, z, K)
    back = G.transform_points(G.invert_pose(relt), pts[1:])
    dist = torch.sqrt(((pts[:-1] - back) ** 2).sum(dim=-1) + eps)
    w = (vis[:-1] & vis[1:] & inside[:-1] & inside[1:] & okt[:, None]).to(depth.dtype)
    count = w.sum(dim=1)
    has = count > 0
    return ((dist * w).sum(dim=1)[has] / count[has]).mean()


def ref_normal(depth, K, normals_pre, mask=None):
    length = torch.sqrt((normals_pre * normals_pre).sum(dim=1))
    valid = torch.isfinite(length) & (length > 0.5)
    if mask is not None:
        valid = valid & mask
    n = G.normals_from_depth(depth, K)
    unit = torch.where(valid[:, None], normals_pre / torch.where(valid, length, torch.ones_like(length))[:, None], 0.0)
    cos = (n * unit).sum(dim=1)
    return ((1.0 - cos) * valid.to(depth.dtype)).sum() / valid.sum().to(depth.dtype)


def ref_smoothness(depth, rgb):
    dx_d = (depth[:, :, 1:] - depth[:, :, :-1]).abs()
    dy_d = (depth[:, 1:, :] - depth[:, :-1, :]).abs()
    dx_i = (rgb[:, :, :, 1:] - rgb[:, :, :, :-1]).abs().mean(dim=1)
    dy_i = (rgb[:, :, 1:, :] - rgb[:, :, :-1, :]).abs().mean(dim=1)
    return (dx_d * torch.exp(-dx_i)).mean() + (dy_d * torch.exp(-dy_i)).mean()


# ---------------------------------------------------------------------- helpers
@pytest.fixture(params=["c", "torch", "torch-rows"])
def backend(request, monkeypatch):
    """The C kernels; the torch implementation in cache-sized chunks of whole pairs; the torch
    implementation with tiny chunks (one pair in blocks of rows, several frames per chunk)."""
    if request.param == "c":
        if not _geometry_kernels.available(torch.zeros(1, dtype=torch.float64)):
            pytest.skip("no C compiler")
        monkeypatch.delenv("DEPTHSYNC_NO_C_KERNELS", raising=False)
    else:
        monkeypatch.setenv("DEPTHSYNC_NO_C_KERNELS", "1")
    if request.param == "torch-rows":
        monkeypatch.setattr(L._common, "_CHUNK_ELEMENTS", 70)
    return request.param


def value_and_grad(fn, depth):
    x = depth.clone().requires_grad_(True)
    v = fn(x)
    (g,) = torch.autograd.grad(v, x)
    return v.detach(), g


def assert_same(fast, ref, depth, nonzero_grad=True):
    vf, gf = value_and_grad(fast, depth)
    vr, gr = value_and_grad(ref, depth)
    torch.testing.assert_close(vf, vr, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(gf, gr, rtol=1e-8, atol=1e-10)
    assert not nonzero_grad or float(gr.abs().max()) > 0


def skewed(K):
    K = np.array(K, dtype=np.float64)
    K[0, 1] = 0.7
    K[1, 1] *= 1.1
    return K


def noisy_scene(T=5, H=12, W=16, seed=0):
    s = scene(T=T, H=H, W=W, seed=seed)
    s["noisy"] = s["depth"] * (1 + smooth_noise((T, H, W), seed + 10, 0.05))
    return s


# ---------------------------------------------------------------------- terms
@pytest.mark.parametrize("seed", [0, 3])
def test_reprojection_matches_reference(backend, seed):
    s = noisy_scene(seed=seed)
    # a large rotation for one pair sends many pixels out of view or behind the camera
    pairs = dict(s["pairs"])
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.array([[0.0], [0.6], [0.1]]))[0]
    pairs[(0, 1)] = turn @ pairs[(0, 1)]
    assert_same(lambda x: L.reprojection_loss(x, s["K"], pairs), lambda x: ref_reprojection(x, s["K"], pairs),
                s["noisy"])


def test_reprojection_matches_reference_with_mask_skew_and_max_gap(backend):
    s = noisy_scene(T=6, H=9, W=11, seed=1)
    K = skewed(s["K"])
    mask = torch.rand(6, 9, 11, generator=torch.Generator().manual_seed(0)) > 0.3
    for gap in (1, 3):
        assert_same(lambda x: L.reprojection_loss(x, K, s["pairs"], max_gap=gap, mask=mask),
                    lambda x: ref_reprojection(x, K, s["pairs"], max_gap=gap, mask=mask), s["noisy"])


def test_reprojection_pairs_without_valid_pixels_are_left_out(backend):
    s = noisy_scene(T=3, H=8, W=10)
    away = np.eye(4)
    away[2, 3] = -100.0  # every point behind camera j
    pairs = {(0, 1): s["pairs"][(0, 1)], (1, 0): away, (1, 2): s["pairs"][(1, 2)]}
    assert_same(lambda x: L.reprojection_loss(x, s["K"], pairs), lambda x: ref_reprojection(x, s["K"], pairs),
                s["noisy"])
    none = {(1, 0): away}
    x = s["noisy"].clone().requires_grad_(True)
    v = L.reprojection_loss(x, s["K"], none)
    v.backward()
    assert float(v.detach()) == 0.0 and float(x.grad.abs().max()) == 0.0


def test_tracking_matches_reference():
    s = noisy_scene(T=4, H=12, W=16)
    pts = s["tracks"].points.copy()
    vis = s["tracks"].visible.copy()
    vis[::7, 1] = False
    pts[::11, 2] = [-3.0, 4.0]  # outside the image
    pts[5, 3] = [15.0, 11.0]  # exactly on the last column and row
    tracks = Tracks(pts, vis)
    ok = np.array([True, False, True])
    assert_same(lambda x: L.tracking_loss(x, tracks, s["K"], s["rel"], ok),
                lambda x: ref_tracking(x, tracks, s["K"], s["rel"], ok), s["noisy"])


def test_normal_matches_reference(backend):
    s = noisy_scene(T=3, H=10, W=13)
    K = skewed(s["K"])
    n_pre = torch.nn.functional.normalize(
        s["normals"] + 0.2 * torch.randn(3, 3, 10, 13, dtype=torch.float64, generator=torch.Generator().manual_seed(1)),
        dim=1,
    ) * 1.7
    n_pre[0, :, :3] = 0.0  # no estimate
    n_pre[1, 0, 4, 5] = float("nan")
    mask = torch.ones(3, 10, 13, dtype=torch.bool)
    mask[2, 5:] = False
    assert_same(lambda x: L.normal_loss(x, K, n_pre, mask), lambda x: ref_normal(x, K, n_pre, mask), s["noisy"])
    # normals facing away from the camera somewhere (the sign flip)
    assert_same(lambda x: L.normal_loss(x, K, -n_pre), lambda x: ref_normal(x, K, -n_pre), s["noisy"])


@pytest.mark.parametrize("hw", [(1, 6), (6, 1), (2, 2)])
def test_degenerate_sizes_match_reference(backend, hw):
    H, W = hw
    g = torch.Generator().manual_seed(2)
    depth = 2.0 + torch.rand(3, H, W, dtype=torch.float64, generator=g)
    K = G.default_intrinsics(H, W)
    n_pre = torch.nn.functional.normalize(torch.randn(3, 3, H, W, dtype=torch.float64, generator=g), dim=1)
    # (one pixel high or wide: one tangent is zero, so is the normal and its gradient)
    assert_same(lambda x: L.normal_loss(x, K, n_pre), lambda x: ref_normal(x, K, n_pre), depth,
                nonzero_grad=min(hw) > 1)
    pose = np.eye(4)
    pose[0, 3] = 0.01
    pairs = {(0, 1): pose, (1, 0): np.linalg.inv(pose), (1, 2): np.eye(4)}
    vf, gf = value_and_grad(lambda x: L.reprojection_loss(x, K, pairs), depth)
    vr, gr = value_and_grad(lambda x: ref_reprojection(x, K, pairs), depth)
    torch.testing.assert_close(vf, vr, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(gf, gr, rtol=1e-8, atol=1e-10)


def test_smoothness_matches_reference(backend):
    s = noisy_scene(T=4, H=9, W=14)
    rgb = torch.rand(4, 3, 9, 14, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    assert_same(lambda x: L.smoothness_loss(x, rgb), lambda x: ref_smoothness(x, rgb), s["noisy"])


def test_geometry_loss_matches_reference_terms(backend):
    s = noisy_scene(T=4, H=12, W=16)
    rgb = torch.rand(4, 3, 12, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    cfg = GeometryGuidanceConfig()

    def ref(x):
        return (cfg.w_reprojection * ref_reprojection(x, s["K"], s["pairs"]) + cfg.w_tracking * ref_tracking(
            x, s["tracks"], s["K"], s["rel"]) + cfg.w_normal * ref_normal(x, s["K"], s["normals"])
            + cfg.w_smoothness * ref_smoothness(x, rgb))

    def fast(x):
        return L.geometry_loss(x, rgb, s["K"], cfg, pair_poses=s["pairs"], tracks=s["tracks"], rel=s["rel"],
                               normals=s["normals"])[0]

    assert_same(fast, ref, s["noisy"])


def test_optimize_depth_follows_reference_iterations(backend):
    """A few AdamW steps of optimize_depth equal the same steps on the reference loss (float64)."""
    s = noisy_scene(T=4, H=12, W=16)
    rgb = torch.rand(4, 3, 12, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    cfg = GeometryGuidanceConfig()
    d0 = s["noisy"]
    out, info = L.optimize_depth(d0, rgb, s["K"], s["tracks"], s["normals"], cfg, lr=0.01, iters=4)
    rel, ok = G.relative_poses_pnp(d0, s["tracks"], s["K"], cfg.pnp_reprojection_error, cfg.pnp_iterations,
                                   cfg.pnp_min_points)
    pairs = G.compose_pair_poses(rel, ok, cfg.reprojection_max_gap)
    var = d0.clone().requires_grad_(True)
    opt = torch.optim.AdamW([var], lr=0.01, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=4, eta_min=0.01 * cfg.eta_min_factor)
    floor = 0.1 * float(d0.min())
    for _ in range(4):
        opt.zero_grad()
        loss = (cfg.w_reprojection * ref_reprojection(var, s["K"], pairs)
                + cfg.w_tracking * ref_tracking(var, s["tracks"], s["K"], rel, ok)
                + cfg.w_normal * ref_normal(var, s["K"], s["normals"]) + cfg.w_smoothness * ref_smoothness(var, rgb))
        loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            var.clamp_(min=floor)
    torch.testing.assert_close(out, var.detach(), rtol=1e-9, atol=1e-9)
    assert info["final"]["total"] < info["initial"]["total"]
