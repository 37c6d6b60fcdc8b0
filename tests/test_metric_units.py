"""Depth in the cameras' units (``known-cameras``): the anchoring's map inverted
(``method.metric_units``), its errors unaligned and scale-only (``evaluation.metric_depth``)."""
from __future__ import annotations

import numpy as np
import pytest

from depthsync_tasks.evaluation.metric_depth import converted_depth, far_depth, metric_errors
from depthsync_tasks.method.metric_units import pose_map, pose_units


def _records(a, b, anchored):
    out = []
    for i, ok in enumerate(anchored):
        seen = any(anchored[:i + 1])  # the map exists from the first anchored window on
        out.append({"anchored": ok, "map": [a, b] if seen else None})
    return out


def test_the_map_inverts_the_anchoring_of_every_window():
    a, b = 0.37, 0.12
    wins = [(0, 10), (7, 17), (14, 24)]
    m = pose_map(_records(a, b, [False, True, True]), wins)
    truth = np.random.default_rng(0).uniform(0.2, 2.0, 50)  # disparity in 1/m
    values = a * truth + b  # what an anchored window holds (the model's range)
    np.testing.assert_allclose(m["scale"] * values + m["shift"], truth, rtol=1e-12)
    assert m["anchored_windows"] == 2 and m["windows"] == 3 and m["left_as_predicted"] == [0]
    assert m["from_frame"] == 7  # frames before the first anchored window are the model's range


def test_no_anchored_window_claims_no_units():
    assert pose_map([{"anchored": False, "map": None}, None], [(0, 5), (3, 8)]) is None


@pytest.mark.parametrize("bad,match", [
    ([{"anchored": True, "map": [0.0, 0.0]}], "not a non-zero"),
    ([{"anchored": True, "map": [float("nan"), 0.0]}], "not a non-zero"),
    ([{"anchored": True, "map": [1.0, 0.0]}, {"anchored": True, "map": [2.0, 0.0]}], "window 1's anchoring map"),
])
def test_a_damaged_record_is_an_error_naming_the_window(bad, match):
    with pytest.raises(ValueError, match=match):
        pose_map(bad, [(0, 5), (3, 8)][:len(bad)])


def test_units_by_camera_source():
    assert pose_units("7scenes", "input")["metric"] and pose_units("tum", None)["unit"] == "m"
    assert "assumed" in pose_units("generic", "input")["said"]
    colmap = pose_units("video", "colmap")
    assert not colmap["metric"] and colmap["unit"] is None and "arbitrary" in colmap["said"]


def _video(T=6, H=8, W=10, seed=1):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.8, 4.0, (T, H, W)).astype(np.float32)
    gt[:, 0, 0] = 0  # invalid pixels
    return gt


def test_errors_are_zero_for_depth_in_the_right_units_and_see_a_wrong_scale():
    gt = _video()
    a, b = 0.5, 0.2  # the anchoring's map: values = a / gt + b
    values = np.where(gt > 0, a / np.maximum(gt, 1e-6) + b, 0.0).astype(np.float32)
    read_v = lambda s, e: values[s:e]  # noqa: E731
    read_g = lambda s, e: gt[s:e]  # noqa: E731
    r = metric_errors(read_v, read_g, len(gt), 1 / a, -b / a, chunk=4)
    assert r["unaligned"]["abs_rel"] < 1e-5 and r["unaligned"]["delta1"] == 1.0
    assert abs(r["scale_only"]["scale"] - 1.0) < 1e-5
    # depth 20 % too far: the unaligned error sees it, one scale per video removes it
    r2 = metric_errors(read_v, read_g, len(gt), 1 / a / 1.2, -b / a / 1.2, chunk=5)
    assert r2["unaligned"]["abs_rel"] == pytest.approx(0.2, rel=1e-4)
    assert r2["scale_only"]["abs_rel"] < 1e-5 and r2["scale_only"]["scale"] == pytest.approx(1 / 1.2, rel=1e-5)
    assert r2["valid_pixels"] == int((gt > 0).sum())


def test_chunking_and_subsampling_give_the_same_figures():
    gt = _video(T=9, seed=2)
    rng = np.random.default_rng(3)
    values = (0.4 / np.where(gt > 0, gt, 2.0) * rng.uniform(0.8, 1.2, gt.shape)).astype(np.float32)
    whole = metric_errors(lambda s, e: values[s:e], lambda s, e: gt[s:e], 9, 2.5, 0.0, chunk=9)
    parts = metric_errors(lambda s, e: values[s:e], lambda s, e: gt[s:e], 9, 2.5, 0.0, chunk=2)
    assert whole["unaligned"] == pytest.approx(parts["unaligned"], rel=1e-6)  # float32 sums
    thin = metric_errors(lambda s, e: values[s:e], lambda s, e: gt[s:e], 9, 2.5, 0.0, chunk=4, max_ratios=100)
    assert thin["scale_only"]["scale"] == pytest.approx(whole["scale_only"]["scale"], rel=0.05)
    assert "every" in thin["scale_only"]["scale_from"]


def test_far_clamp_and_conversion():
    assert far_depth(2.0, "disparity", 0.01) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="expected a positive"):
        far_depth(-1.0, "disparity", 0.01)
    d = converted_depth(np.array([-5.0, 0.0, 1.0]), 1.0, 0.0, "disparity", 50.0)
    np.testing.assert_allclose(d, [50.0, 50.0, 1.0])
    with pytest.raises(ValueError, match="no valid pixel"):
        metric_errors(lambda s, e: np.ones((e - s, 2, 2)), lambda s, e: np.zeros((e - s, 2, 2)), 3, 1.0, 0.0)


def test_a_frame_mask_counts_only_those_frames():
    gt = _video(T=8, seed=4)
    values = (0.5 / np.where(gt > 0, gt, 2.0)).astype(np.float32)
    values[4:] *= 2.0  # the second half's depth is half the truth
    read_v, read_g = (lambda s, e: values[s:e]), (lambda s, e: gt[s:e])
    first = np.arange(8) < 4
    good = metric_errors(read_v, read_g, 8, 2.0, 0.0, chunk=3, frames=first)
    bad = metric_errors(read_v, read_g, 8, 2.0, 0.0, chunk=3, frames=~first)
    assert good["unaligned"]["abs_rel"] < 1e-5 and bad["unaligned"]["abs_rel"] == pytest.approx(0.5, rel=1e-4)
    assert good["valid_pixels"] + bad["valid_pixels"] == int((gt > 0).sum())
    with pytest.raises(ValueError, match="bool mask of the 8 frames"):
        metric_errors(read_v, read_g, 8, 2.0, 0.0, frames=np.ones(3, bool))


def test_the_anchored_frames_are_the_anchored_windows_merged():
    m = pose_map(_records(1.0, 0.0, [True, True, False, True]), [(0, 10), (7, 17), (14, 24), (21, 31)])
    assert m["anchored_frames"] == [[0, 17], [21, 31]]
