"""Thin Prefect tasks: read from the store, call one pure function, write to the store, return a
small reference (a dict of keys and sizes).

The Zarr completion record is the cache (Prefect's own cache policy includes the run id and is
switched off here): each task computes its cache key (``depthsync_flows.settings``), and when the
store already holds a complete result under that key it logs ``cached: <task> <key>`` and
returns at once. Every task can be called without Prefect as ``task.fn(...)``.
"""
from __future__ import annotations

import contextlib
import contextvars
import logging
import time
from typing import Any

import numpy as np
import torch
from depthsync_flows import components
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, fingerprint, key, resolve_resolution
from depthsync_storage import DepthStore, VideoGroup, dumps, layout
from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.exceptions import MissingContextError
from prefect.logging import get_run_logger

from depthsync_tasks import __version__ as TASKS_VERSION

_fallback_log = logging.getLogger("depthsync.flows")

#: normal maps are estimated this many frames at a time (bounded memory on long videos)
NORMALS_BATCH = 32


def log() -> logging.Logger | logging.LoggerAdapter:
    """Prefect's run logger inside a run, the ``depthsync.flows`` logger outside (``task.fn()``)."""
    try:
        return get_run_logger()
    except MissingContextError:
        return _fallback_log


def open_video(store_url: str, video_id: str) -> VideoGroup:
    return DepthStore.open(store_url).video(video_id)


def rgb_float(frames: np.ndarray) -> torch.Tensor:
    """uint8 ``[T,H,W,3]`` (storage) -> float32 ``[T,3,H,W]`` in ``[0,1]``."""
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)


def provenance(task_name: str, settings: RunSettings, uses: tuple[str, ...], config_hash: str | None) -> dict[str, Any]:
    """Attributes recorded beside every result: task, plugins (name, version, package, options)
    and the effective configuration with the hash of the part the task reads."""
    plugins = {}
    for kind in uses:
        spec = settings.spec(kind)
        plugins[kind] = {**spec.identity(), "package": spec.package()}
    out: dict[str, Any] = {"task": task_name, "task_version": TASK_VERSIONS[task_name], "plugins": plugins,
                           "depthsync_version": TASKS_VERSION}
    if config_hash is not None:
        out["config_hash"] = config_hash
        out["config_json"] = dumps(settings.config)
        out["run_settings"] = {"resolution": settings.resolution, "stride": settings.stride,
                               "max_frames": settings.max_frames}
    return out


#: set by :func:`probe`: the cache hits seen so far (the tasks then compute nothing)
_PROBE: contextvars.ContextVar[list[str] | None] = contextvars.ContextVar("depthsync_probe", default=None)


class NotCached(Exception):
    """Raised in :func:`probe` mode by the first task whose result is not in the store."""

    def __init__(self, task_name: str, cache_key: str):
        super().__init__(f"{task_name} {cache_key} is not in the store")
        self.task_name, self.cache_key = task_name, cache_key


@contextlib.contextmanager
def probe():
    """Within this context tasks only answer from the store: a task whose result is not there
    raises :class:`NotCached` instead of computing. Yields the list of "cached: ..." lines."""
    lines: list[str] = []
    token = _PROBE.set(lines)
    try:
        yield lines
    finally:
        _PROBE.reset(token)


def _cached(name: str, cache_key: str, what: str = "") -> None:
    line = f"cached: {name} {cache_key}{f' ({what})' if what else ''}"
    probing = _PROBE.get()
    if probing is not None:
        probing.append(line)
    else:
        log().info("%s", line)


def _miss(name: str, cache_key: str) -> None:
    if _PROBE.get() is not None:
        raise NotCached(name, cache_key)


# ---------------------------------------------------------------------- decode
def decode_key(settings: RunSettings, source: str) -> str:
    # the model's identity stands for its default resolution and resolution multiple, so that a
    # cached decode does not need to build the model
    return key("decode", TASK_VERSIONS["decode"], fingerprint(source), settings.resolution,
               settings.spec("model").identity(), settings.stride, settings.max_frames)


@task(name="decode", cache_policy=NO_CACHE)
def decode_frames(settings: dict[str, Any], source: str, video_id: str) -> dict[str, Any]:
    """Decode the input at processing resolution into ``frames``, ``intrinsics`` and ``gt/*``.

    Processing resolution: the settings' ``[H, W]`` or ``[None, W]`` (keeping the aspect ratio),
    else the model's ``default_resolution``, rounded to the model's ``resolution_multiple``.
    """
    from depthsync_tasks.geometry import default_intrinsics
    from depthsync_tasks.inputs import open_input

    s = RunSettings.from_dict(settings)
    v = open_video(s.store, video_id)
    k = decode_key(s, source)
    rec = v.record(layout.FRAMES)
    if rec is not None and rec.get("cache_key") == k:
        _cached("decode", k, video_id)
        return {**rec["ref"], "cached": True}
    _miss("decode", k)
    t0 = time.perf_counter()
    model = components.load(s.spec("model"))
    model_default, multiple = tuple(model.default_resolution), int(model.resolution_multiple)
    native = None
    if s.resolution is not None and s.resolution[0] is None:
        probe = open_input(source, max_frames=1)
        native = tuple(probe.frames.shape[1:3])
    hw = resolve_resolution(s.resolution, native or model_default, model_default, multiple)
    vi = open_input(source, resolution=hw, stride=s.stride, max_frames=s.max_frames)
    frames = np.asarray(vi.frames, dtype=np.uint8)  # [T,H,W,3]
    T, H, W = frames.shape[:3]
    input_hash = vi.content_hash()
    if vi.intrinsics is not None:
        K = np.asarray(vi.intrinsics, np.float64)
        k_source = "input"
    else:
        K = np.asarray(default_intrinsics(H, W), np.float64)
        k_source = "default: f = (w + h) / 2, principal point (w/2, h/2)"
    v.write_array(layout.INTRINSICS, K, cache_key=k, attrs={"intrinsics_source": k_source})
    has_gt = vi.gt_depth is not None
    if has_gt:
        v.write_array(layout.GT_DEPTH, np.asarray(vi.gt_depth, np.float32), cache_key=k,
                      attrs={"units": "metres", "space": "depth", "invariance": "metric"})
    if vi.gt_poses is not None:
        v.write_array(layout.GT_POSES, np.asarray(vi.gt_poses, np.float64), cache_key=k)
    # what every later key is made of: the decoded content, not the file's fingerprint
    content = key(input_hash, T, H, W, s.stride, s.max_frames)
    ref = {"key": k, "content": content, "input_hash": input_hash, "frames": T, "height": H, "width": W, "has_gt": has_gt,
           "has_gt_poses": vi.gt_poses is not None, "kind": vi.kind, "fps": float(vi.fps or 0.0)}
    attrs = {"source": source, "input_kind": vi.kind, "input_hash": input_hash, "stride": s.stride,
             "max_frames": s.max_frames, "resolution_request": s.resolution, "ref": ref,
             "task": "decode", "task_version": TASK_VERSIONS["decode"]}
    arr = v.create_array(layout.FRAMES, frames.shape, np.uint8, cache_key=k, attrs=attrs)
    arr[...] = frames
    v.finish(layout.FRAMES, k)
    log().info("decode: %s, %d frames at %dx%d (%s) in %.2fs", video_id, T, H, W, vi.kind, time.perf_counter() - t0)
    return {**ref, "cached": False}


# ---------------------------------------------------------------------- normals
def normals_key(settings: RunSettings, frames_ref: dict[str, Any]) -> str:
    return key("normals", TASK_VERSIONS["normals"], frames_ref["content"], settings.spec("normals").identity())


@task(name="normals", cache_policy=NO_CACHE)
def estimate_normals(settings: dict[str, Any], video_id: str, frames_ref: dict[str, Any]) -> dict[str, Any]:
    """Surface normals of every frame with the configured estimator into ``normals/<key>``."""
    s = RunSettings.from_dict(settings)
    v = open_video(s.store, video_id)
    k = normals_key(s, frames_ref)
    path = f"{layout.NORMALS}/{k}"
    rec = v.record(path)
    if rec is not None and rec.get("cache_key") == k:
        _cached("normals", k, s.normals["name"])
        return {"key": k, "path": path, "available": bool(rec.get("available")), "cached": True}
    _miss("normals", k)
    t0 = time.perf_counter()
    est = components.load(s.spec("normals"))
    T, H, W = frames_ref["frames"], frames_ref["height"], frames_ref["width"]
    attrs = provenance("normals", s, ("normals",), None)
    arr = None
    for start in range(0, T, NORMALS_BATCH):
        end = min(T, start + NORMALS_BATCH)
        n = est.estimate(rgb_float(v.read(layout.FRAMES, slice(start, end))))
        if n is None:
            if arr is not None:
                raise RuntimeError(f"normal estimator {s.normals['name']!r} returned None after returning normals")
            v.write_group(path, {}, cache_key=k, attrs={**attrs, "available": False})
            log().info("normals: %s gives none (normal loss off)", s.normals["name"])
            return {"key": k, "path": path, "available": False, "cached": False}
        n = n.detach().float().cpu().numpy()  # [t,3,H,W]
        if n.shape != (end - start, 3, H, W):
            raise ValueError(
                f"normal estimator {s.normals['name']!r} returned shape {n.shape}, expected {(end - start, 3, H, W)}"
            )
        if arr is None:
            arr = v.create_array(path, (T, 3, H, W), np.float32, cache_key=k, attrs={**attrs, "available": True})
        arr[start:end] = n
    v.finish(path, k)
    log().info("normals: %s in %.2fs", s.normals["name"], time.perf_counter() - t0)
    return {"key": k, "path": path, "available": True, "cached": False}


# ---------------------------------------------------------------------- tracks
def tracks_key(settings: RunSettings, frames_ref: dict[str, Any], windows: list[tuple[int, int]]) -> str:
    return key("tracks", TASK_VERSIONS["tracks"], frames_ref["content"], [list(w) for w in windows], settings.spec("tracker").identity())


@task(name="tracks", cache_policy=NO_CACHE)
def track_window(
    settings: dict[str, Any], video_id: str, tracks_set: str, index: int, window: tuple[int, int]
) -> dict[str, Any]:
    """Point tracks through window ``index`` into ``tracks/<key>/w###``."""
    s = RunSettings.from_dict(settings)
    v = open_video(s.store, video_id)
    start, end = int(window[0]), int(window[1])
    k = key(tracks_set, index, start, end)
    path = f"{layout.TRACKS}/{tracks_set}/{layout.window_name(index)}"
    rec = v.record(path)
    if rec is not None and rec.get("cache_key") == k:
        _cached("tracks", k, f"window {index}")
        return {"key": k, "path": path, "points": rec.get("num_points"), "cached": True}
    _miss("tracks", k)
    t0 = time.perf_counter()
    tracker = components.load(s.spec("tracker"))
    tr = tracker.track(rgb_float(v.read(layout.FRAMES, slice(start, end))))
    points = np.asarray(tr.points, np.float32)
    visible = np.asarray(tr.visible, bool)
    seconds = time.perf_counter() - t0
    v.write_group(
        path,
        {"points": points, "visible": visible},
        cache_key=k,
        attrs={**provenance("tracks", s, ("tracker",), None), "start": start, "end": end,
               "num_points": int(points.shape[0]), "seconds": seconds},
    )
    log().info("tracks: window %d frames %d-%d, %d points in %.2fs", index, start, end, points.shape[0], seconds)
    return {"key": k, "path": path, "points": int(points.shape[0]), "cached": False}


# ---------------------------------------------------------------------- windows
def uses_geometry(cfg) -> bool:
    return bool(cfg.geometry.enabled or cfg.post.geometry)


def windows_key(
    settings: RunSettings, frames_ref: dict[str, Any], windows: list[tuple[int, int]], tracks_set: str,
    normals_ref: dict[str, Any],
) -> str:
    cfg = settings.method()
    geo = uses_geometry(cfg)
    return key("windows", TASK_VERSIONS["window"], frames_ref["content"], [list(w) for w in windows], settings.spec("model").identity(),
               cfg.window_hash(), cfg.section_hash("post"),
               tracks_set if geo else None, normals_ref["key"] if geo else None)


def window_key(windows_set: str, index: int, window: tuple[int, int], prev_key: str | None) -> str:
    """Window ``index``'s key: the run's windows key, the window and the previous window's key."""
    return key(windows_set, index, int(window[0]), int(window[1]), prev_key)


def _read_window(v: VideoGroup, path: str):
    from depthsync_tasks.method.sampler import WindowResult

    rec = v.record(path) or {}
    return WindowResult(
        latents=torch.from_numpy(v.read(f"{path}/latents")),
        values=torch.from_numpy(v.read(f"{path}/values")),
        timing=dict(rec.get("timing") or {}),
        info=dict(rec.get("info") or {}),
    )


@task(name="window", cache_policy=NO_CACHE)
def denoise(
    settings: dict[str, Any],
    video_id: str,
    windows_set: str,
    index: int,
    window: tuple[int, int],
    overlap: int,
    prev_key: str | None,
    tracks_ref: dict[str, Any] | None,
    normals_ref: dict[str, Any] | None,
) -> dict[str, Any]:
    """Denoise window ``index`` (after window ``index-1``) into ``windows/<key>/w###``."""
    from depthsync_tasks.method.sampler import denoise_window

    s = RunSettings.from_dict(settings)
    cfg = s.method()
    v = open_video(s.store, video_id)
    start, end = int(window[0]), int(window[1])
    k = window_key(windows_set, index, window, prev_key)
    path = f"{layout.WINDOWS}/{windows_set}/{layout.window_name(index)}"
    rec = v.record(path)
    if rec is not None and rec.get("cache_key") == k:
        _cached("window", k, f"window {index}")
        return {"key": k, "path": path, "timing": rec.get("timing", {}), "cached": True}
    _miss("window", k)
    prev = None
    if index > 0:
        prev_path = f"{layout.WINDOWS}/{windows_set}/{layout.window_name(index - 1)}"
        if not v.is_complete(prev_path, prev_key):
            raise RuntimeError(f"window {index} needs window {index - 1} ({prev_path}, key {prev_key}), which is not complete")
        prev = _read_window(v, prev_path)
    model = components.load(s.spec("model"))
    rgb = rgb_float(v.read(layout.FRAMES, slice(start, end)))  # [T,3,H,W]
    K = torch.from_numpy(v.read(layout.INTRINSICS))
    tracks = normals = None
    if uses_geometry(cfg):
        from depthsync_tasks.protocols import Tracks

        if tracks_ref is not None:
            tracks = Tracks(v.read(f"{tracks_ref['path']}/points"), v.read(f"{tracks_ref['path']}/visible"))
        if normals_ref is not None and normals_ref.get("available"):
            normals = torch.from_numpy(v.read(normals_ref["path"], slice(start, end)))
    seed = int(cfg.sampler.seed) + index
    result = denoise_window(model, rgb, cfg, prev, overlap if prev is not None else 0, K, tracks, normals, seed)
    timing = {kk: float(vv) for kk, vv in result.timing.items()}
    v.write_group(
        path,
        {"latents": result.latents.detach().float().cpu().numpy(), "values": result.values.detach().float().cpu().numpy()},
        cache_key=k,
        attrs={**provenance("window", s, ("model", "tracker", "normals") if uses_geometry(cfg) else ("model",),
                            cfg.window_hash()),
               "start": start, "end": end, "overlap": overlap, "prev_key": prev_key, "seed": seed,
               "timing": timing, "info": result.info, "space": model.output_space, "invariance": model.invariance},
        array_attrs={"values": {"units": f"model space ({model.output_space}, normalised)", "space": model.output_space,
                                "invariance": model.invariance}},
    )
    log().info("window %d frames %d-%d: %s", index, start, end,
               ", ".join(f"{name} {timing.get(name, 0.0):.2f}s" for name in
                         ("condition", "denoiser", "vae", "scale_guidance", "geometry_guidance", "post", "total")))
    return {"key": k, "path": path, "timing": timing, "cached": False}


# ---------------------------------------------------------------------- stitch
def stitch_key(settings: RunSettings, last_window_key: str, windows: list[tuple[int, int]]) -> str:
    g = settings.method().geometry
    return key("stitch", TASK_VERSIONS["stitch"], last_window_key, [list(w) for w in windows],
               g.disparity_shift, g.min_disparity)


@task(name="stitch", cache_policy=NO_CACHE)
def stitch(
    settings: dict[str, Any], video_id: str, windows_set: str, windows: list[tuple[int, int]], last_window_key: str
) -> dict[str, Any]:
    """Blend the windows into the video's values and convert them explicitly to depth."""
    from depthsync_tasks.geometry.alignment import depth_from_disparity
    from depthsync_tasks.method.sampler import stitch_windows

    s = RunSettings.from_dict(settings)
    cfg = s.method()
    v = open_video(s.store, video_id)
    k = stitch_key(s, last_window_key, windows)
    path = f"{layout.STITCHED}/{k}"
    rec = v.record(path)
    if rec is not None and rec.get("cache_key") == k:
        _cached("stitch", k)
        return {"key": k, "path": path, "space": rec.get("space"), "cached": True}
    _miss("stitch", k)
    t0 = time.perf_counter()
    model = components.load(s.spec("model"))
    results = [_read_window(v, f"{layout.WINDOWS}/{windows_set}/{layout.window_name(i)}") for i in range(len(windows))]
    values = stitch_windows(model, results, [tuple(w) for w in windows]).detach().float().cpu().numpy()  # [T,H,W]
    attrs = {**provenance("stitch", s, ("model",), cfg.window_hash()), "windows": [list(w) for w in windows],
             "windows_set": windows_set, "space": model.output_space, "invariance": model.invariance}
    if model.output_space == "disparity":
        shift, min_disp = cfg.geometry.disparity_shift, cfg.geometry.min_disparity
        depth = np.asarray(depth_from_disparity(values, shift=shift, min_disparity=min_disp), np.float32)
        conversion = {
            "function": "depthsync_tasks.geometry.alignment.depth_from_disparity",
            "formula": "depth = 1 / max(disparity + shift, min_disparity * max(disparity))",
            "shift": shift, "min_disparity": min_disp, "max_over": "all frames of the video",
        }
        arrays = {"disparity": values, "depth": depth}
        array_attrs = {
            "disparity": {"units": "relative disparity (model space)", "space": "disparity",
                          "invariance": model.invariance},
            "depth": {"units": "relative depth (1 / disparity units)", "space": "depth",
                      "invariance": "affine in disparity: depth up to the unknown disparity shift (taken as 'shift') and a scale",
                      "conversion": conversion},
        }
    else:
        conversion = None
        arrays = {"depth": values}
        array_attrs = {"depth": {"units": "model depth units", "space": "depth", "invariance": model.invariance}}
    v.write_group(path, arrays, cache_key=k, attrs={**attrs, "conversion": conversion}, array_attrs=array_attrs)
    log().info("stitch: %d windows, %d frames in %.2fs", len(windows), values.shape[0], time.perf_counter() - t0)
    return {"key": k, "path": path, "space": model.output_space, "cached": False}


# ---------------------------------------------------------------------- evaluate
def evaluate_key(stitch_ref: dict[str, Any], frames_ref: dict[str, Any]) -> str:
    return key("evaluate", TASK_VERSIONS["evaluate"], stitch_ref["key"], frames_ref["content"])


@task(name="evaluate", cache_policy=NO_CACHE)
def evaluate(
    settings: dict[str, Any], video_id: str, frames_ref: dict[str, Any], stitch_ref: dict[str, Any],
    windows: list[tuple[int, int]], tracks_refs: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Metrics of the stitched prediction against the input's ground truth into ``metrics/<key>``:
    AbsRel/delta1 (global and per-window alignment) and, with GT poses, MFC and the ATE/RPE of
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
    gt = v.read(layout.GT_DEPTH, slice(0, pred.shape[0]))  # [T,H,W] metres
    wins = [tuple(int(a) for a in w) for w in windows]
    result: dict[str, Any] = {"depth": M.evaluate_depth(pred, gt, pred_space=space, windows=wins)}
    if frames_ref.get("has_gt_poses") and pred.shape[0] >= 3:
        result["video"] = video_metrics(
            v, pred, gt, space, wins, tracks_refs or [], cfg.geometry.pnp_reprojection_error,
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


def video_metrics(v: VideoGroup, pred, gt, space, windows, tracks_refs, reproj, iters, min_points) -> dict[str, Any]:
    """MFC of the globally aligned depth under GT poses; ATE / RPE of poses from that depth and the
    tracks (PnP-RANSAC per adjacent pair inside each window, the first window holding a pair
    gives it, chained)."""
    from depthsync_tasks.evaluation import metrics as M
    from depthsync_tasks.geometry import chain_relative_poses, relative_poses_pnp
    from depthsync_tasks.protocols import Tracks

    aligned, _ = M.align_disparity_global(pred, gt, None, space, None)
    aligned = np.asarray(aligned, np.float32)
    poses_gt = v.read(layout.GT_POSES, slice(0, pred.shape[0]))
    K = v.read(layout.INTRINSICS)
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
