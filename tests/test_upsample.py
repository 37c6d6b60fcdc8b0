"""Guided upsampling (``depthsync_tasks.outputs.upsample``): the box mean and the colour guided
filter against direct definitions, joint bilateral upsampling against a direct per-pixel sum, and
upsampling that puts a depth edge back on the colour edge."""
from __future__ import annotations

import numpy as np
import torch

import pytest

from depthsync_tasks.outputs.upsample import (
    box_mean,
    guided_filter,
    upsample_bilinear,
    upsample_guided,
    upsample_joint_bilateral,
    edge_gate,
)


def test_box_mean_matches_a_direct_window_mean_with_clipped_borders():
    x = torch.rand(1, 2, 7, 9, dtype=torch.float64)
    r = 2
    got = box_mean(x, r)
    want = torch.empty_like(x)
    for i in range(7):
        for j in range(9):
            want[..., i, j] = x[..., max(0, i - r):i + r + 1, max(0, j - r):j + r + 1].mean(dim=(-1, -2))
    assert torch.allclose(got, want, atol=1e-12)


def test_guided_filter_with_a_constant_guide_is_a_box_filter():
    p = torch.rand(1, 1, 12, 10)
    guide = torch.full((1, 3, 12, 10), 0.5)
    # a = 0, b = mean(p): the result is the window mean of the window means
    assert torch.allclose(guided_filter(guide, p, 3, 1e-3), box_mean(box_mean(p, 3), 3), atol=1e-5)


def test_guided_filter_keeps_a_source_that_is_linear_in_the_guide():
    guide = torch.rand(2, 3, 16, 16)
    p = (0.3 * guide[:, 0] - 0.2 * guide[:, 1] + 0.5 * guide[:, 2] + 0.1)[:, None]
    q = guided_filter(guide, p, 2, 1e-8)
    assert torch.allclose(q, p, atol=1e-3)


def _edge_scene(T=2, h=12, w=16, f=4):
    """Low-res disparity with a vertical step that falls between low-res pixels, and RGB whose
    colour edge is at the step's true position at full resolution."""
    H, W = h * f, w * f
    edge = W // 2 + 2  # not on a low-res pixel boundary
    hi = np.where(np.arange(W) < edge, 1.0, 0.25)[None, None, :].repeat(H, 1).repeat(T, 0).astype(np.float32)
    low = hi.reshape(T, h, f, w, f).mean(axis=(2, 4))
    rgb = np.zeros((T, H, W, 3), np.uint8)
    rgb[:, :, :edge] = (200, 60, 40)
    rgb[:, :, edge:] = (30, 90, 210)
    return low, rgb, hi


def test_guided_upsampling_puts_the_edge_back_on_the_colour_edge():
    low, rgb, hi = _edge_scene()
    H, W = hi.shape[1:]
    bil = upsample_bilinear(low, H, W)
    gui = upsample_guided(low, rgb, radius=2, eps=1e-4)
    assert gui.shape == hi.shape and gui.dtype == np.float32
    err_b, err_g = np.abs(bil - hi).mean(), np.abs(gui - hi).mean()
    assert err_g < 0.5 * err_b, (err_g, err_b)


def test_upsample_guided_checks_shapes_and_reports_progress():
    low, rgb, _ = _edge_scene(T=3)
    seen = []
    upsample_guided(low, rgb, radius=2, chunk=2, progress=seen.append)
    assert seen == [2, 3]
    try:
        upsample_guided(low, rgb[:2])
    except ValueError as exc:
        assert "3 frames" in str(exc)
    else:
        raise AssertionError("mismatched frame counts must raise")


def test_joint_bilateral_upsampling_puts_the_edge_back_on_the_colour_edge():
    low, rgb, hi = _edge_scene()
    H, W = hi.shape[1:]
    bil = upsample_bilinear(low, H, W)
    jbu = upsample_joint_bilateral(low, rgb)
    assert jbu.shape == hi.shape and jbu.dtype == np.float32
    err_b, err_j = np.abs(bil - hi).mean(), np.abs(jbu - hi).mean()
    assert err_j < 0.2 * err_b, (err_j, err_b)


def test_joint_bilateral_upsampling_equals_its_definition():
    rng = np.random.default_rng(0)
    T, h, w, f = 1, 5, 6, 3
    low = rng.uniform(0.2, 1.0, (T, h, w)).astype(np.float32)
    rgb = rng.integers(0, 256, (T, h * f, w * f, 3), dtype=np.uint8)
    ss, sr, r = 0.8, 0.2, 2
    got = upsample_joint_bilateral(low, rgb, sigma_spatial=ss, sigma_range=sr, radius=r, gate_tau=None)
    guide = rgb.astype(np.float64) / 255.0
    lowc = guide.reshape(T, h, f, w, f, 3).mean(axis=(2, 4))  # area average
    want = np.empty_like(got)
    for y in range(h * f):
        for x in range(w * f):
            uy, ux = (y + 0.5) / f - 0.5, (x + 0.5) / f - 0.5
            num = den = nums = dens = 0.0
            for qy in range(int(np.floor(uy)) - r + 1, int(np.floor(uy)) + r + 1):
                for qx in range(int(np.floor(ux)) - r + 1, int(np.floor(ux)) + r + 1):
                    cy, cx = min(max(qy, 0), h - 1), min(max(qx, 0), w - 1)
                    ws = np.exp(-((uy - qy) ** 2 + (ux - qx) ** 2) / (2 * ss ** 2))
                    wr = np.exp(-((guide[0, y, x] - lowc[0, cy, cx]) ** 2).sum() / (2 * sr ** 2))
                    num += ws * wr * low[0, cy, cx]
                    den += ws * wr
                    nums += ws * low[0, cy, cx]
                    dens += ws
            fl = 1e-3 * dens
            want[0, y, x] = (num + fl * nums / dens) / (den + fl)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # a convex combination of the predicted values: never outside their range
    assert got.min() >= low.min() - 1e-6 and got.max() <= low.max() + 1e-6


def test_joint_bilateral_upsampling_checks_its_arguments_and_reports_progress():
    low, rgb, _ = _edge_scene(T=3)
    seen = []
    upsample_joint_bilateral(low, rgb, chunk=2, progress=seen.append)
    assert seen == [2, 3]
    with pytest.raises(ValueError, match="3 frames"):
        upsample_joint_bilateral(low, rgb[:2])
    with pytest.raises(ValueError, match="sigma_range"):
        upsample_joint_bilateral(low, rgb, sigma_range=0)
    with pytest.raises(ValueError, match="gate_tau"):
        upsample_joint_bilateral(low, rgb, gate_tau=0)


def test_edge_gate_equals_its_definition_and_ignores_the_affine_ambiguity():
    rng = np.random.default_rng(1)
    low = rng.uniform(0.2, 1.0, (2, 6, 7)).astype(np.float64)
    tau = 0.3
    got = edge_gate(torch.from_numpy(low), tau).numpy()
    want = np.empty_like(low)
    for t in range(2):
        spread = np.quantile(low[t], 0.95) - np.quantile(low[t], 0.05)
        for y in range(6):
            for x in range(7):
                win = low[t, max(0, y - 1):y + 2, max(0, x - 1):x + 2]
                want[t, y, x] = 1 / (1 + np.exp(-5.0 * ((win.max() - win.min()) / spread / tau - 1)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # a relative disparity's scale and shift do not change the gate
    np.testing.assert_allclose(edge_gate(torch.from_numpy(3.0 * low + 7.0), tau).numpy(), got, rtol=1e-4, atol=1e-5)


def test_gated_joint_bilateral_blends_the_plain_result_with_bilinear_by_the_gate():
    rng = np.random.default_rng(2)
    T, h, w, f = 2, 6, 8, 4
    low = rng.uniform(0.2, 1.0, (T, h, w)).astype(np.float32)
    low[:, :, :3] = 0.3  # a flat part: the gate closes there
    rgb = rng.integers(0, 256, (T, h * f, w * f, 3), dtype=np.uint8)
    tau = 0.2
    plain = upsample_joint_bilateral(low, rgb, gate_tau=None)
    bil = upsample_bilinear(low, h * f, w * f)
    alpha = edge_gate(torch.from_numpy(low), tau)[:, None]
    alpha = torch.nn.functional.interpolate(alpha, size=(h * f, w * f), mode="bilinear",
                                            align_corners=False)[:, 0].numpy()
    got = upsample_joint_bilateral(low, rgb, gate_tau=tau)
    np.testing.assert_allclose(got, alpha * plain + (1 - alpha) * bil, rtol=1e-5, atol=1e-6)
    # on the flat part (away from its border) the result is the flat value, the texture is not printed
    np.testing.assert_allclose(got[:, :, :4], 0.3, atol=1e-5)


def test_gated_joint_bilateral_still_puts_a_depth_step_on_the_colour_edge():
    low, rgb, hi = _edge_scene()
    H, W = hi.shape[1:]
    err_b = np.abs(upsample_bilinear(low, H, W) - hi).mean()
    err_g = np.abs(upsample_joint_bilateral(low, rgb) - hi).mean()  # the default: gated
    assert err_g < 0.3 * err_b, (err_g, err_b)
