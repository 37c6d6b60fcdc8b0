"""The evaluate task: metrics of the stitched prediction against the input's ground truth.
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from depthsync_flows.deferred import NO_CACHE, task
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, key
from depthsync_flows.tasks import cache
from depthsync_flows.tasks.runlog import log
from depthsync_flows.tasks.store import decoded_path, made_from, open_video, provenance
from depthsync_storage import VideoGroup, layout

#: frames per read of the streaming evaluation (memory is O(chunk + one window), not O(T))
EVAL_CHUNK = 64


# ---------------------------------------------------------------------- evaluate
def evaluate_key(stitch_ref: dict[str, Any], frames_ref: dict[str, Any], cameras_key: str | None = None) -> str:
    # cameras_key: estimated cameras compared with the ground truth (metrics "cameras"); none, the keys of before
    return key("evaluate", TASK_VERSIONS["evaluate"], stitch_ref["key"], frames_ref["content"],
               *((("cameras", cameras_key),) if cameras_key else ()))


@task(name="evaluate", cache_policy=NO_CACHE)
def evaluate(
    settings: dict[str, Any], video_id: str, frames_ref: dict[str, Any], stitch_ref: dict[str, Any],
    windows: list[tuple[int, int]], tracks_refs: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Metrics of the stitched prediction against the input's ground truth into ``metrics/<key>``:
    AbsRel/delta1 (global and per-window alignment), the frame scale spread and the per-frame
    disparity correlation (``metrics.consistency``) and, with GT poses, MFC and the ATE/RPE of
    poses from the predicted depth and the tracks."""
    s = RunSettings.from_dict(settings)
    cfg = s.method()
    v = open_video(s.store, video_id)
    from depthsync_flows.tasks.cameras import camera_metrics, evaluated_cameras

    cams = evaluated_cameras(s, v, frames_ref)
    k = evaluate_key(stitch_ref, frames_ref, cams["key"] if cams else None)
    path = f"{layout.METRICS}/{k}"
    rec = cache.lookup(v, "evaluate", path, k)
    if rec is not None:
        return {"key": k, "path": path, "metrics": rec.get("metrics", {}), "cached": True}
    t0 = time.perf_counter()
    space = stitch_ref["space"]
    pred_path = f"{stitch_ref['path']}/{space}"  # [T,H,W]
    # the stitch may cover a prefix of the video (the benchmark's shorter lengths)
    T = int(v.shape(pred_path)[0])
    wins = [tuple(int(a) for a in w) for w in windows]
    g = cfg.geometry
    result = streamed_metrics(v, frames_ref, pred_path, T, space, wins, tracks_refs or [], g.pnp_reprojection_error,
                              g.pnp_iterations, g.pnp_min_points)
    metric = metric_in_units(v, stitch_ref["path"], pred_path, frames_ref, T, space, g.min_disparity, result)
    if metric is not None:
        result["metric"] = metric
    if cams is not None:  # the estimated cameras' ATE / RPE against the ground-truth poses
        result["cameras"] = camera_metrics(v, frames_ref, cams, T)
    flat = flatten_metrics(result)
    v.write_group(
        path, {}, cache_key=k,
        attrs={**provenance("evaluate", s, ("model", "tracker", "normals"), cfg.window_hash()),
               "metrics": result, "summary": flat, "stitched": stitch_ref["path"], "preset": cfg.preset,
               "model": s.model["name"], "tracker": s.tracker["name"], "normals": s.normals["name"],
               "frames": T, "windows": [list(w) for w in wins]},
        requires=made_from(frames_ref),
    )
    log().info("evaluate: %s in %.2fs",
               ", ".join(f"{a}={b:.4g}" for a, b in flat.items() if isinstance(b, float) and a.count(".") == 1),
               time.perf_counter() - t0)
    return {"key": k, "path": path, "metrics": result, "cached": False}


def metric_in_units(v: VideoGroup, stitch_path: str, pred_path: str, frames_ref: dict[str, Any], T: int, space: str,
                    min_disparity: float, result: dict[str, Any]) -> dict[str, Any] | None:
    """The errors of a result in its cameras' units (``known-cameras``: ``metric_units``) against the
    ground truth, unaligned and scale-only, beside the affine figures of ``result["depth"]``; None
    when the result claims no units."""
    from depthsync_flows.metric_units import pose_metric
    from depthsync_tasks.evaluation.metric_depth import metric_errors

    pm = pose_metric(v, stitch_path)
    if pm is None:
        return None
    gt_path = decoded_path(frames_ref, layout.GT_DEPTH)
    try:
        errs = metric_errors(lambda a, b: v.read(pred_path, slice(a, b)), lambda a, b: v.read(gt_path, slice(a, b)),
                             T, pm["scale"], pm["shift"], space=space, min_disparity=min_disparity, chunk=EVAL_CHUNK)
    except ValueError as exc:
        return {"error": " ".join(str(exc).split()), "units": pm["said"]}
    depth = result.get("depth") or {}
    spans = pm.get("anchored_frames")
    if spans is not None:  # the frames whose units rest on their own window's cameras, and the others
        own = np.zeros(T, bool)
        for s, e in spans:
            own[int(s):min(int(e), T)] = True
        for name, mask in (("anchored_frames", own), ("other_frames", ~own)):
            if mask.any():
                try:
                    errs[name] = {**metric_errors(lambda a, b: v.read(pred_path, slice(a, b)),
                                                  lambda a, b: v.read(gt_path, slice(a, b)), T, pm["scale"],
                                                  pm["shift"], space=space, min_disparity=min_disparity,
                                                  chunk=EVAL_CHUNK, frames=mask),
                                  "frames": int(mask.sum())}
                except ValueError as exc:  # no valid ground truth in those frames
                    errs[name] = {"error": " ".join(str(exc).split()), "frames": int(mask.sum())}
    return {**errs, "affine": {"abs_rel": depth.get("abs_rel"), "delta1": depth.get("delta1")},
            "units": pm["said"], "unit": pm["unit"], "is_metric": bool(pm["metric"]), "cameras": pm["cameras"],
            "from_frame": pm["from_frame"], "anchored_windows": pm["anchored_windows"], "windows": pm["windows"],
            "anchored_spans": spans}


def streamed_metrics(
    v: VideoGroup, frames_ref: dict[str, Any], pred_path: str, T: int, space: str, windows, tracks_refs,
    reproj, iters, min_points, chunk: int = EVAL_CHUNK,
) -> dict[str, Any]:
    """``evaluation.streaming.evaluate_streaming`` of frames ``[0:T]`` of the prediction at
    ``pred_path`` against the decode's ground truth, read ``chunk`` frames (or one window) at a
    time: the depth metrics, ``consistency`` and, with GT poses and ``T >= 3``, the ``video`` part
    (:func:`video_metrics`)."""
    from depthsync_tasks.evaluation.streaming import evaluate_streaming

    gt_path = decoded_path(frames_ref, layout.GT_DEPTH)  # [T,H,W] metres
    video = {}
    if frames_ref.get("has_gt_poses") and T >= 3:
        video = _video_inputs(v, frames_ref, T, windows, tracks_refs)
    return evaluate_streaming(
        lambda a, b: v.read(pred_path, slice(a, b)), lambda a, b: v.read(gt_path, slice(a, b)), T,
        pred_space=space, windows=windows, chunk=chunk, pnp=(reproj, iters, min_points), **video,
    )


def _video_inputs(v: VideoGroup, frames_ref: dict[str, Any], T: int, windows, tracks_refs) -> dict[str, Any]:
    """GT poses ``[T,4,4]`` and intrinsics of the decode, and a reader of window ``i``'s tracks when
    there is one tracks reference per window."""
    out: dict[str, Any] = {"poses_gt": v.read(decoded_path(frames_ref, layout.GT_POSES), slice(0, T)),
                           "K": v.read(decoded_path(frames_ref, layout.INTRINSICS))}
    if len(tracks_refs) == len(windows):
        from depthsync_tasks.protocols import Tracks

        def read_tracks(i: int) -> Tracks:
            path = tracks_refs[i]["path"]
            return Tracks(v.read(f"{path}/points"), v.read(f"{path}/visible"))

        out["read_tracks"] = read_tracks
    return out


def video_metrics(v: VideoGroup, frames_ref, pred, gt, space, windows, tracks_refs, reproj, iters,
                  min_points) -> dict[str, Any]:
    """MFC of the globally aligned depth under GT poses; ATE / RPE of poses from that depth and the
    tracks (PnP-RANSAC per adjacent pair inside each window, the first window holding a pair
    gives it, chained), for in-memory ``pred`` / ``gt`` ``[T,H,W]`` (the task itself streams from
    the store: :func:`streamed_metrics`)."""
    from depthsync_tasks.evaluation.streaming import evaluate_streaming

    T = int(pred.shape[0])
    video = _video_inputs(v, frames_ref, T, windows, list(tracks_refs))
    res = evaluate_streaming(lambda a, b: pred[a:b], lambda a, b: gt[a:b], T, pred_space=space, windows=windows,
                             pnp=(reproj, iters, min_points), **video)
    return res.get("video", {})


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
