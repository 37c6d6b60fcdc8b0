"""Tests of the OpenCV trackers against exact synthetic correspondences."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch

from depthsync_tasks.inputs.synthetic import render_scene, true_correspondences
from depthsync_tasks.protocols import PointTracker, Tracks
from depthsync_tasks.tracking import (
    DIS_VERSION,
    LK_VERSION,
    DISFlowTracker,
    LucasKanadeTracker,
    endpoint_errors,
)

torch.set_num_threads(1)

T, H, W = 24, 96, 128


@pytest.fixture(scope="module")
def scene():
    return render_scene(0, num_frames=T, height=H, width=W)


@pytest.fixture(scope="module")
def results(scene):
    rgb = scene.rgb_float()
    return {cls.name: cls().track(rgb) for cls in (LucasKanadeTracker, DISFlowTracker)}


TRACKERS = ["lk", "dis"]


def test_protocol_names_and_versions():
    for cls, version in ((LucasKanadeTracker, LK_VERSION), (DISFlowTracker, DIS_VERSION)):
        tr = cls()
        assert isinstance(tr, PointTracker)
        assert tr.version == version and isinstance(version, str)
    assert LucasKanadeTracker.name != DISFlowTracker.name


@pytest.mark.parametrize("name", TRACKERS)
def test_shapes_and_visibility_semantics(results, name):
    tracks = results[name]
    assert isinstance(tracks, Tracks)
    N = tracks.points.shape[0]
    assert tracks.points.shape == (N, T, 2) and tracks.points.dtype == np.float32
    assert tracks.visible.shape == (N, T) and tracks.visible.dtype == bool
    assert N > 40
    assert np.isfinite(tracks.points).all()
    vis = tracks.visible
    assert vis.any(axis=1).all()  # every track is seen at least once
    for k in range(N):
        idx = np.nonzero(vis[k])[0]
        # visible over one contiguous span: seeded, tracked, then lost for good
        assert idx[-1] - idx[0] + 1 == idx.size
        first, last = idx[0], idx[-1]
        # outside the span the nearest known position is held
        assert (tracks.points[k, :first] == tracks.points[k, first]).all()
        assert (tracks.points[k, last + 1:] == tracks.points[k, last]).all()
    p = tracks.points[vis]
    assert (p[:, 0] >= 0).all() and (p[:, 0] <= W - 1).all() and (p[:, 1] >= 0).all() and (p[:, 1] <= H - 1).all()
    # re-seeding: tracks begin after frame 0, so N grows along the video
    first_frames = vis.argmax(axis=1)
    assert (first_frames > 0).any()
    assert (first_frames == 0).sum() < N


@pytest.mark.parametrize("name", TRACKERS)
def test_accuracy_against_true_correspondences(scene, results, name):
    tc = functools.partial(true_correspondences, scene)
    e1 = endpoint_errors(results[name], tc, gap=1)
    e10 = endpoint_errors(results[name], tc, gap=10)
    assert e1.size > 500 and e10.size > 100
    assert np.median(e1) < 1.0
    assert np.percentile(e1, 90) < 2.0
    assert np.median(e10) < 3.0


def test_endpoint_errors_of_exact_tracks_are_zero(scene):
    tc = functools.partial(true_correspondences, scene)
    start = np.stack(np.meshgrid(np.arange(4, W, 16.0), np.arange(4, H, 16.0)), -1).reshape(-1, 2)
    pts = np.zeros((len(start), 2, 2), np.float32)
    vis = np.zeros((len(start), 2), bool)
    for j in range(2):
        pts[:, j], vis[:, j] = tc(0, j, start)
    pts[~vis] = 0
    e = endpoint_errors(Tracks(points=pts, visible=vis), tc, gap=1)
    assert e.size > 10 and e.max() < 1e-3
    # and a shifted track has the shift as its error
    shifted = pts.copy()
    shifted[:, 1] += np.array([3.0, 4.0], np.float32)
    e = endpoint_errors(Tracks(points=shifted, visible=vis), tc, gap=1)
    np.testing.assert_allclose(e, 5.0, atol=1e-3)


@pytest.mark.parametrize("cls", [LucasKanadeTracker, DISFlowTracker])
def test_forward_backward_check_drops_tracks_at_a_cut(cls):
    a = render_scene(1, num_frames=4, height=H, width=W).rgb_float()
    b = render_scene(2, num_frames=4, height=H, width=W).rgb_float()
    tracks = cls().track(torch.cat([a, b]))
    seeded_before = tracks.visible[:, 3]
    assert seeded_before.sum() > 30
    survived = (tracks.visible[:, 3] & tracks.visible[:, 4]).sum()
    assert survived < 0.25 * seeded_before.sum()
    # new tracks are seeded in the new shot
    assert tracks.visible[:, 5].sum() > 30


@pytest.mark.parametrize("cls", [LucasKanadeTracker, DISFlowTracker])
def test_without_reseeding_all_tracks_start_at_frame_zero(scene, cls):
    tracks = cls(reseed=False).track(scene.rgb_float()[:8])
    assert tracks.visible[:, 0].all()
    assert tracks.visible.sum(0)[-1] <= tracks.visible.sum(0)[0]


def test_single_frame_and_max_points(scene):
    rgb = scene.rgb_float()
    tracks = LucasKanadeTracker(max_points=10).track(rgb[:6])
    assert tracks.visible.sum(0).max() <= 10
    one = DISFlowTracker().track(rgb[:1])
    assert one.points.shape[1] == 1 and one.visible.all()


def test_options_and_input_are_validated():
    with pytest.raises(ValueError, match="max_points"):
        LucasKanadeTracker(max_points=0)
    with pytest.raises(ValueError, match="fb_threshold"):
        LucasKanadeTracker(fb_threshold=-1)
    with pytest.raises(ValueError, match="win_size"):
        LucasKanadeTracker(win_size=20)
    with pytest.raises(ValueError, match="preset"):
        DISFlowTracker(preset="slowest")
    with pytest.raises(ValueError, match="grid_spacing"):
        DISFlowTracker(grid_spacing=1.5)
    with pytest.raises(ValueError, match=r"\[T,3,H,W\]"):
        LucasKanadeTracker().track(torch.zeros(4, 64, 64))
    with pytest.raises(ValueError, match="gap"):
        endpoint_errors(Tracks(np.zeros((1, 2, 2), np.float32), np.ones((1, 2), bool)), None, gap=0)
