"""Geometry guidance on a window with injected per-frame misalignment: the multi-frame
consistency (MFC, with true poses) of the result is better than that of its input.

The window is a synthetic scene with exact depth; each frame's depth is multiplied by its own
factor (a per-frame scale misalignment, as windows of a diffusion model produce), tracks come from
the built-in Lucas-Kanade tracker, poses from PnP on the misaligned depth, as in the sampler."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from depthsync_tasks.evaluation import alignment, metrics
from depthsync_tasks.inputs.synthetic import render_scene
from depthsync_tasks.method import guidance
from depthsync_tasks.method.losses import optimize_depth
from depthsync_tasks.method.presets import get_preset
from depthsync_tasks.tracking import LucasKanadeTracker

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def window():
    scene = render_scene(seed=5, num_frames=8, height=96, width=128)
    rgb = scene.rgb_float()
    depth = torch.from_numpy(scene.depth.copy())
    factors = torch.tensor([1.0, 1.12, 0.9, 1.08, 0.88, 1.15, 0.92, 1.1]).view(-1, 1, 1)
    tracks = LucasKanadeTracker().track(rgb)
    return scene, rgb, depth, depth * factors, tracks


def relative_mfc(depth, scene):
    """MFC after the evaluation protocol's global alignment (so a uniform scale change is free)."""
    aligned, _ = alignment.align_disparity_global(depth.numpy(), scene.depth, None, "depth", None)
    return metrics.mfc(np.asarray(aligned, np.float32), scene.poses, scene.intrinsics)["mfc"]


def test_injected_misalignment_raises_mfc(window):
    scene, _, depth, bad, _ = window
    assert relative_mfc(bad, scene) > 3 * relative_mfc(depth, scene)


def test_optimize_depth_reduces_mfc(window):
    scene, rgb, depth, bad, tracks = window
    cfg = get_preset("paper").geometry
    K = torch.as_tensor(scene.intrinsics, dtype=torch.float32)
    out, info = optimize_depth(bad, rgb, K, tracks, None, cfg, lr=cfg.lr["-1"], iters=cfg.iters)
    before, after = relative_mfc(bad, scene), relative_mfc(out.detach(), scene)
    assert info["poses_found"] == scene.depth.shape[0] - 1
    assert info["final"]["reprojection"] < info["initial"]["reprojection"]
    assert after < 0.8 * before, (before, after)


class DisparityUnshuffle:
    """Lossless disparity model: latents = pixel unshuffle of 2 v - 1 (v = disparity / max)."""

    name, version = "unshuffle", "0"
    output_space, invariance = "disparity", "scale"
    latent_channels, latent_scale, resolution_multiple = 4, 2, 2

    def encode(self, values):
        return F.pixel_unshuffle((values * 2 - 1)[:, None], 2)

    def decode(self, latents):
        return (F.pixel_shuffle(latents, 2)[:, 0] + 1) / 2


def test_backward_geometry_guidance_reduces_mfc_through_the_latent(window):
    scene, rgb, depth, bad, tracks = window
    model = DisparityUnshuffle()
    disp = 1.0 / bad
    x0 = model.encode(disp / disp.max())
    cfg = get_preset("paper").geometry
    K = torch.as_tensor(scene.intrinsics, dtype=torch.float32)
    x0_new, info = guidance.geometry_guidance(model, x0, rgb, K, tracks, None, cfg, cfg.lr["-1"])
    depth_new = 1.0 / model.decode(x0_new).clamp_min(1e-6)
    assert x0_new.shape == x0.shape
    assert relative_mfc(depth_new, scene) < 0.8 * relative_mfc(1.0 / (disp / disp.max()), scene)


def _frame_scale_error(depth, scene):
    """Median over frames of |log(frame's median depth ratio to the truth)| (no alignment: metric units)."""
    r = np.log(depth.numpy() / scene.depth)
    return float(np.median(np.abs(np.median(r.reshape(r.shape[0], -1), axis=1))))


def test_known_poses_pull_each_frame_to_the_poses_scale(window):
    """With the true poses (``poses=``, ``geometry.poses = "input"``) each frame goes to the poses' scale,
    and the frames agree better than under PnP poses estimated from the misaligned depth itself."""
    scene, rgb, depth, bad, tracks = window
    cfg = get_preset("paper").geometry
    K = torch.as_tensor(scene.intrinsics, dtype=torch.float32)
    known, kinfo = optimize_depth(bad, rgb, K, tracks, None, cfg, lr=cfg.lr["-1"], iters=cfg.iters, poses=scene.poses)
    pnp, pinfo = optimize_depth(bad, rgb, K, tracks, None, cfg, lr=cfg.lr["-1"], iters=cfg.iters)
    assert kinfo["poses_from"] == "input" and pinfo["poses_from"] == "pnp"
    assert kinfo["poses_found"] == scene.depth.shape[0] - 1
    before, after, after_pnp = (_frame_scale_error(d, scene) for d in (bad, known, pnp))
    assert after < 0.25 * before, (before, after)
    assert after_pnp < 0.25 * before, (before, after_pnp)  # measured: 0.100 -> 0.013 for both
    assert relative_mfc(known, scene) < 0.6 * relative_mfc(pnp, scene)  # measured: 0.0006 against 0.0015


def test_known_poses_missing_frames_drop_their_pairs(window):
    from depthsync_tasks.method.losses.objective import relative_poses_known

    scene = window[0]
    poses = scene.poses.copy()
    poses[3] = np.nan
    rel, ok = relative_poses_known(poses, 8)
    assert ok.tolist() == [True, True, False, False, True, True, True]
    np.testing.assert_allclose(rel[2], np.eye(4))
    with pytest.raises(ValueError, match=r"poses must be \[T,4,4\] camera-to-world matrices with T=9"):
        relative_poses_known(poses, 9)
