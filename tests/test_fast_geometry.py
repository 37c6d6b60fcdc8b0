"""The ``fast`` preset's geometry guidance: optimisation on a coarser grid (``geometry.resolution_factor``),
the coarse problem's camera, and cache keys that stay valid for configurations written before the field."""
import numpy as np
import pytest
import torch

from depthsync_tasks import geometry as G
from depthsync_tasks.inputs.synthetic import render_scene
from depthsync_tasks.method.config import Config
from depthsync_tasks.method.hashing import stable_hash
from depthsync_tasks.method.losses import optimize_depth, reprojection_loss
from depthsync_tasks.method.losses.objective import coarse_problem
from depthsync_tasks.method.presets import get_preset
from depthsync_tasks.protocols import Tracks

torch.set_num_threads(1)


def test_fast_preset_is_paper_with_a_cheaper_geometry_guidance():
    fast, paper = get_preset("fast"), get_preset("paper")
    assert fast.geometry.resolution_factor == 2 and fast.geometry.iters == 20
    assert fast.geometry.lr == {"-2": 0.04, "-1": 0.08}
    assert fast.geometry.refine_iters == 5 and fast.geometry.refine_lr_factor == 0.25
    # the refinement runs at the paper's own lr
    assert {k: v * fast.geometry.refine_lr_factor for k, v in fast.geometry.lr.items()} == paper.geometry.lr
    assert paper.geometry.resolution_factor == 1 and paper.geometry.iters == 80 and paper.geometry.refine_iters == 0
    # everything else is the paper's
    f, p = fast.to_dict(), paper.to_dict()
    for k in ("resolution_factor", "iters", "lr", "refine_iters", "refine_lr_factor"):
        del f["geometry"][k], p["geometry"][k]
    del f["preset"], p["preset"]
    assert f == p
    assert fast.window_hash() != paper.window_hash()


def test_a_field_at_its_default_leaves_the_hash_of_older_configurations_unchanged():
    cfg = get_preset("paper")
    old = cfg.to_dict()
    # what a configuration looked like before the fields added since (resolution_factor, then poses,
    # then the coarse-to-fine refinement)
    for k in ("resolution_factor", "poses", "refine_iters", "refine_lr_factor"):
        del old["geometry"][k]
    assert cfg.section_hash("geometry") == stable_hash({"geometry": old["geometry"]})
    assert Config.from_dict(old).window_hash() == cfg.window_hash()
    assert cfg.override({"geometry.resolution_factor": 2}).section_hash("geometry") != cfg.section_hash("geometry")
    assert cfg.override({"geometry.poses": "input"}).section_hash("geometry") != cfg.section_hash("geometry")
    assert cfg.override({"geometry.refine_iters": 5}).section_hash("geometry") != cfg.section_hash("geometry")


def test_coarse_problem_keeps_the_camera_geometry():
    T, H, W, f = 3, 12, 16, 2
    K = torch.tensor([[14.0, 0.3, 7.6], [0.0, 13.0, 5.2], [0.0, 0.0, 1.0]])
    depth = torch.rand(T, H, W) + 1.0
    rgb = torch.rand(T, 3, H, W)
    pts = np.random.default_rng(0).uniform(0, 11, (5, T, 2)).astype(np.float32)
    normals = torch.nn.functional.normalize(torch.randn(T, 3, H, W), dim=1)
    d, img, Kc, tr, n = coarse_problem(depth, rgb, K, Tracks(pts, np.ones((5, T), bool)), normals, f)
    assert d.shape == (T, H // f, W // f) and img.shape == (T, 3, H // f, W // f) and n.shape == (T, 3, H // f, W // f)
    torch.testing.assert_close(d[0, 0, 0], depth[0, :2, :2].mean())
    torch.testing.assert_close(n.norm(dim=1), torch.ones(T, H // f, W // f))
    # a 3D point projects to the full-resolution pixel x and to (x + 0.5) / f - 0.5 on the coarse grid
    X = torch.tensor([0.3, -0.2, 2.5], dtype=torch.float64)
    full = K.double() @ X
    coarse = Kc @ X
    np.testing.assert_allclose((coarse[:2] / coarse[2]).numpy(), ((full[:2] / full[2] + 0.5) / f - 0.5).numpy(),
                               rtol=1e-12)
    np.testing.assert_allclose(tr.points, (pts + 0.5) / f - 0.5, rtol=1e-6)


@pytest.fixture(scope="module")
def window():
    sc = render_scene(7, num_frames=8, height=48, width=64)
    gt = torch.from_numpy(sc.depth).float()
    g = torch.Generator().manual_seed(0)
    coarse = torch.randn(8, 1, 2, 3, generator=g)
    err = torch.nn.functional.interpolate(coarse, size=(48, 64), mode="bilinear", align_corners=True)[:, 0]
    noisy = gt * (1.0 + 0.08 * err)
    from depthsync_tasks.tracking import LucasKanadeTracker

    rgb = sc.rgb_float()
    pairs = {}
    for i in range(8):
        for j in range(8):
            if i != j and abs(i - j) <= 3:
                pairs[(i, j)] = G.relative_pose(torch.from_numpy(sc.poses[i]), torch.from_numpy(sc.poses[j]))
    return noisy, rgb, torch.as_tensor(sc.intrinsics).float(), LucasKanadeTracker().track(rgb), pairs, gt


def test_coarse_optimisation_makes_the_full_resolution_depth_more_consistent(window):
    noisy, rgb, K, tracks, pairs, gt = window
    cfg = get_preset("fast").geometry
    out, info = optimize_depth(noisy, rgb, K, tracks, None, cfg, lr=0.08, iters=cfg.iters)
    assert out.shape == noisy.shape and info["resolution_factor"] == 2 and info["coarse_shape"] == [8, 24, 32]
    assert info["poses_found"] > 0 and info["final"]["total"] < info["initial"]["total"]
    # judged at full resolution with the true poses (which the optimisation never saw)
    before = float(reprojection_loss(noisy, K, pairs))
    after = float(reprojection_loss(out, K, pairs))
    assert after < 0.9 * before
    # resolution_factor 1 is the paper's full-resolution optimisation
    full, finfo = optimize_depth(noisy, rgb, K, tracks, None, get_preset("paper").geometry, lr=0.02, iters=3)
    assert "resolution_factor" not in finfo and full.shape == noisy.shape


def test_resolution_factor_must_be_positive(window):
    noisy, rgb, K, tracks, _, _ = window
    cfg = get_preset("fast").geometry
    import dataclasses

    with pytest.raises(ValueError, match="resolution_factor"):
        optimize_depth(noisy, rgb, K, tracks, None, dataclasses.replace(cfg, resolution_factor=0), lr=0.01, iters=1)


def test_report_shows_guidance_per_window_and_the_consistency_columns():
    from depthsync_flows.benchmark import cell_entry
    from depthsync_flows.report import ablation_table, cost_table, length_table

    metrics = {"depth": {"abs_rel": 0.2, "delta1": 0.7, "scale": 1.0,
                         "per_window": {"abs_rel": 0.19, "scales": [1.0, 1.1]}},
               "consistency": {"frame_scale_spread": 0.0421, "disparity_corr": 0.8125},
               "video": {"mfc": {"mfc": 0.013}}}
    cell = cell_entry(metrics, 2)
    assert cell["frame_scale_spread"] == 0.0421 and cell["disparity_corr"] == 0.8125
    res = {"datasets": {"d": {"lengths": [150], "presets": {
        p: {"lengths": {"150": cell}, "cost": {"frames": 150, "windows": 2, "wall_s": 10.0,
                                             "timing": {"geometry_guidance": g, "scale_guidance": 1.0}}}
        for p, g in (("paper", 30.0), ("fast", 4.0))}}}}
    cost = cost_table(res, "d")
    assert "guidance per window (s)" in cost
    assert "| paper | 150 | 10.0 |" in cost and "| 15.50 |" in cost and "| 2.50 |" in cost
    for table in (length_table(res, "d"), ablation_table(res, "d", 150)):
        assert "frame scale spread" in table and "disparity r" in table and "0.812" in table


def test_coarse_to_fine_refines_at_full_resolution_what_the_coarse_grid_cannot(window):
    import dataclasses

    noisy, rgb, K, tracks, pairs, gt = window
    coarse_cfg = dataclasses.replace(get_preset("fast").geometry, refine_iters=0)
    c2f_cfg = dataclasses.replace(coarse_cfg, refine_iters=6, refine_lr_factor=0.25)
    coarse, cinfo = optimize_depth(noisy, rgb, K, tracks, None, coarse_cfg, lr=0.08, iters=10)
    seen: list[tuple[int, int]] = []
    refined, rinfo = optimize_depth(noisy, rgb, K, tracks, None, c2f_cfg, lr=0.08, iters=10,
                                    progress=lambda i, n: seen.append((i, n)))
    assert "refine" not in cinfo
    r = rinfo["refine"]
    assert r["iters"] == 6 and r["lr"] == pytest.approx(0.02) and r["poses_found"] > 0
    # the refinement starts from the upsampled coarse optimum and lowers the full-resolution objective
    assert r["final"]["total"] < r["initial"]["total"]
    # the coarse part is the same computation as without refinement
    assert rinfo["final"] == cinfo["final"]
    # one progress count over both stages
    assert seen[-1] == (16, 16) and seen[0][1] == 16 and [i for i, _ in seen] == list(range(1, 17))
    # judged with the true poses: at least as consistent as the coarse result
    assert float(reprojection_loss(refined, K, pairs)) <= float(reprojection_loss(coarse, K, pairs))
    assert refined.shape == noisy.shape and float(refined.min()) >= rinfo["min_depth"] - 1e-9
    with pytest.raises(ValueError, match="refine_iters"):
        optimize_depth(noisy, rgb, K, tracks, None, dataclasses.replace(coarse_cfg, refine_iters=-1), lr=0.08, iters=1)


def test_refinement_without_a_coarse_grid_is_refused_not_ignored():
    from depthsync_tasks.method.conflicts import config_conflict

    assert config_conflict(get_preset("fast")) is None and config_conflict(get_preset("paper")) is None
    why = config_conflict(get_preset("paper").override({"geometry.refine_iters": 5}))
    assert why is not None and "geometry.refine_iters=5" in why and "geometry.resolution_factor > 1 (got 1)" in why
