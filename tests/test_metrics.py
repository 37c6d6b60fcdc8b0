"""Metrics: alignment as a named step, AbsRel/delta1, per-window alignment, MFC, ATE, RPE."""
import json

import numpy as np
import pytest
import torch
from scenes_helpers import _rot, camera_path, render_box, scene_tracks

from depthsync_tasks import geometry as G
from depthsync_tasks.evaluation.alignment import align_disparity_global
from depthsync_tasks.evaluation.metrics import abs_rel, delta1, evaluate_depth, mfc
from depthsync_tasks.evaluation.poses import Statistic, ate, poses_from_depth, rpe

torch.set_num_threads(1)


def gt_depth(T=6, H=10, W=12, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0.5, 8.0, (T, H, W))


# ---------------------------------------------------------------------- depth metrics
def test_abs_rel_and_delta1_hand_computed():
    pred = np.array([1.0, 2.0, 1.2, 0.5])
    gt = np.array([1.0, 1.0, 1.0, 1.0])
    assert abs_rel(pred, gt) == pytest.approx((0 + 1 + 0.2 + 0.5) / 4)
    assert delta1(pred, gt) == pytest.approx(0.5)  # 1.0 and 1.2 are within 1.25; 2.0 and 0.5 are not
    gt_holes = np.array([1.0, 0.0, np.nan, 1.0])  # invalid GT pixels are left out
    assert abs_rel(pred, gt_holes) == pytest.approx(0.25)


def test_global_alignment_recovers_affine_disparity():
    gt = gt_depth()
    pred = 0.37 / gt + 0.05  # affine-invariant disparity
    depth, params = align_disparity_global(pred, gt)
    np.testing.assert_allclose(depth, gt, rtol=1e-9)
    assert params["alignment"] == "global_disparity_lstsq"
    assert params["scale"] == pytest.approx(1 / 0.37) and params["shift"] == pytest.approx(-0.05 / 0.37)
    # a depth-space prediction is inverted first
    depth2, _ = align_disparity_global(1.0 / pred, gt, pred_space="depth")
    np.testing.assert_allclose(depth2, gt, rtol=1e-9)


def test_global_alignment_clips_to_max_depth():
    gt = gt_depth()
    pred = 1.0 / gt
    pred[0, 0, 0] = -1.0  # aligned disparity <= 0 would be infinite depth
    depth, params = align_disparity_global(pred, gt, max_depth=10.0)
    assert params["max_depth"] == 10.0
    assert depth.max() <= 10.0 and depth.min() >= 1e-3 and depth[0, 0, 0] == 10.0


def test_evaluate_depth_global_and_per_window_alignment():
    gt = gt_depth(T=8)
    pred = 1.0 / gt
    pred[4:] *= 2.0  # the second window's scale drifted
    windows = [(0, 4), (4, 8)]
    res = evaluate_depth(torch.tensor(pred), gt, windows=windows)
    json.dumps(res)
    assert res["alignment"] == "global_disparity_lstsq" and res["pred_space"] == "disparity"
    assert res["abs_rel"] > 0.05 and res["delta1"] < 0.99
    pw = res["per_window"]
    assert pw["alignment"] == "per_window_disparity_lstsq" and pw["windows"] == [[0, 4], [4, 8]]
    assert pw["abs_rel"] == pytest.approx(0.0, abs=1e-9) and pw["delta1"] == 1.0
    assert pw["scales"][0] == pytest.approx(2.0 * pw["scales"][1])  # the drift is in the fitted scales
    assert "abs_rel" in res["units"] and "delta1" in res["units"]
    perfect = evaluate_depth(1.0 / gt, gt)
    assert perfect["abs_rel"] == pytest.approx(0.0, abs=1e-12) and perfect["delta1"] == 1.0
    assert "per_window" not in perfect


def test_evaluate_depth_degenerate_inputs_raise():
    gt = gt_depth()
    with pytest.raises(ValueError, match="pred is constant over the"):
        evaluate_depth(np.full(gt.shape, 0.3), gt)
    with pytest.raises(ValueError, match="needs at least 2 valid ground-truth pixels, got 0"):
        evaluate_depth(1.0 / gt, np.zeros_like(gt))
    with pytest.raises(ValueError, match=r"pred \(6, 10, 12\) and gt_depth \(6, 10, 11\) must have the same shape"):
        evaluate_depth(1.0 / gt, gt[..., :11])
    with pytest.raises(ValueError, match="pred_space must be 'disparity' or 'depth'"):
        evaluate_depth(1.0 / gt, gt, pred_space="inverse")
    with pytest.raises(ValueError, match=r"windows: \(4, 9\) is not a half-open range inside 0..6"):
        evaluate_depth(1.0 / gt, gt, windows=[(0, 4), (4, 9)])


# ---------------------------------------------------------------------- MFC
def test_mfc_vanishes_for_exact_depth_and_grows_with_inconsistency():
    H, W = 24, 32
    K = G.default_intrinsics(H, W)
    c2w = camera_path(5, seed=1)
    depth = render_box(c2w, K, H, W)[0]
    res = mfc(depth, c2w, K, max_gap=2)
    assert res["pairs"] == 4 + 3 and res["valid_pixels"] > 0.7 * 7 * H * W
    assert res["mfc"] < 1e-4
    assert "relative" in res["units"]["mfc"]
    # frame 2 scaled by 1.1: its pixels differ by ~10 % from what its neighbours see
    bad = depth.copy()
    bad[2] *= 1.1
    worse = mfc(bad, c2w, K, max_gap=1)
    assert 0.02 < worse["mfc"] < 0.1
    # depth at the wrong scale for the GT translations is inconsistent too
    assert mfc(depth * 3.0, c2w, K)["mfc"] > 100 * res["mfc"]


def test_mfc_degenerate_inputs_raise():
    K = G.default_intrinsics(4, 5)
    with pytest.raises(ValueError, match=r"gt_poses must have shape \[T,4,4\] = \(3, 4, 4\)"):
        mfc(np.ones((3, 4, 5)), np.tile(np.eye(4), (2, 1, 1)), K)
    with pytest.raises(ValueError, match="depth_pred_aligned must be positive everywhere"):
        mfc(np.zeros((2, 4, 5)), np.tile(np.eye(4), (2, 1, 1)), K)
    far = np.tile(np.eye(4), (2, 1, 1))
    far[1, 0, 3] = 1e3
    with pytest.raises(ValueError, match="no pixel of any frame pair projects into its neighbour"):
        mfc(np.ones((2, 4, 5)), far, K)


# ---------------------------------------------------------------------- poses
def _similarity(seed):
    rng = np.random.default_rng(seed)
    return float(rng.uniform(0.3, 4.0)), _rot(rng.normal(size=3)), rng.normal(size=3)


def _apply_similarity(c2w, s, R, t):
    out = c2w.copy()
    out[:, :3, :3] = R @ c2w[:, :3, :3]
    out[:, :3, 3] = s * c2w[:, :3, 3] @ R.T + t
    return out


def test_ate_and_rpe_vanish_after_known_similarity():
    gt = camera_path(10, seed=2, step=0.2)
    s, R, t = _similarity(0)
    est = _apply_similarity(gt, s, R, t)
    res = ate(est, gt)
    assert res["ate"] == pytest.approx(0.0, abs=1e-9)
    assert res["alignment"] == "sim3_umeyama" and res["statistic"] == "rmse"
    assert res["scale"] == pytest.approx(1 / s)
    r = rpe(est, gt)
    assert r["rpe_trans"] == pytest.approx(0.0, abs=1e-9) and r["rpe_rot_deg"] == pytest.approx(0.0, abs=1e-5)
    assert r["units"]["rpe_rot_deg"] == "degrees" and r["num_pairs"] == 9


def test_ate_hand_computed_with_translation_noise():
    gt = camera_path(8, seed=3, step=0.3)
    est = gt.copy()
    rng = np.random.default_rng(0)
    est[:, :3, 3] += rng.normal(scale=0.05, size=(8, 3))
    res = ate(est, gt)
    # the Sim(3) fit can only lower the error of the identity alignment
    assert 0.0 < res["ate"] <= np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, 1))) + 1e-12
    assert ate(est, gt, Statistic.MAX)["ate"] >= ate(est, gt, "mean")["ate"]


def test_rpe_rotation_hand_computed():
    gt = camera_path(6, seed=4, step=0.2)
    est = gt.copy()
    est[3, :3, :3] = est[3, :3, :3] @ _rot([0.0, 0.0, np.radians(1.0)])  # 1 degree about its own axis
    r = rpe(est, gt, delta=1, statistic="rmse")
    # pairs (2,3) and (3,4) are off by 1 degree, the other 3 pairs are exact
    assert r["rpe_rot_deg"] == pytest.approx(np.sqrt(2 / 5), rel=1e-6)
    assert rpe(est, gt, delta=1, statistic="max")["rpe_rot_deg"] == pytest.approx(1.0, rel=1e-6)
    # positions are untouched, but pair (3,4)'s motion is now expressed in a turned frame 3:
    # its translation error is |(Rz^T - I) t_34| with t_34 the GT motion in camera 3
    t34 = G.relative_pose(gt[4], gt[3])[:3, 3]
    expected = np.linalg.norm((_rot([0.0, 0.0, np.radians(1.0)]).T - np.eye(3)) @ t34) / np.sqrt(5)
    assert r["rpe_trans"] == pytest.approx(expected, rel=1e-6) and expected > 0


def test_pose_metrics_degenerate_inputs_raise():
    gt = camera_path(5)
    with pytest.raises(ValueError, match="ate: needs at least 3 poses for a similarity alignment, got 2"):
        ate(gt[:2], gt[:2])
    with pytest.raises(ValueError, match="rpe: needs at least 3 poses"):
        rpe(gt[:2], gt[:2])
    with pytest.raises(ValueError, match=r"ate: .*all src points coincide.*\(estimated camera positions\)"):
        ate(np.tile(np.eye(4), (5, 1, 1)), gt)
    with pytest.raises(ValueError, match=r"ate: est \(5, 4, 4\) and gt \(4, 4, 4\) must both be \[T,4,4\]"):
        ate(gt, gt[:4])
    with pytest.raises(ValueError, match=r"rpe: delta must be in 1..4, got 5"):
        rpe(gt, gt, delta=5)


def test_poses_from_depth_on_synthetic_scene_give_small_ate():
    synthetic = pytest.importorskip("depthsync_tasks.inputs.synthetic")
    scene = synthetic.render_scene(1, num_frames=8, height=48, width=64)
    tracks = scene_tracks(scene, 500)
    est, ok = poses_from_depth(scene.depth, tracks, scene.intrinsics)
    assert ok.all() and est.shape == (8, 4, 4)
    np.testing.assert_allclose(est[0], np.eye(4))
    path = np.linalg.norm(np.diff(scene.poses[:, :3, 3], axis=0), axis=1).sum()
    res = ate(est, scene.poses)
    assert res["ate"] < 0.02 * path + 1e-3
    assert res["scale"] == pytest.approx(1.0, abs=0.05)  # metric GT depth gives metric poses


# ---------------------------------------------------------------------- consistency a flat prediction cannot win
def test_frame_scale_spread_and_correlation_on_exact_and_scaled_predictions():
    from depthsync_tasks.evaluation.metrics import consistency, frame_scales

    g = gt_depth(T=6, seed=3)
    exact = consistency(1.0 / g, g)
    assert exact["frame_scale_spread"] < 1e-9 and exact["frame_scale_frames"] == 6
    assert exact["disparity_corr"] == pytest.approx(1.0) and exact["disparity_corr_flat_frames"] == 0
    # any one affine map of the disparity is removed by the global alignment
    assert consistency(3.0 / g + 0.2, g)["frame_scale_spread"] < 1e-9
    # frame i's own scale to GT: depth k_i * GT has disparity 1 / (k_i GT), so s_i = k_i
    k = np.array([1.0, 1.25, 0.8, 1.0, 1.25, 0.8])
    s = frame_scales(g * k[:, None, None], g)
    np.testing.assert_allclose(s, k, rtol=1e-12)
    flicker = consistency(k[:, None, None] / g, g)
    assert flicker["frame_scale_spread"] > 0.1
    assert flicker["disparity_corr"] == pytest.approx(1.0)  # per-frame scale does not change r
    # an anticorrelated prediction stays anticorrelated only if the alignment cannot flip it
    assert consistency(-1.0 / g, g)["disparity_corr"] == pytest.approx(1.0)


def test_constant_prediction_wins_mfc_but_not_the_consistency_measures():
    """A constant disparity scores a far better MFC than a good noisy prediction (MFC rewards flat
    depth); it must lose on the frame scale spread and the disparity correlation."""
    from depthsync_tasks.evaluation.metrics import consistency
    from depthsync_tasks.inputs.synthetic import render_scene

    sc = render_scene(3, num_frames=24, height=48, width=64)
    g = sc.depth.astype(np.float64)
    rng = np.random.default_rng(0)
    noisy = (1.0 / g) * (1.0 + 0.05 * rng.standard_normal(g.shape))  # right scale, 5 % pixel noise
    flat = np.full_like(g, 0.5)
    m_noisy = mfc(align_disparity_global(noisy, g)[0], sc.poses, sc.intrinsics)["mfc"]
    c_flat = consistency(flat, g)  # aligned to the constant 1 / mean(1 / GT)
    m_flat = mfc(np.full_like(g, 1.0 / np.mean(1.0 / g)), sc.poses, sc.intrinsics)["mfc"]
    c_noisy = consistency(noisy, g)
    assert m_flat < 0.2 * m_noisy  # MFC prefers the flat prediction
    assert c_flat["frame_scale_spread"] > 5 * c_noisy["frame_scale_spread"]
    assert c_flat["disparity_corr"] == 0.0 and c_flat["disparity_corr_flat_frames"] == 24
    assert c_noisy["disparity_corr"] > 0.9
    # the constant prediction's scales follow the frames' true disparity level
    levels = np.array([np.sum(1.0 / f) / f.size for f in g])
    np.testing.assert_allclose(c_flat["frame_scales"] / levels, c_flat["frame_scales"][0] / levels[0], rtol=1e-9)
    json.dumps(c_flat)


def test_correlation_leaves_out_frames_with_constant_truth_and_handles_none():
    from depthsync_tasks.evaluation.metrics import consistency

    g = gt_depth(T=4, seed=5)
    g[1] = 2.0  # a frame of constant truth: no correlation defined
    pred = 1.0 / g
    pred[2] = 0.7  # a constant predicted frame: counts 0
    c = consistency(pred, g)
    assert c["disparity_corr_frames"] == 3 and c["disparity_corr_flat_frames"] == 1
    assert c["disparity_corr"] == pytest.approx(2.0 / 3.0)
    one = consistency(1.0 / g[:1], g[:1])
    assert one["frame_scale_spread"] is None and one["disparity_corr"] == pytest.approx(1.0)
    gc = np.full((3, 4, 5), 2.0)
    with pytest.raises(ValueError, match="constant"):
        align_disparity_global(np.full((3, 4, 5), 1.0), gc)
    none = consistency(np.full((3, 4, 5), 1.0), gc)
    assert none["disparity_corr"] is None and none["disparity_corr_frames"] == 0
