"""The window task (guided denoising of one window after the previous one) and the stitch task
(blend the windows, convert disparity to depth explicitly).
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from depthsync_flows import components, validate
from depthsync_flows.deferred import NO_CACHE, task
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, key
from depthsync_flows.tasks import cache, incremental
from depthsync_flows.tasks.runlog import log
from depthsync_flows.tasks.store import decoded_path, made_from, open_video, provenance, rgb_float
from depthsync_storage import VideoGroup, layout

if TYPE_CHECKING:  # torch is imported by the steps that compute, not to answer from the store
    import torch


# ---------------------------------------------------------------------- windows
def uses_geometry(cfg) -> bool:
    """Whether the window task reads tracks (and normals): geometry guidance, post geometry, anchoring."""
    return bool(cfg.geometry.enabled or cfg.post.geometry or cfg.post.anchor)


def anchor_poses_missing(cfg, frames_ref: dict[str, Any], video_id: str, estimated: bool = False) -> str | None:
    """The one-line reason ``post.anchor`` cannot run on this video (it has no camera poses and no camera
    estimator gives them (``estimated``), or the configuration contradicts itself: ``config_conflict``), or
    None."""
    from depthsync_tasks.method.conflicts import config_conflict

    why = config_conflict(cfg)
    if why:
        return why
    if cfg.post.anchor and cfg.post.anchor_cameras == "input" and not estimated and not frames_ref.get("has_gt_poses"):
        return (f"video {video_id!r}: post.anchor (preset {cfg.preset!r}) needs the input's camera poses "
                "(the generic folder format's poses.txt, a dataset's poses), and this input has none; estimate "
                "them with --cameras colmap, or read a reconstruction with --cameras file --cameras-option path=PATH")
    return None


def uses_cameras(settings: RunSettings) -> bool:
    """Whether the run has a camera task: its configuration anchors to cameras (``post.anchor`` with
    ``post.anchor_cameras = "input"``) and its estimator is not ``input`` (the decode's poses)."""
    cfg = settings.method()
    return bool(cfg.post.anchor and cfg.post.anchor_cameras == "input" and settings.estimated_cameras())


def windows_key(
    settings: RunSettings, frames_ref: dict[str, Any], windows: list[tuple[int, int]], tracks_set: str,
    normals_ref: dict[str, Any], cameras_ref: dict[str, Any] | None = None,
) -> str:
    cfg = settings.method()
    geo = uses_geometry(cfg)
    odometry: Any = ()
    if cfg.post.anchor and cfg.post.anchor_cameras == "tracks":  # only then: the odometry imports OpenCV and torch
        from depthsync_tasks.geometry.odometry import ODOMETRY_VERSION

        odometry = (("odometry", ODOMETRY_VERSION), "model_scale")
    content: Any = frames_ref["content"]
    plan: Any = [list(w) for w in windows]
    if incremental.is_incremental(frames_ref) and (not geo or incremental.tracks_incremental(settings, frames_ref)):
        # each window's key names the frames up to its end (window_key's content): neither the whole input, nor
        # the plan, nor the normals' key (which names every frame; their estimator does instead)
        content, plan = ("incremental", incremental.SCHEME, frames_ref["static"]), None
        normals_ref = {"key": ("normals", settings.spec("normals").identity())}
    return key("windows", TASK_VERSIONS["window"], content, plan,
               settings.spec("model").identity(), cfg.window_hash(), cfg.section_hash("post"),
               tracks_set if geo else None, normals_ref["key"] if geo else None,
               # "model_scale": since the anchoring records it (what stitch.scale_fusion reads), windows anchored to
               # the tracks' cameras have new keys, so that no cached window without it is found under them
               *odometry,
               # estimated cameras (--cameras other than input): their key; the input's poses add nothing
               *((("cameras", cameras_ref["key"]),) if cameras_ref is not None and uses_cameras(settings) else ()))


def window_key(windows_set: str, index: int, window: tuple[int, int], prev_key: str | None,
               content: str | None = None) -> str:
    """Window ``index``'s key: the run's windows key, the window and the previous window's key (and with
    incremental keys ``content``, the key of the frames up to the window's end: ``incremental.FrameKeys``)."""
    if content is not None:
        return key(windows_set, index, int(window[0]), int(window[1]), prev_key, content)
    return key(windows_set, index, int(window[0]), int(window[1]), prev_key)


def _read_window(v: VideoGroup, path: str):
    import torch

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
    frames_ref: dict[str, Any],
    cameras_ref: dict[str, Any] | None = None,
    content: str | None = None,
) -> dict[str, Any]:
    """Denoise window ``index`` (after window ``index-1``) of the decode ``frames_ref`` into
    ``windows/<key>/w###`` (``cameras_ref``: the cameras task's answer when the run estimates its cameras:
    the anchoring's poses and intrinsics come from it; ``content``: see :func:`window_key`)."""
    s = RunSettings.from_dict(settings)
    cfg = s.method()
    v = open_video(s.store, video_id)
    start, end = int(window[0]), int(window[1])
    if content is None and incremental.is_incremental(frames_ref):  # a caller that did not say: the same key
        content = incremental.window_content(v, frames_ref, cfg, end, cameras_ref is not None and uses_cameras(s))
    k = window_key(windows_set, index, window, prev_key, content)
    path = f"{layout.WINDOWS}/{windows_set}/{layout.window_name(index)}"
    rec = cache.lookup(v, "window", path, k, f"window {index}")
    if rec is not None:
        return {"key": k, "path": path, "timing": rec.get("timing", {}), "cached": True}
    import torch  # the sampler and torch only to compute: a window answered from the store needs neither

    from depthsync_tasks.method.sampler import denoise_window
    from depthsync_tasks.method.windows import WindowInputs

    prev = None
    if index > 0:
        prev_path = f"{layout.WINDOWS}/{windows_set}/{layout.window_name(index - 1)}"
        if not v.is_complete(prev_path, prev_key):
            raise RuntimeError(f"window {index} needs window {index - 1} ({prev_path}, key {prev_key}), "
                               "which is not complete")
        prev = _read_window(v, prev_path)
    model = components.load(s.spec("model"))
    rgb = rgb_float(v.read(decoded_path(frames_ref, layout.FRAMES), slice(start, end)))  # [T,3,H,W]
    K = torch.from_numpy(v.read(decoded_path(frames_ref, layout.INTRINSICS)))
    tracks = normals = None
    if uses_geometry(cfg):
        from depthsync_tasks.protocols import Tracks

        if tracks_ref is not None:
            tracks = Tracks(v.read(f"{tracks_ref['path']}/points"), v.read(f"{tracks_ref['path']}/visible"))
        if normals_ref is not None and normals_ref.get("available"):
            normals = torch.from_numpy(v.read(normals_ref["path"], slice(start, end)))
    poses = None
    estimated = cameras_ref is not None and uses_cameras(s)
    unplaced = False  # an estimated camera for none of the window's frames
    if cfg.post.anchor:
        why = anchor_poses_missing(cfg, frames_ref, video_id, estimated=estimated)
        if why:
            raise ValueError(why)
    if estimated:  # [T,4,4] camera-to-world, NaN where the estimator registered no frame; its K without the input's
        from depthsync_flows.tasks.cameras import read_window_cameras

        poses, K_est = read_window_cameras(v, cameras_ref, start, end)
        K = torch.from_numpy(K_est)
        if not np.isfinite(poses).all(axis=(1, 2)).any():
            # the estimator placed none of the window's frames: the window is the model's prediction with no
            # post step, as under baseline (not the anchoring's "left as predicted", which re-encodes it)
            cfg = cfg.override({"post.anchor": False, "post.geometry": False, "geometry.poses": "pnp"})
            poses, unplaced = None, True
    elif cfg.post.anchor and cfg.post.anchor_cameras == "input":
        poses = v.read(decoded_path(frames_ref, layout.GT_POSES), slice(start, end))  # [T,4,4] camera-to-world
    seed = int(cfg.sampler.seed) + index
    from depthsync_flows import progress

    report = progress.window_callback(index, lambda line: log().info("%s", line))
    with validate.attributed(s.spec("model"), video_id, model):
        inputs = WindowInputs(rgb, overlap=overlap if prev is not None else 0, intrinsics=K, tracks=tracks,
                              normals=normals, poses=poses, seed=seed, start=start)
        result = validate.watched(s.spec("model"), video_id, denoise_window, model, inputs, cfg, prev,
                                  progress=report)
    validate.window(s.spec("model"), video_id, result, model, rgb.shape)
    if unplaced:
        result.info["cameras"] = "no frame of the window registered: left as predicted, not anchored"
    timing = {kk: float(vv) for kk, vv in result.timing.items()}
    v.write_group(
        path,
        {"latents": result.latents.detach().float().cpu().numpy(),
         "values": result.values.detach().float().cpu().numpy()},
        cache_key=k,
        attrs={**provenance("window", s, (("model", "tracker", "normals") if uses_geometry(cfg) else ("model",))
                            + (("cameras",) if estimated else ()), cfg.window_hash()),
               "start": start, "end": end, "overlap": overlap, "prev_key": prev_key, "seed": seed,
               "timing": timing, "info": result.info, "space": model.output_space, "invariance": model.invariance,
               **({"content": content, "decode": frames_ref.get("path")} if content is not None else {})},
        array_attrs={"values": {"units": f"model space ({model.output_space}, normalised)", "space": model.output_space,
                                "invariance": model.invariance}},
        # incremental keys name the frames themselves: the window stays valid past the decode it was read from
        requires=made_from(frames_ref) if content is None else {},
    )
    log().info("window %d frames %d-%d: %s", index, start, end,
               ", ".join(f"{name} {timing.get(name, 0.0):.2f}s" for name in
                         ("condition", "denoiser", "vae", "scale_guidance", "geometry_guidance", "post", "total")))
    return {"key": k, "path": path, "timing": timing, "cached": False}


# ---------------------------------------------------------------------- stitch
def stitch_key(settings: RunSettings, last_window_key: str, windows: list[tuple[int, int]]) -> str:
    cfg = settings.method()
    g = cfg.geometry
    return key("stitch", TASK_VERSIONS["stitch"], last_window_key, [list(w) for w in windows],
               g.disparity_shift, g.min_disparity,
               *((("scale_fusion", cfg.stitch.scale_fusion, cfg.stitch.scale_fusion_order),)
                 if cfg.stitch.scale_fusion > 0 else ()))


#: frames per read of the stitched disparity when writing depth (the second pass)
DEPTH_CHUNK = 32


def _read_latents(v: VideoGroup, path: str) -> torch.Tensor:
    """A window's latents ``[T_k,C,h,w]`` (all the stitch needs of it)."""
    import torch

    return torch.from_numpy(v.read(f"{path}/latents"))


def _stitch_attrs(model, shift: float, min_disp: float) -> tuple[dict[str, Any] | None, dict[str, dict[str, Any]]]:
    """The record's ``conversion`` and the arrays' attributes, by the model's output space."""
    if model.output_space != "disparity":
        return None, {"depth": {"units": "model depth units", "space": "depth", "invariance": model.invariance}}
    conversion = {
        "function": "depthsync_tasks.geometry.alignment.depth_from_disparity",
        "formula": "depth = 1 / max(disparity + shift, min_disparity * max(disparity))",
        "shift": shift, "min_disparity": min_disp, "max_over": "all frames of the video",
    }
    return conversion, {
        "disparity": {"units": "relative disparity (model space)", "space": "disparity",
                      "invariance": model.invariance},
        "depth": {"units": "relative depth (1 / disparity units)", "space": "depth",
                  "invariance": "affine in disparity: depth up to the unknown disparity shift (taken as 'shift') "
                                "and a scale",
                  "conversion": conversion},
    }


def _scale_fusion(v: VideoGroup, cfg, windows_set: str, n: int) -> dict[str, Any] | None:
    """``stitch.scale_fusion``: each window's correction (``depthsync_tasks.method.fusion``) from the
    first ``n`` windows' anchoring records, or None when it is off."""
    if not cfg.stitch.scale_fusion > 0:
        return None
    from depthsync_tasks.method.fusion import window_corrections

    records = []
    for i in range(n):
        rec = v.record(f"{layout.WINDOWS}/{windows_set}/{layout.window_name(i)}") or {}
        records.append(((rec.get("info") or {}).get("post") or {}).get("anchor"))
    return {"stiffness": float(cfg.stitch.scale_fusion), "order": int(cfg.stitch.scale_fusion_order),
            **window_corrections(records, cfg.stitch.scale_fusion, cfg.stitch.scale_fusion_order)}


@task(name="stitch", cache_policy=NO_CACHE)
def stitch(
    settings: dict[str, Any], video_id: str, windows_set: str, windows: list[tuple[int, int]], last_window_key: str,
    frames_ref: dict[str, Any], window_keys: list[str] | None = None, tracks_set: str | None = None,
) -> dict[str, Any]:
    """Blend the windows into the video's values and convert them explicitly to depth (the
    record names the decode ``frames_ref`` the windows were made from: ``decode``).

    With every window's key (``window_keys``, recorded) and incremental keys, the frames an earlier
    stitch of the same first windows has final are copied from it and only the rest is decoded
    (``incremental.stitch_reuse``; the record's ``reused`` says from where); the depth is then
    converted again for every frame (its floor follows the maximum over all frames).

    Streams (memory flat in the video's length): the windows are read one after the other and
    their blend decoded in pieces (``stitching.iter_stitched``, the same values as one decode of
    the whole video) into pre-sized arrays, keeping the running maximum of the disparity; a second
    pass reads the disparity back in chunks and writes depth with the floor from that maximum
    over all frames. The group's record is set last, so a killed stitch leaves none."""
    s = RunSettings.from_dict(settings)
    cfg = s.method()
    v = open_video(s.store, video_id)
    k = stitch_key(s, last_window_key, windows)
    path = f"{layout.STITCHED}/{k}"
    rec = cache.lookup(v, "stitch", path, k)
    if rec is not None:
        return {"key": k, "path": path, "space": rec.get("space"), "cached": True}
    from depthsync_tasks.geometry.alignment import depth_from_disparity  # to compute (torch): not to answer
    from depthsync_tasks.method.fusion import rescale_latents
    from depthsync_tasks.method.stitching import iter_stitched

    t0 = time.perf_counter()
    model = components.load(s.spec("model"))
    wins = [(int(a), int(b)) for a, b in windows]
    T = wins[-1][1]
    shift, min_disp = cfg.geometry.disparity_shift, cfg.geometry.min_disparity
    conversion, array_attrs = _stitch_attrs(model, shift, min_disp)
    attrs = {**provenance("stitch", s, ("model",), cfg.window_hash()), "windows": [list(w) for w in windows],
             "windows_set": windows_set, "space": model.output_space, "invariance": model.invariance,
             "decode": frames_ref.get("path"), "conversion": conversion}
    fusion = _scale_fusion(v, cfg, windows_set, len(wins))
    if fusion is not None:
        attrs["scale_fusion"] = fusion
    if cfg.post.anchor:  # the depth in the cameras' units: the anchoring's map, inverted (metric_units)
        from depthsync_flows.metric_units import pose_metric_record

        attrs["metric"] = pose_metric_record(v, windows_set, wins, frames_ref.get("path"), model.output_space)
    first = "disparity" if conversion is not None else "depth"  # what the decode gives
    reuse = None
    if window_keys is not None:
        attrs["window_keys"] = [str(x) for x in window_keys]
        if tracks_set is not None:
            attrs["tracks_set"] = tracks_set
        if fusion is None and incremental.is_incremental(frames_ref):
            from depthsync_tasks.method.stitching import decode_granule

            reuse = incremental.stitch_reuse(v, windows_set, attrs["window_keys"], wins, decode_granule(model))
        if reuse is not None:
            attrs["reused"] = {"from": reuse[0], "frames": reuse[1], "first_changed_window": reuse[2]}
    skip = reuse[1] if reuse is not None else 0
    v.create_group(path, cache_key=k, attrs=attrs)
    arrays: dict[str, Any] = {}
    vmax: float | None = None  # running maximum of the values (NaN once any piece has one)

    def read(i: int) -> torch.Tensor:
        lat = _read_latents(v, f"{layout.WINDOWS}/{windows_set}/{layout.window_name(i)}")
        return lat if fusion is None else rescale_latents(model, lat, fusion["factors"][i], fusion["shift"])

    for a, b, piece in iter_stitched(model, read, wins, skip=skip):
        values = piece.numpy()  # [b-a,H,W] float32
        if not arrays:
            for name in array_attrs:
                arrays[name] = v.create_array(f"{path}/{name}", (T, *values.shape[1:]), np.float32, cache_key=k,
                                              attrs=array_attrs[name])
            if reuse is not None:  # the frames before the first changed window, as the earlier stitch has them
                vmax = incremental.copy_frames(v, f"{reuse[0]}/{first}", arrays[first], skip)
        arrays[first][a:b] = values
        m = float(values.max())
        vmax = m if vmax is None or m != m or m > vmax else vmax
    if conversion is not None:  # depth from the disparity, floor from the maximum over all frames
        for a in range(0, T, DEPTH_CHUNK):
            b = min(T, a + DEPTH_CHUNK)
            disp = np.asarray(arrays["disparity"][a:b], np.float32)
            arrays["depth"][a:b] = np.asarray(depth_from_disparity(disp, shift=shift, min_disparity=min_disp,
                                                                   max_disparity=vmax), np.float32)
    v.finish(path, k, requires=made_from(frames_ref))
    log().info("stitch: %d windows, %d frames in %.2fs%s", len(windows), T, time.perf_counter() - t0,
               f" ({skip} frames from {reuse[0]})" if reuse is not None else "")
    return {"key": k, "path": path, "space": model.output_space, "cached": False, "reused_frames": skip}
