"""The evaluate task: metrics of the stitched prediction against the input's ground truth.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from depthsync_flows.settings import TASK_VERSIONS, RunSettings, key
from depthsync_flows.tasks._common import _cached, _miss, decoded_path, log, open_video, provenance
from depthsync_storage import VideoGroup, layout


# ---------------------------------------------------------------------- evaluate
def evaluate_key(stitch_ref: dict[str, Any], frames_ref: dict[str, Any]) -> str:
    return key("evaluate", TASK_VERSIONS["evaluate"], stitch_ref["key"], frames_ref["content"])


@task(name="evaluate", cache_policy=NO_CACHE)
def evaluate(
    settings: dict[str, Any], video_id: str, frames_ref: dict[str, Any], stitch_ref: dict[str, Any],
    windows: list[tuple[int, int]], tracks_refs: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Metrics of the stitched prediction against the input's ground truth into ``metrics/<key>``:
    AbsRel/delta1 (global and per-window alignment), the frame scale spread and the per-frame
    disparity correlation (``metrics.consistency``) and, with GT poses, MFC and the ATE/RPE of
    poses from the predicted depth and the tracks."""
    from depthsync_tasks.evaluation import metrics as M

    s = RunSettings.from_dict(settings)
    cfg = s.method()
    v = open_video(s.store, video_id)
    k = evaluate_key(stitch_ref, frames_ref)
    path = f"{layout.METRICS}/{k}"
    rec = v.record(path)
    if rec is not None and rec.get("cache_key") == k:
        _cached("evaluate", k)
        return {"key": k, "path": path, "metrics": rec.get("metrics", {}), "cached": True}
    _miss("evaluate", k)
    t0 = time.perf_counter()
    space = stitch_ref["space"]
    pred = v.read(f"{stitch_ref['path']}/{space}")  # [T,H,W]
    # the stitch may cover a prefix of the video (the benchmark's shorter lengths)
    gt = v.read(decoded_path(frames_ref, layout.GT_DEPTH), slice(0, pred.shape[0]))  # [T,H,W] metres
    wins = [tuple(int(a) for a in w) for w in windows]
    result: dict[str, Any] = {"depth": M.evaluate_depth(pred, gt, pred_space=space, windows=wins)}
    try:  # consistency a flat prediction cannot win (MFC can be won by one), beside MFC
        result["consistency"] = M.consistency(pred, gt, pred_space=space)
    except ValueError as exc:  # degenerate input: recorded, the video still completes
        result["consistency"] = {"error": " ".join(str(exc).split())}
    if frames_ref.get("has_gt_poses") and pred.shape[0] >= 3:
        result["video"] = video_metrics(
            v, frames_ref, pred, gt, space, wins, tracks_refs or [], cfg.geometry.pnp_reprojection_error,
            cfg.geometry.pnp_iterations, cfg.geometry.pnp_min_points,
        )
    flat = flatten_metrics(result)
    v.write_group(
        path, {}, cache_key=k,
        attrs={**provenance("evaluate", s, ("model", "tracker", "normals"), cfg.window_hash()),
               "metrics": result, "summary": flat, "stitched": stitch_ref["path"], "preset": cfg.preset,
               "model": s.model["name"], "tracker": s.tracker["name"], "normals": s.normals["name"],
               "frames": int(pred.shape[0]), "windows": [list(w) for w in wins]},
    )
    log().info("evaluate: %s in %.2fs",
               ", ".join(f"{a}={b:.4g}" for a, b in flat.items() if isinstance(b, float) and a.count(".") == 1),
               time.perf_counter() - t0)
    return {"key": k, "path": path, "metrics": result, "cached": False}


def video_metrics(v: VideoGroup, frames_ref, pred, gt, space, windows, tracks_refs, reproj, iters,
                  min_points) -> dict[str, Any]:
    """MFC of the globally aligned depth under GT poses; ATE / RPE of poses from that depth and the
    tracks (PnP-RANSAC per adjacent pair inside each window, the first window holding a pair
    gives it, chained)."""
    from depthsync_tasks.evaluation import metrics as M
    from depthsync_tasks.geometry import chain_relative_poses, relative_poses_pnp
    from depthsync_tasks.protocols import Tracks

    aligned, _ = M.align_disparity_global(pred, gt, None, space, None)
    aligned = np.asarray(aligned, np.float32)
    poses_gt = v.read(decoded_path(frames_ref, layout.GT_POSES), slice(0, pred.shape[0]))
    K = v.read(decoded_path(frames_ref, layout.INTRINSICS))
    out: dict[str, Any] = {}
    try:
        out["mfc"] = M.mfc(aligned, poses_gt, K)
    except ValueError as exc:  # degenerate input: recorded, the video still completes
        out["mfc"] = {"error": " ".join(str(exc).split())}
    T = aligned.shape[0]
    if len(tracks_refs) == len(windows):
        rel = np.tile(np.eye(4), (T - 1, 1, 1))
        have = np.zeros(T - 1, bool)
        for (start, end), ref in zip(windows, tracks_refs):
            if end - start < 2:
                continue
            tr = Tracks(v.read(f"{ref['path']}/points"), v.read(f"{ref['path']}/visible"))
            r, ok = relative_poses_pnp(aligned[start:end], tr, K, reproj, iters, min_points)
            r, ok = np.asarray(r), np.asarray(ok, bool)
            for j in range(end - start - 1):
                if not have[start + j] and ok[j]:
                    rel[start + j], have[start + j] = r[j], True
        poses = np.asarray(chain_relative_poses(rel))
        out["poses"] = {"source": "PnP-RANSAC on tracks and the globally aligned predicted depth, chained",
                        "pairs_found": int(have.sum()), "pairs": int(T - 1)}
        for name, fn in (("ate", M.ate), ("rpe", M.rpe)):
            try:
                out[name] = fn(poses, poses_gt)
            except ValueError as exc:  # e.g. no pose found: the trajectory is a point
                out[name] = {"error": " ".join(str(exc).split())}
    return out


def flatten_metrics(result: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"depth": {"abs_rel": 0.1}}`` -> ``{"depth.abs_rel": 0.1}`` (numbers and strings only)."""
    out: dict[str, Any] = {}
    for name, value in result.items():
        full = f"{prefix}{name}"
        if isinstance(value, dict):
            out.update(flatten_metrics(value, full + "."))
        elif isinstance(value, (bool, np.bool_)):
            out[full] = bool(value)
        elif isinstance(value, (int, float, np.integer, np.floating)):
            out[full] = float(value)
        elif isinstance(value, str):
            out[full] = value
    return out
