"""evaluation.scale_chain: the overlap's relative scale against the ground truth's."""
from __future__ import annotations

import numpy as np

from depthsync_tasks.evaluation import scale_chain


def _windows(gt_disp, affine, size=8, stride=6, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    out, k = [], 0
    for s in range(0, gt_disp.shape[0] - size + 1, stride):
        a, b = affine(k)
        v = (gt_disp[s : s + size] - b) / a + noise * rng.standard_normal(gt_disp[s : s + size].shape)
        out.append((s, s + size, v.astype(np.float32)))
        k += 1
    return out


def test_exact_affine_windows_give_the_true_relative_scales():
    rng = np.random.default_rng(1)
    depth = rng.uniform(1.0, 5.0, (32, 12, 16)).astype(np.float32)
    wins = _windows(1.0 / depth, lambda k: (1.5 ** k, 0.1 * k))
    res = scale_chain.analyse_windows(wins, depth)
    assert len(res["pairs"]) == len(wins) - 1
    for p in res["pairs"]:
        assert abs(p["true_scale"] - 1.5) < 1e-4 and abs(p["corr"] - 1) < 1e-5
        assert abs(p["lstsq_log_error"]) < 1e-4 and abs(p["symmetric_log_error"]) < 1e-4
    assert abs(res["lstsq_chain_final"]) < 1e-3


def test_noisy_windows_shrink_the_least_squares_scale_and_the_chain_compounds():
    rng = np.random.default_rng(2)
    depth = rng.uniform(1.0, 5.0, (62, 12, 16)).astype(np.float32)
    disp = 1.0 / depth
    wins = _windows(disp, lambda k: (1.0, 0.0), noise=0.5 * disp.std(), seed=3)
    res = scale_chain.analyse_windows(wins, depth)
    # regression dilution: least squares scales below the truth, every pair; the symmetric fit is not biased
    assert all(p["lstsq_log_error"] < -0.05 for p in res["pairs"])
    assert res["lstsq_median_abs_log_error"] > 2 * res["symmetric_median_abs_log_error"]
    assert res["lstsq_chain_final"] < -0.05 * len(res["pairs"])
