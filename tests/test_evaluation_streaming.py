"""Streaming evaluation (``evaluation.streaming``): the evaluate task's numbers from frame readers,
equal to the in-memory metrics on the whole arrays, with memory flat in video length."""
import time
import tracemalloc

import numpy as np
import pytest
import torch
from scenes_helpers import box_tracks, camera_path, render_box

from depthsync_tasks import geometry as G
from depthsync_tasks.evaluation import metrics as M
from depthsync_tasks.evaluation.alignment import align_disparity_global
from depthsync_tasks.evaluation.poses import ate, rpe
from depthsync_tasks.evaluation.streaming import consistency_streaming, evaluate_streaming

torch.set_num_threads(1)

PNP = (2.0, 200, 12)
RTOL = 1e-9


# ---------------------------------------------------------------------- the in-memory reference
def reference(pred, gt, space, windows, poses_gt=None, K=None, tracks=None, pnp=PNP):
    """What ``flows/tasks/evaluate.py`` computed before it streamed: the metrics functions on the
    whole ``[T,H,W]`` arrays (``evaluate`` and ``video_metrics`` of that version, store reads aside)."""
    err = lambda exc: {"error": " ".join(str(exc).split())}  # noqa: E731
    result = {"depth": M.evaluate_depth(pred, gt, pred_space=space, windows=windows)}
    try:
        result["consistency"] = M.consistency(pred, gt, pred_space=space)
    except ValueError as exc:
        result["consistency"] = err(exc)
    if poses_gt is not None and pred.shape[0] >= 3:
        aligned = np.asarray(align_disparity_global(pred, gt, None, space, None)[0], np.float32)
        out = {}
        try:
            out["mfc"] = M.mfc(aligned, poses_gt, K)
        except ValueError as exc:
            out["mfc"] = err(exc)
        T = aligned.shape[0]
        if tracks is not None and len(tracks) == len(windows):
            rel = np.tile(np.eye(4), (T - 1, 1, 1))
            have = np.zeros(T - 1, bool)
            for (start, end), tr in zip(windows, tracks):
                if end - start < 2:
                    continue
                r, ok = G.relative_poses_pnp(aligned[start:end], tr, K, *pnp)
                r, ok = np.asarray(r), np.asarray(ok, bool)
                for j in range(end - start - 1):
                    if not have[start + j] and ok[j]:
                        rel[start + j], have[start + j] = r[j], True
            poses = np.asarray(G.chain_relative_poses(rel))
            out["poses"] = {"source": "PnP-RANSAC on tracks and the globally aligned predicted depth, chained",
                            "pairs_found": int(have.sum()), "pairs": int(T - 1)}
            for name, fn in (("ate", ate), ("rpe", rpe)):
                try:
                    out[name] = fn(poses, poses_gt)
                except ValueError as exc:
                    out[name] = err(exc)
        result["video"] = out
    return result


def assert_same(a, b, path="result"):
    """Same structure and strings; numbers equal within RTOL (None where None)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), f"{path}: keys {list(b)} != {list(a)}"
        for k in a:
            assert_same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), f"{path}: {b} != {a}"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif a is None or isinstance(a, (str, bool, np.bool_)):
        assert a == b, f"{path}: {b!r} != {a!r}"
    else:
        assert type(a) is type(b) or (np.isscalar(a) and np.isscalar(b)), f"{path}: {type(b)} != {type(a)}"
        np.testing.assert_allclose(b, a, rtol=RTOL, atol=0, err_msg=path)


def readers(pred, gt, log=None):
    """Readers of ``pred`` / ``gt`` ``[T,H,W]`` frames ``[a:b]``; ``log`` collects the ranges read."""
    def read(arr):
        def r(a, b):
            if log is not None:
                log.append((a, b))
            return arr[a:b]
        return r
    return read(pred), read(gt)


# ---------------------------------------------------------------------- a small video with all the cases
H, W = 24, 32
WINDOWS = [(0, 8), (5, 13), (10, 18), (15, 20)]


def video(T=20, space="disparity", constant_window=False, seed=0, windows=WINDOWS, H=H, W=W, tracks=True):
    """Box-room video: GT depth with invalid pixels (0, NaN, a fully invalid frame), a prediction in
    ``space`` with scale drift per window and noise (a few NaN pixels; with ``constant_window``
    frames 15.. constant), float32 as in the store; GT poses, intrinsics and per-window tracks."""
    rng = np.random.default_rng(seed)
    K = G.default_intrinsics(H, W)
    c2w = camera_path(T, seed=seed + 1)
    depth = render_box(c2w, K, H, W)[0]
    t = np.arange(T)[:, None, None]
    disp = (1.0 / depth) * (0.8 + 0.02 * np.sin(t / 3.0)) + 0.05 + 0.02 * rng.standard_normal(depth.shape)
    disp = np.abs(disp) + 1e-3
    if constant_window:
        disp[15:] = 0.4
    pred = (disp if space == "disparity" else 1.0 / disp).astype(np.float32)
    pred[rng.random(pred.shape) < 0.002] = np.nan
    gt = depth.astype(np.float32)
    gt[rng.random(gt.shape) < 0.1] = 0.0
    gt[rng.random(gt.shape) < 0.02] = np.nan
    gt[3] = 0.0  # a frame without ground truth
    trs = [box_tracks(c2w[s:e], K, H, W, n=150, seed=i) for i, (s, e) in enumerate(windows)] if tracks else None
    return pred, gt, c2w.astype(np.float32), K.astype(np.float32), trs


@pytest.mark.parametrize("space", ["disparity", "depth"])
@pytest.mark.parametrize("constant_window", [False, True])
def test_streaming_equals_in_memory(space, constant_window):
    pred, gt, poses, K, trs = video(space=space, constant_window=constant_window)
    T = pred.shape[0]
    ref = reference(pred, gt, space, WINDOWS, poses, K, trs)
    assert ref["video"]["poses"]["pairs_found"] > 0 and "error" not in ref["video"]["mfc"]
    if constant_window:
        assert ref["depth"]["per_window"]["scales"][-1] is None
        assert ref["consistency"]["disparity_corr_flat_frames"] == 5
    assert ref["consistency"]["frame_scales"][3] is None
    for chunk in (1, 7, T + 5):
        log = []
        rp, rg = readers(pred, gt, log)
        got = evaluate_streaming(rp, rg, T, pred_space=space, windows=WINDOWS, chunk=chunk, poses_gt=poses,
                                 K=K, read_tracks=lambda i: trs[i], pnp=PNP)
        assert_same(ref, got)
        assert max(b - a for a, b in log) <= max(chunk, 8)


def test_streaming_without_poses_or_tracks_and_short_videos():
    pred, gt, poses, K, trs = video(tracks=False)
    rp, rg = readers(pred, gt)
    # no GT poses: no video part
    assert_same(reference(pred, gt, "disparity", WINDOWS), evaluate_streaming(rp, rg, 20, windows=WINDOWS, chunk=6))
    # poses without tracks: MFC only
    got = evaluate_streaming(rp, rg, 20, windows=WINDOWS, chunk=6, poses_gt=poses, K=K)
    assert_same(reference(pred, gt, "disparity", WINDOWS, poses, K), got)
    assert list(got["video"]) == ["mfc"]
    # a prefix of the video (the benchmark's shorter lengths); 2 frames: no video part
    for n, wins in ((9, [(0, 8), (5, 9)]), (2, [(0, 2)])):
        rp, rg = readers(pred[:n], gt[:n])
        ref = reference(pred[:n], gt[:n], "disparity", wins, poses[:n], K)
        assert_same(ref, evaluate_streaming(rp, rg, n, windows=wins, chunk=4, poses_gt=poses[:n], K=K))
    # GT poses that do not match the video: recorded errors, as before
    rp, rg = readers(pred, gt)
    trs = [box_tracks(poses[s:e].astype(np.float64), K.astype(np.float64), H, W, n=150, seed=i)
           for i, (s, e) in enumerate(WINDOWS)]
    got = evaluate_streaming(rp, rg, 20, windows=WINDOWS, chunk=6, poses_gt=poses[:19], K=K,
                             read_tracks=lambda i: trs[i])
    assert_same(reference(pred, gt, "disparity", WINDOWS, poses[:19], K, trs), got)
    assert "error" in got["video"]["mfc"] and "error" in got["video"]["ate"]


def test_mfc_over_larger_gaps_carries_frames_across_chunks():
    """max_gap 3 with chunks of 1 and 2 frames: the pairs reach back over several chunks."""
    pred, gt, poses, K, _ = video(tracks=False)
    aligned = np.asarray(align_disparity_global(pred, gt)[0], np.float32)
    ref = M.mfc(aligned, poses, K, max_gap=3)
    assert ref["pairs"] == 19 + 18 + 17
    rp, rg = readers(pred, gt)
    for chunk in (1, 2, 20):
        got = evaluate_streaming(rp, rg, 20, chunk=chunk, poses_gt=poses, K=K, mfc_max_gap=3)
        assert_same(ref, got["video"]["mfc"])


@pytest.mark.parametrize("space", ["disparity", "depth"])
def test_constant_prediction(space):
    """A constant prediction: evaluate_depth (and so the task) raises, with the same message;
    consistency's fallback (aligned to 1 / mean(1 / GT)) streams to the same numbers."""
    _, gt, _, _, _ = video(tracks=False)
    pred = np.full(gt.shape, 0.4 if space == "disparity" else 2.5, np.float32)
    rp, rg = readers(pred, gt)
    with pytest.raises(ValueError) as exc:
        M.evaluate_depth(pred, gt, pred_space=space, windows=WINDOWS)
    with pytest.raises(ValueError) as got:
        evaluate_streaming(rp, rg, 20, pred_space=space, windows=WINDOWS, chunk=7)
    assert str(got.value) == str(exc.value) and "pred is constant" in str(exc.value)
    ref = M.consistency(pred, gt, pred_space=space)
    assert ref["disparity_corr_flat_frames"] >= 15 and ref["disparity_corr"] == 0.0
    for chunk in (1, 7, 64):
        assert_same(ref, consistency_streaming(rp, rg, 20, pred_space=space, chunk=chunk))
    # a varying prediction streams to consistency's numbers too
    pred, gt, _, _, _ = video(space=space, tracks=False)
    rp, rg = readers(pred, gt)
    assert_same(M.consistency(pred, gt, pred_space=space), consistency_streaming(rp, rg, 20, pred_space=space, chunk=3))


def test_degenerate_inputs_raise_as_in_memory():
    pred, gt, _, _, _ = video(tracks=False)
    cases = [
        (pred, np.zeros_like(gt), "disparity", WINDOWS),  # no valid ground truth
        (pred, gt, "inverse", WINDOWS),  # unknown space
        (-np.abs(pred), gt, "depth", WINDOWS),  # depth <= 0
        (pred, gt, "disparity", [(0, 8), (15, 21)]),  # a window past the end
        (pred, gt[..., :11], "disparity", WINDOWS),  # shapes
    ]
    for p, g, space, wins in cases:
        with pytest.raises(ValueError) as exc:
            M.evaluate_depth(p, g, pred_space=space, windows=wins)
        rp, rg = readers(p, g)
        with pytest.raises(ValueError) as got:
            evaluate_streaming(rp, rg, 20, pred_space=space, windows=wins, chunk=7)
        assert str(got.value) == str(exc.value)
        if space != "disparity" or g is not gt:
            with pytest.raises(ValueError) as cons:
                M.consistency(p, g, pred_space=space)
            with pytest.raises(ValueError) as cgot:
                consistency_streaming(rp, rg, 20, pred_space=space, chunk=7)
            assert str(cgot.value) == str(cons.value)


# ---------------------------------------------------------------------- memory
def _long_video(T, H=48, W=64, window=20, overlap=5):
    K = G.default_intrinsics(H, W)
    c2w = camera_path(T, seed=3, step=0.03, turn=0.01)
    depth = render_box(c2w, K, H, W)[0]
    rng = np.random.default_rng(0)
    pred = ((1.0 / depth) * 0.7 + 0.1 + 0.01 * rng.standard_normal(depth.shape)).astype(np.float32)
    gt = depth.astype(np.float32)
    gt[rng.random(gt.shape) < 0.05] = 0.0
    wins = [(s, min(s + window, T)) for s in range(0, T - overlap, window - overlap)]
    trs = [box_tracks(c2w[s:e], K, H, W, n=100, seed=i) for i, (s, e) in enumerate(wins)]
    return pred, gt, c2w.astype(np.float32), K.astype(np.float32), wins, trs


def _peak(T, chunk):
    """Peak traced allocation (numpy reports its buffers to tracemalloc) of one streaming
    evaluation of a T-frame video held outside the trace, and the largest read."""
    pred, gt, poses, K, wins, trs = _long_video(T)
    log = []
    rp, rg = readers(pred, gt, log)
    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        res = evaluate_streaming(rp, rg, T, windows=wins, chunk=chunk, poses_gt=poses, K=K,
                                 read_tracks=lambda i: trs[i])
        seconds = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert res["video"]["poses"]["pairs"] == T - 1 and "error" not in res["video"]["mfc"]
    return peak, max(b - a for a, b in log), seconds


def _peak_in_memory(T):
    """Peak traced allocation of the in-memory reference (the evaluate task before it streamed)."""
    pred, gt, poses, K, wins, trs = _long_video(T)
    tracemalloc.start()
    try:
        reference(pred, gt, "disparity", wins, poses, K, trs)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_memory_is_flat_in_video_length():
    chunk = 16
    _peak(60, chunk)  # warm-up: first-call caches of numpy, torch and OpenCV out of the figures
    p60, r60, s60 = _peak(60, chunk)
    p240, r240, s240 = _peak(240, chunk)
    whole = _peak_in_memory(240)
    print(f"tracemalloc peak: T=60 {p60 / 2**20:.2f} MiB ({s60:.2f}s), T=240 {p240 / 2**20:.2f} MiB ({s240:.2f}s), "
          f"ratio {p240 / p60:.3f}; in-memory T=240 {whole / 2**20:.2f} MiB; largest read {r240} frames")
    assert p240 <= 1.3 * p60
    assert r60 <= 20 and r240 <= 20  # never more than one window (20) or one chunk (16) of frames
    assert p240 < 0.25 * whole
