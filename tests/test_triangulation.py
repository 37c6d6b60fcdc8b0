"""Triangulation of tracks with known cameras and per-frame anchoring of disparity to the points."""
import numpy as np
import pytest
from scenes_helpers import box_tracks, camera_path, render_box

from depthsync_tasks import geometry as G
from depthsync_tasks.geometry.triangulation import anchor_values, triangulate_tracks

H, W, T = 36, 48, 20
K = G.default_intrinsics(H, W)


@pytest.fixture(scope="module")
def room():
    c2w = camera_path(T, seed=3, step=0.08, turn=0.02)
    depth, _ = render_box(c2w, K, H, W)
    tracks = box_tracks(c2w, K, H, W, n=400, seed=2)
    return c2w, np.linalg.inv(c2w), depth, tracks


def _abs_rel_one_alignment(disp, depth):
    A = np.stack([disp.ravel(), np.ones(disp.size)], 1)
    (a, b), *_ = np.linalg.lstsq(A, 1 / depth.ravel(), rcond=None)
    return float(np.mean(np.abs(1 / np.maximum(a * disp + b, 1e-6) - depth) / depth))


def test_exact_tracks_triangulate_to_the_scene_points_and_depths(room):
    c2w, w2c, depth, tr = room
    X, ok = triangulate_tracks(tr.points, tr.visible, K, w2c, min_parallax_deg=1.0)
    assert ok.sum() > 100
    # every kept point projects onto its track, at the true depth of its pixel in frame 0
    vis0 = ok & tr.visible[:, 0]
    z = (X[vis0] @ w2c[0, :3, :3].T + w2c[0, :3, 3])[:, 2]
    xy = tr.points[vis0, 0]
    z_true = G.sample_bilinear(__import__("torch").from_numpy(depth[:1]),
                               __import__("torch").from_numpy(xy.astype(np.float64))[None])[0].numpy()
    assert np.median(np.abs(z - z_true) / z_true) < 0.01
    # world frame and scale follow the cameras: scaling the translations scales the points
    w2c2 = w2c.copy()
    w2c2[:, :3, 3] *= 3.0
    X2, ok2 = triangulate_tracks(tr.points, tr.visible, K, w2c2, min_parallax_deg=1.0)
    np.testing.assert_array_equal(ok2, ok)
    np.testing.assert_allclose(X2[ok], 3.0 * X[ok], rtol=1e-6, atol=1e-9)


def test_bad_tracks_are_rejected(room):
    c2w, w2c, depth, tr = room
    pts = tr.points.astype(np.float64).copy()
    vis = tr.visible.copy()
    rng = np.random.default_rng(0)
    # tracks that jump by 6 pixels half-way (a tracker failure) and tracks seen in too few frames
    jump = np.nonzero(vis.sum(1) == T)[0][:20]
    pts[jump, T // 2 :] += rng.choice([-6.0, 6.0], size=(len(jump), 1, 2))
    few = np.nonzero(vis.sum(1) == T)[0][20:30]
    vis[few, 2:] = False
    X, ok = triangulate_tracks(pts, vis, K, w2c, min_views=3, min_parallax_deg=1.0)
    assert not ok[jump].any() and not ok[few].any()
    assert ok.sum() > 100
    # no baseline: a camera that only rotates gives no parallax, nothing is kept
    still = w2c.copy()
    still[:, :3, 3] = still[:1, :3, 3]
    _, ok_still = triangulate_tracks(pts, vis, K, still, min_parallax_deg=1.0)
    assert not ok_still.any()


def test_anchoring_removes_a_per_frame_scale_drift(room):
    c2w, w2c, depth, tr = room
    X, ok = triangulate_tracks(tr.points, tr.visible, K, w2c, min_parallax_deg=1.0)
    true_disp = 1.0 / depth
    # a prediction that is exact per frame but whose scale and shift wander from frame to frame
    rng = np.random.default_rng(5)
    s = rng.uniform(0.5, 3.0, T)[:, None, None]
    b = rng.uniform(0.0, 0.5, T)[:, None, None] * true_disp.mean()
    drifting = s * true_disp + b
    before = _abs_rel_one_alignment(drifting, depth)
    anchored, info = anchor_values(drifting, tr.points, tr.visible, K, w2c, X, ok)
    after = _abs_rel_one_alignment(anchored, depth)
    assert before > 0.02
    assert after < before / 20, (before, after)
    assert info["anchored_frames"] == T
    assert info["points"].min() >= 8
    # the anchored disparity is in the reconstruction's units: here the true inverse depth
    np.testing.assert_allclose(np.median(anchored / true_disp), 1.0, rtol=0.02)


def test_frames_without_points_interpolate_between_their_neighbours(room):
    c2w, w2c, depth, tr = room
    X, ok = triangulate_tracks(tr.points, tr.visible, K, w2c, min_parallax_deg=1.0)
    vis = tr.visible.copy()
    vis[:, 8:12] = False  # frames 8-11 see no track
    s = np.linspace(1.0, 2.0, T)[:, None, None]
    drifting = s / depth
    anchored, info = anchor_values(drifting, tr.points, vis, K, w2c, X, ok)
    assert info["anchored_frames"] == T - 4
    assert (info["points"][8:12] == 0).all()
    # the linear drift is recovered by the interpolated scales too
    assert _abs_rel_one_alignment(drifting, depth) > 0.01
    assert _abs_rel_one_alignment(anchored, depth) < 0.002


def test_frames_past_the_last_seen_take_a_fit_pooled_over_the_last_fitted_frames(room):
    """``edge_frames``: frames that see no point after the last that does keep a fit pooled over the
    last few fitted frames, not the edge frame's own (which a noisy frame throws off)."""
    c2w, w2c, depth, tr = room
    X, ok = triangulate_tracks(tr.points, tr.visible, K, w2c, min_parallax_deg=1.0)
    vis = tr.visible.copy()
    vis[:, -4:] = False  # the last 4 frames see no track
    pred = 1.0 / depth
    # the last frame that sees points sees 8, and the model is off there (a glitch of one frame)
    seen = np.nonzero(vis[:, -5] & ok)[0]
    vis[seen[8:], -5] = False
    pred[-5] *= 2.5
    pts = tr.points
    tail = slice(T - 4, T)

    def tail_error(anchored):
        return float(np.median(np.abs(anchored[tail] * depth[tail] - 1.0)))

    own, info = anchor_values(pred, pts, vis, K, w2c, X, ok)
    pooled, info6 = anchor_values(pred, pts, vis, K, w2c, X, ok, edge_frames=6)
    assert info["ends"] == [] and len(info6["ends"]) == 2
    assert tail_error(own) > 0.2, tail_error(own)
    assert tail_error(pooled) < 0.05, tail_error(pooled)
    # the frames that see points keep their own fits
    np.testing.assert_allclose(pooled[: T - 4], own[: T - 4])
    np.testing.assert_allclose(info6["scale"][tail], info6["ends"][1][0])


def test_errors_name_the_input(room):
    c2w, w2c, depth, tr = room
    X, ok = triangulate_tracks(tr.points, tr.visible, K, w2c)
    with pytest.raises(ValueError, match=r"points must be \[N,T,2\]"):
        triangulate_tracks(tr.points[..., 0], tr.visible, K, w2c)
    with pytest.raises(ValueError, match=r"visible must be \[N,T\]"):
        triangulate_tracks(tr.points, tr.visible[:, :-1], K, w2c)
    with pytest.raises(ValueError, match=r"points must have T=19 frames"):
        triangulate_tracks(tr.points, tr.visible, K, w2c[:-1])
    with pytest.raises(ValueError, match=r"K \(intrinsics\) must be a finite \[3,3\]"):
        triangulate_tracks(tr.points, tr.visible, np.eye(2), w2c)
    with pytest.raises(ValueError, match="min_views must be >= 2"):
        triangulate_tracks(tr.points, tr.visible, K, w2c, min_views=1)
    with pytest.raises(ValueError, match=r"disparity must be a finite \[T,H,W\]"):
        anchor_values(np.ones((T, H)), tr.points, tr.visible, K, w2c, X, ok)
    with pytest.raises(ValueError, match=r"X must be \[N,3\] and ok \[N\]"):
        anchor_values(1 / depth, tr.points, tr.visible, K, w2c, X[:-1], ok)
    with pytest.raises(ValueError, match="no frame sees a triangulated point"):
        anchor_values(1 / depth, tr.points, tr.visible, K, w2c, X, np.zeros_like(ok))
    few = np.zeros_like(ok)
    few[np.nonzero(ok)[0][:3]] = True
    with pytest.raises(ValueError, match=r"no frame sees 8 triangulated points \(at most 3\)"):
        anchor_values(1 / depth, tr.points, tr.visible, K, w2c, X, few)
