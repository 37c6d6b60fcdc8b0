"""The oracle base model (an instrument for testing the method, not a depth estimator; docs/oracle.md),
and tests of the method that use it: they fail if scale or geometry guidance stops doing its job.

* the posterior of the window's affine map against a Monte-Carlo estimate, and its limits
  ``sigma -> 0`` (the least-squares affine fit of ``z`` on the belief) and ``sigma -> inf`` (the prior);
* the belief's errors: seeded by frame and by window, one ``error`` dial;
* the plugin: the registry's protocol check, frame identification, ``depthsync run --model oracle``;
* the method: on a short synthetic video with the competent oracle (``error=0.1``), scale guidance
  shrinks the spread of the windows' scales and the frames' scale drift against ``baseline``; geometry
  guidance lowers the tracks' 3D reprojection error under the true cameras. Each was run once with its
  guidance disabled and once with its sign flipped (the monkeypatches in ``_flip_scale`` /
  ``_flip_geometry``) and failed; ``test_*_fails_when_flipped`` keep the flipped runs in the suite.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import run_cli

from depthsync_tasks.models.oracle import AffinePrior, BeliefErrors, affine_posterior, belief, disparity_from_gt, \
    posterior_mean_map

torch.set_num_threads(1)


# ---------------------------------------------------------------------- the posterior
def _window(seed=0, n=6):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, generator=g, dtype=torch.float64) * 2 - 1


def test_posterior_mean_matches_monte_carlo_regression():
    """Sample (a, c) from the prior, x = a b + c, z = x + sigma n; the posterior mean is the regression
    of (a, c) on z (linear, the joint is Gaussian): fit it by least squares on the samples and compare."""
    b = _window(1, 6)
    prior = AffinePrior(scale_mean=0.9, shift_mean=0.2, scale_sd=0.3, shift_sd=0.25, corr=0.3)
    sigma = 0.4
    rng = np.random.default_rng(0)
    M = 1_000_000
    theta = rng.multivariate_normal(prior.mean.numpy(), prior.cov.numpy(), size=M)  # [M,2]
    z = theta[:, :1] * b.numpy()[None] + theta[:, 1:] + sigma * rng.standard_normal((M, b.numel()))
    A = np.c_[z, np.ones(M)]
    coef, *_ = np.linalg.lstsq(A, theta, rcond=None)  # E[theta | z] = A coef
    resid = theta - A @ coef
    for k in range(3):
        zq = torch.from_numpy(z[k])
        mean, cov = affine_posterior(zq, b, sigma, prior)
        np.testing.assert_allclose(mean.numpy(), A[k] @ coef, atol=3e-3)
        fit = np.polyfit(b.numpy(), z[k], 1)  # what a wrong (unregularised) answer would give
        assert np.abs(fit - A[k] @ coef).max() > 0.03 and np.abs(prior.mean.numpy() - A[k] @ coef).max() > 0.03
        np.testing.assert_allclose(cov.numpy(), np.cov(resid.T), atol=2e-3)
        x0 = posterior_mean_map(zq, b, sigma, prior)
        np.testing.assert_allclose(x0.numpy(), (A[k] @ coef)[0] * b.numpy() + (A[k] @ coef)[1], atol=5e-3)


def test_posterior_limits():
    b = _window(2, 50)
    z = 1.3 * b - 0.2 + 0.05 * _window(3, 50)
    prior = AffinePrior()
    a_ls, c_ls = np.polyfit(b.numpy(), z.numpy(), 1)
    for sigma in (0.0, 1e-7):
        mean, _ = affine_posterior(z, b, sigma, prior)
        np.testing.assert_allclose(mean.numpy(), [a_ls, c_ls], rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(posterior_mean_map(z, b, sigma, prior).numpy(), a_ls * b.numpy() + c_ls, atol=1e-8)
    for sigma in (1e7, float("inf")):
        mean, cov = affine_posterior(z, b, sigma, prior)
        np.testing.assert_allclose(mean.numpy(), [1.0, 0.0], atol=1e-8)
        np.testing.assert_allclose(cov.numpy(), prior.cov.numpy(), atol=1e-8)
    # in between: shrunk from the fit toward the prior, monotonically in sigma
    a = [float(affine_posterior(z, b, s, prior)[0][0]) for s in (0.01, 0.1, 1.0, 10.0)]
    assert a_ls > a[0] > a[1] > a[2] > a[3] > 1.0, a


def test_posterior_of_a_latent_window_is_shape_preserving():
    b = torch.rand(3, 4, 2, 5, dtype=torch.float64)
    z = 0.8 * b + 0.1 + 0.3 * torch.randn_like(b)
    x0 = posterior_mean_map(z.float(), b, 0.3, AffinePrior())
    assert x0.shape == z.shape and x0.dtype == torch.float32
    with pytest.raises(ValueError, match="one shape"):
        affine_posterior(z[:2], b, 0.3, AffinePrior())


# ---------------------------------------------------------------------- the belief
def _disparity(T=6, H=16, W=24, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    return np.stack([0.3 + 0.02 * t + 0.5 * (yy / H) + 0.1 * rng.random() * (xx / W) for t in range(T)])


def test_belief_without_error_is_the_normalised_truth():
    d = _disparity()
    b = belief(d, list(range(6)), 0, BeliefErrors(error=0.0))
    np.testing.assert_allclose(b, (d - d.min()) / (d.max() - d.min()), atol=1e-6)
    raw = belief(d, list(range(6)), 0, BeliefErrors(error=0.0, normalise=False))
    np.testing.assert_allclose(raw, d, rtol=1e-6)


def test_belief_errors_grow_with_the_dial_and_are_seeded_by_frame_and_window():
    d = _disparity(T=8)
    frames = list(range(10, 18))

    def err(e, **kw):
        b = belief(d, frames, 10, BeliefErrors(error=e, normalise=False, **kw))
        return np.abs(np.log(b / d)).mean()

    assert 0 < err(0.5) < err(1.0) < err(2.0)
    assert np.array_equal(belief(d, frames, 10, BeliefErrors()), belief(d, frames, 10, BeliefErrors()))
    # frames 14..17 seen by two windows (first frames 10 and 14): correlated, not identical errors
    e = BeliefErrors(normalise=False, scale_walk=0.0, field=0.0, noise=0.1)
    in_a = np.log(belief(d[4:], frames[4:], 10, e) / d[4:])
    in_b = np.log(belief(d[4:], frames[4:], 14, e) / d[4:])
    r = np.corrcoef(in_a.ravel(), in_b.ravel())[0, 1]
    assert 0.35 < r < 0.65, r  # shared = 0.5
    full = np.log(belief(d[4:], frames[4:], 10, BeliefErrors(normalise=False, scale_walk=0, field=0, noise=0.1,
                                                             shared=1.0)) / d[4:])
    same = np.log(belief(d[4:], frames[4:], 14, BeliefErrors(normalise=False, scale_walk=0, field=0, noise=0.1,
                                                             shared=1.0)) / d[4:])
    np.testing.assert_allclose(full, same)


def test_scale_walk_wanders_inside_the_window():
    d = _disparity(T=30)
    b = belief(d, list(range(30)), 0, BeliefErrors(normalise=False, scale_walk=0.05, field=0, noise=0))
    log_s = np.log(b / d).mean(axis=(1, 2))
    assert abs(log_s.mean()) < 1e-9  # centred on the window
    assert np.ptp(log_s) > 0.1 and np.allclose(np.log(b / d), log_s[:, None, None], atol=1e-5)


def test_invalid_ground_truth_is_filled():
    depth = np.full((2, 20, 20), 2.0, np.float32)
    depth[0, 5:9, 5:9] = 0
    depth[1] = 0
    disp = disparity_from_gt(depth)
    assert np.isfinite(disp).all()
    np.testing.assert_allclose(disp[0], 0.5, rtol=1e-6)
    assert (disp[1] == 1.0).all()


def test_belief_options_are_checked():
    with pytest.raises(ValueError, match="noise"):
        BeliefErrors(noise=-1)
    with pytest.raises(ValueError, match="shared"):
        BeliefErrors(shared=2)
    with pytest.raises(ValueError, match="walk_memory"):
        BeliefErrors(walk_memory=-1)


def test_stationary_walk_is_bounded_and_a_property_of_the_frame():
    """``walk_memory > 0``: an AR(1) log-scale, stationary standard deviation
    ``scale_walk / sqrt(1 - rho^2)`` however far into the video; with ``shared=1`` a frame's scale error is
    the same in two windows up to the window's constant (which the normalisation removes)."""
    from depthsync_tasks.models.oracle import stationary_walk

    e = BeliefErrors(scale_walk=0.02, walk_memory=10.0, shared=1.0)
    s = stationary_walk(e, list(range(4000)), 0)
    expected = 0.02 / np.sqrt(1 - np.exp(-2 / 10.0))
    assert abs(s[:2000].std() / expected - 1) < 0.2 and abs(s[2000:].std() / expected - 1) < 0.2
    lag = np.corrcoef(s[:-10], s[10:])[0, 1]
    assert abs(lag - np.exp(-1)) < 0.1  # correlation exp(-k / memory) at lag k
    d = _disparity(T=30)
    opts = dict(normalise=False, field=0.0, noise=0.0, scale_walk=0.05, walk_memory=10.0, shared=1.0)
    a = np.log(belief(d, list(range(100, 130)), 100, BeliefErrors(**opts)) / d).mean(axis=(1, 2))
    b = np.log(belief(d[10:], list(range(110, 130)), 110, BeliefErrors(**opts)) / d[10:]).mean(axis=(1, 2))
    assert np.ptp(a) > 0.05 and np.ptp(a[10:] - b) < 1e-5
    c = np.log(belief(d[10:], list(range(110, 130)), 110, BeliefErrors(**{**opts, "shared": 0.5})) / d[10:])
    assert np.ptp(a[10:] - c.mean(axis=(1, 2))) > 0.01  # shared < 1: the two windows disagree beyond a constant


def test_setting_fixes_the_magnitudes(clip):
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.models.oracle import SETTINGS

    m = OracleDepthModel(frames=clip.rgb, gt_depth=clip.depth, setting="depthcrafter", error=0.5)
    cal = SETTINGS["depthcrafter"]
    assert m.errors.error == 0.5 and m.errors.field == cal["field"] and m.errors.shared == cal["shared"]
    assert m.errors.walk_memory == cal["walk_memory"] and m.prior.scale_sd == cal["prior_scale"]
    plain = OracleDepthModel(frames=clip.rgb, gt_depth=clip.depth)
    assert (plain.errors.field, plain.errors.shared, plain.errors.walk_memory, plain.prior.scale_sd) == \
        (0.05, 0.5, 0.0, 0.1)  # the defaults, as before settings existed
    with pytest.raises(ValueError, match="setting=depthcrafter fixes"):
        OracleDepthModel(frames=clip.rgb, gt_depth=clip.depth, setting="depthcrafter", field=0.1)
    with pytest.raises(ValueError, match="expected one of depthcrafter"):
        OracleDepthModel(frames=clip.rgb, gt_depth=clip.depth, setting="marigold")


# ---------------------------------------------------------------------- the plugin
@pytest.fixture(scope="module")
def clip():
    from depthsync_tasks.inputs.synthetic import render_scene

    return render_scene(seed=3, num_frames=40, height=64, width=96)


def test_registry_builds_and_checks_it(scene_folder):
    from depthsync_plugins import builtin, get_registry
    from depthsync_plugins.builtin import oracle

    reg = get_registry()
    entry = reg.get("model", "oracle")
    assert entry.version == oracle.ORACLE_VERSION == builtin.ORACLE_VERSION
    assert "not a depth estimator" in entry.registration.description
    model = reg.create("model", "oracle", source=str(scene_folder))  # the protocol check's round trip runs here
    assert (model.output_space, model.invariance) == ("disparity", "affine")
    with pytest.raises(ValueError, match="source=PATH"):
        reg.create("model", "oracle")
    with pytest.raises(ValueError, match="option error"):
        reg.create("model", "oracle", source=str(scene_folder), error="lots")


def test_frames_are_identified_in_the_input(scene_folder):
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.inputs import open_input

    model = OracleDepthModel(source=str(scene_folder))
    vi = open_input(scene_folder, resolution=(48, 48), stride=2)
    rgb = vi.rgb_float()
    assert model.identify(rgb[3:9]) == [6, 8, 10, 12, 14, 16]
    cond = model.encode_condition(rgb[3:9])
    assert cond["frames"] == [6, 8, 10, 12, 14, 16] and cond["belief"].shape == (6, 64, 6, 6)
    with pytest.raises(ValueError, match="no frame of"):
        model.identify(torch.rand(2, 3, 48, 48))


def test_a_run_lands_on_the_truth_up_to_the_windows_affine_map(clip):
    """Denoised from noise, each window is the belief up to an affine map drawn near the prior; with an
    exact belief, per-window alignment recovers the truth."""
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.evaluation import metrics
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.video import run_windows

    model = OracleDepthModel(frames=clip.rgb, gt_depth=clip.depth, error=0.0)
    cfg = get_preset("baseline").override({"window.size": 16, "window.overlap": 6})
    out = run_windows(model, clip.rgb_float(), cfg, intrinsics=clip.intrinsics)
    for (s, e), r in zip(out.windows, out.results):
        ev = metrics.evaluate_depth(r.values.numpy(), clip.depth[s:e])
        assert ev["abs_rel"] < 2e-3, ev["abs_rel"]


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["baseline", "paper"])
def test_depthsync_run_with_the_oracle(tmp_path, cli_env, scene_folder, preset):
    args = ["run", str(scene_folder), "--model", "oracle", "--model-option", f"source={scene_folder}",
            "--preset", preset, "--store", str(tmp_path / "s.zarr"), "--resolution", "64x64",
            "--window", "12", "--overlap", "4", "--json"]
    r = run_cli(args, cli_env)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["windows"] == 3 and out["metrics"]["depth.abs_rel"] < 0.2, out["metrics"]


@pytest.mark.slow
def test_depthsync_run_with_the_frozen_setting(tmp_path, cli_env, scene_folder):
    args = ["run", str(scene_folder), "--model", "oracle", "--model-option", f"source={scene_folder}",
            "--model-option", "setting=depthcrafter", "--preset", "baseline", "--store", str(tmp_path / "s.zarr"),
            "--resolution", "64x64", "--window", "12", "--overlap", "4", "--json"]
    r = run_cli(args, cli_env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["metrics"]["depth.abs_rel"] < 0.3
    bad = run_cli([a.replace("setting=depthcrafter", "setting=marigold") for a in args], cli_env)
    assert bad.returncode == 2 and "expected one of depthcrafter" in bad.stderr, bad.stderr[-2000:]
    assert "Traceback" not in bad.stderr


# ---------------------------------------------------------------------- the method, with a competent oracle
def _window_scale_spread(out, depth) -> float:
    """Std over windows of the log of each window's least-squares scale (scale and shift of its final
    values to the true disparity): 0 when every window is on one scale."""
    logs = []
    for (s, e), r in zip(out.windows, out.results):
        v, g = r.values.numpy().ravel(), 1.0 / depth[s:e].ravel()
        (a, _), *_ = np.linalg.lstsq(np.c_[v, np.ones_like(v)], g, rcond=None)
        logs.append(np.log(a))
    return float(np.std(logs))


def _scale_run(clip, preset, **changes):
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.evaluation import metrics
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.video import run_windows

    model = OracleDepthModel(frames=clip.rgb, gt_depth=clip.depth, error=0.1)
    cfg = get_preset(preset).override({"window.size": 16, "window.overlap": 6, "scale.lr_mode": "contraction",
                                       **changes})
    out = run_windows(model, clip.rgb_float(), cfg, intrinsics=clip.intrinsics)
    drift = metrics.consistency(out.values.numpy(), clip.depth)["frame_scale_spread"]
    return _window_scale_spread(out, clip.depth), drift


def _flip_scale(monkeypatch):
    """Scale guidance pushed away from the aligned target instead of toward it (the target reflected)."""
    from depthsync_tasks.method import guidance

    real = guidance.scale_target

    def reflected(model, x0_hat, *a, **k):
        t = real(model, x0_hat, *a, **k)
        t.latents = 2 * x0_hat - t.latents
        return t

    monkeypatch.setattr(guidance, "scale_target", reflected)


def _scale_guidance_works(clip) -> tuple[bool, dict]:
    base = _scale_run(clip, "baseline")
    paper_stop = _scale_run(clip, "scale")
    relative = _scale_run(clip, "scale", **{"scale.early_stop_mode": "relative"})
    # measured (seed 3, 40 frames, windows 16/6): spread 0.078 -> 0.035 (paper's stop) -> 0.0015 (relative);
    # drift 0.0115 -> 0.0044 -> 0.0032. Margins: about half the measured effect
    ok = (paper_stop[0] < 0.7 * base[0] and paper_stop[1] < 0.7 * base[1]
          and relative[0] < 0.2 * base[0] and relative[1] < 0.5 * base[1])
    return ok, {"baseline": base, "scale": paper_stop, "scale relative": relative}


def test_scale_guidance_synchronises_the_windows(clip):
    ok, figures = _scale_guidance_works(clip)
    assert ok, figures


def test_scale_guidance_test_fails_when_flipped(clip, monkeypatch):
    _flip_scale(monkeypatch)
    ok, figures = _scale_guidance_works(clip)
    assert not ok, figures


def _track_error(disp, clip, tracks) -> float:
    """Mean relative 3D distance between a track's point lifted in frame i and moved to frame j by the
    true cameras and the same track's point lifted in frame j (pairs up to 3 frames apart), after the
    evaluation's one alignment per video: the tracks' reprojection error, in units of depth."""
    from depthsync_tasks.evaluation import metrics

    ev = metrics.evaluate_depth(disp, clip.depth)
    d = 1.0 / np.clip(ev["scale"] * disp + ev["shift"], 1e-6, None)
    Kinv = np.linalg.inv(clip.intrinsics)
    T, H, W = d.shape
    P, V = tracks.points, tracks.visible
    errs = []

    def lift(t, xy):
        px = np.clip(np.round(xy).astype(int), 0, [W - 1, H - 1])
        return np.c_[xy, np.ones(len(xy))] @ Kinv.T * d[t][px[:, 1], px[:, 0]][:, None]

    for i in range(T - 1):
        for j in range(i + 1, min(i + 4, T)):
            sel = V[:, i] & V[:, j]
            M = np.linalg.inv(clip.poses[j]) @ clip.poses[i]
            Xi = lift(i, P[sel, i]) @ M[:3, :3].T + M[:3, 3]
            Xj = lift(j, P[sel, j])
            errs.append(np.linalg.norm(Xi - Xj, axis=1) / np.linalg.norm(Xj, axis=1))
    return float(np.mean(np.concatenate(errs)))


@pytest.fixture(scope="module")
def short_window():
    from depthsync_tasks.inputs.synthetic import render_scene
    from depthsync_tasks.protocols import Tracks
    from depthsync_tasks.tracking.exact import exact_tracks

    sc = render_scene(seed=5, num_frames=10, height=48, width=64)
    pts, vis = exact_tracks(sc, 0, 10, 0.0)
    return sc, Tracks(pts.astype(np.float32), vis)


def _geometry_run(short_window, preset) -> float:
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.video import run_windows

    sc, tracks = short_window
    model = OracleDepthModel(frames=sc.rgb, gt_depth=sc.depth, error=0.5)
    cfg = get_preset(preset).override({"window.size": 10, "window.overlap": 2})
    out = run_windows(model, sc.rgb_float(), cfg, intrinsics=sc.intrinsics, tracks=[tracks])
    return _track_error(out.values.numpy(), sc, tracks)


def _flip_geometry(monkeypatch):
    """Geometry guidance's correction reversed: the values moved away from the optimised ones."""
    from depthsync_tasks.method import guidance

    real = guidance.optimize_values

    def reversed_step(values, *a, **k):
        out, info = real(values, *a, **k)
        return (2 * values - out).clamp_min(1e-4), info

    monkeypatch.setattr(guidance, "optimize_values", reversed_step)


def test_geometry_guidance_lowers_the_tracks_reprojection_error(short_window):
    base, geo = _geometry_run(short_window, "baseline"), _geometry_run(short_window, "geometry")
    assert geo < 0.5 * base, (base, geo)  # measured: 0.026 -> 0.0071


def test_geometry_guidance_test_fails_when_flipped(short_window, monkeypatch):
    base = _geometry_run(short_window, "baseline")
    _flip_geometry(monkeypatch)
    geo = _geometry_run(short_window, "geometry")
    assert not geo < 0.5 * base, (base, geo)


# ---------------------------------------------------------------------- the early stop (docs/oracle.md, lead 1)
class _Latent:
    def __init__(self, channels, scale, stated=None):
        self.latent_channels, self.latent_scale = channels, scale
        if stated is not None:
            self.paper_latent = stated


def test_relative_early_stop_does_not_depend_on_the_latents_units():
    """The relative stop ends after the same number of iterations however the latent is scaled; the
    paper's absolute stop does not."""
    from depthsync_tasks.method import guidance
    from depthsync_tasks.method.config import ScaleGuidanceConfig

    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(4, 16, 6, 8, generator=g)
    target = x0 + 0.05 * torch.randn(4, 16, 6, 8, generator=g)
    model = _Latent(16, 4)

    def iters(cfg, unit):
        _, thr = guidance.early_stop_threshold(cfg, model, x0 * unit, target * unit)
        lr = 0.2 * x0.numel() / guidance.forward_guidance_factor(0.5)  # each iteration: residual x 0.6
        _, info = guidance.scale_guidance_closed_form(x0 * unit, target * unit, 0.5, lr, 1000, 1.0, 100, thr)
        return info["iters"]

    rel = ScaleGuidanceConfig(early_stop_mode="relative", early_stop_ratio=1e-4)
    assert iters(rel, 1.0) == iters(rel, 10.0) == iters(rel, 0.1) == 10  # 0.6^(2k) < 1e-4 from k = 10
    absolute = ScaleGuidanceConfig()
    assert iters(absolute, 0.1) < iters(absolute, 1.0) < iters(absolute, 10.0)


def test_auto_early_stop_keeps_the_paper_figure_in_the_papers_latent():
    from depthsync_tasks.method import guidance
    from depthsync_tasks.method.config import ScaleGuidanceConfig

    x0, target = torch.zeros(2, 4, 2, 2), torch.ones(2, 4, 2, 2)
    auto = ScaleGuidanceConfig(early_stop_mode="auto")
    assert guidance.early_stop_threshold(auto, _Latent(4, 8), x0, target) == ("absolute", 5e-4)
    assert guidance.early_stop_threshold(auto, _Latent(64, 8), x0, target) == ("relative", pytest.approx(1e-4))
    assert guidance.early_stop_threshold(auto, _Latent(4, 8, stated=False), x0, target)[0] == "relative"
    assert guidance.paper_latent(_Latent(64, 8, stated=True))
