"""The cameras task: per-frame cameras of the whole video from the configured camera estimator
(``--cameras NAME``), for the configurations that use cameras (``post.anchor``).

It runs once per decode and estimator (name, version, options): a rerun with another preset, or after a
kill once the result is written, reads it from ``cameras/<key>``. The estimator's own files (a COLMAP
database and model) live in :func:`workdir` beside the store, named by the same key, so a run killed
in the middle of a reconstruction finds what it had done.

``input`` (the default) has no task: the windows read the decode's poses as they always have, so the
keys of such runs are those of before camera estimators.

Intrinsics: the input's when it has them, else the estimator's camera (its self-calibration); the
record's ``intrinsics_source`` says which.
"""
from __future__ import annotations

import hashlib
import os
import time
from typing import Any

import numpy as np

from depthsync_flows import components, validate
from depthsync_flows.deferred import NO_CACHE, task
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, key
from depthsync_flows.tasks import cache
from depthsync_flows.tasks.runlog import log
from depthsync_flows.tasks.store import decoded_path, made_from, open_video, provenance
from depthsync_storage import VideoGroup, json_safe, layout

#: the group of a video that holds its estimated cameras, one subgroup per key
CAMERAS = "cameras"


#: the estimator the command line gives a run that anchors to cameras on an input without poses and names
#: none (``--cameras``), when pycolmap is installed
DEFAULT_ESTIMATOR = "colmap"


def default_cameras(settings: RunSettings, frames_ref: dict[str, Any]) -> dict[str, Any] | None:
    """The camera estimator a run gets when it names none (``settings.cameras`` None), anchors to cameras
    (``post.anchor`` on ``post.anchor_cameras = "input"``) and its input has no poses:
    ``settings.default_cameras`` (the command line's ``colmap``); None when that is None (the run is then
    refused, its line saying how to get cameras)."""
    cfg = settings.method()
    if settings.cameras is not None or not settings.default_cameras or frames_ref.get("has_gt_poses"):
        return None
    if not (cfg.post.anchor and cfg.post.anchor_cameras == "input"):
        return None
    return {"kind": "cameras", "name": settings.default_cameras, "options": {}}


def input_intrinsics(v: VideoGroup, frames_ref: dict[str, Any]) -> bool:
    """Whether the decode's intrinsics are the input's own (not the default camera)."""
    return v.read_attrs(decoded_path(frames_ref, layout.INTRINSICS)).get("intrinsics_source") == "input"


def cameras_key(settings: RunSettings, frames_ref: dict[str, Any], has_intrinsics: bool) -> str:
    return key("cameras", TASK_VERSIONS["cameras"], frames_ref["content"], [frames_ref["height"],
               frames_ref["width"]], settings.spec("cameras").identity(), bool(has_intrinsics))


def workdir(store_url: str, video_id: str, cameras_key_: str) -> str:
    """The estimator's folder: ``<store>.cameras/<video>/<key>`` beside a local store; for a store
    behind a URL, under ``$DEPTHSYNC_CAMERAS_DIR`` (default ``~/.cache/depthsync/cameras``) by the URL's
    hash. Never a temporary folder: a crash keeps what it holds."""
    if "://" not in store_url:
        base = os.path.realpath(store_url).rstrip(os.sep) + ".cameras"
    else:
        root = os.environ.get("DEPTHSYNC_CAMERAS_DIR") or os.path.expanduser("~/.cache/depthsync/cameras")
        base = os.path.join(root, hashlib.sha256(store_url.encode()).hexdigest()[:16])
    return os.path.join(base, video_id, cameras_key_)


def _checked(spec, video_id: str, found: Any, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """``(poses [T,4,4] float64 with NaN rows where unregistered, K [3,3], registered [T], info)`` of an
    estimator's answer; a broken contract is a one-line :class:`PluginFailure`."""
    def expect(ok: bool, what: str) -> None:
        if not ok:
            raise validate.failure(spec, video_id, what)

    for attr in ("poses", "intrinsics", "registered", "info"):
        expect(hasattr(found, attr), f"estimate() must return depthsync_tasks.protocols.Cameras (poses, intrinsics, "
               f"registered, info), got {type(found).__name__}")
    poses = np.array(found.poses, dtype=np.float64)
    K = np.array(found.intrinsics, dtype=np.float64)
    reg = np.asarray(found.registered)
    expect(poses.shape == (T, 4, 4), f"Cameras.poses: expected camera-to-world [T,4,4] = ({T}, 4, 4), got "
           f"{poses.shape}")
    expect(reg.shape == (T,) and reg.dtype == bool, f"Cameras.registered: expected bool [T] = ({T},), got "
           f"{reg.dtype} {reg.shape}")
    expect(K.shape == (3, 3) and bool(np.isfinite(K).all()) and K[0, 0] > 0 and K[1, 1] > 0,
           f"Cameras.intrinsics: expected a finite [3,3] pinhole matrix with positive focal lengths, got "
           f"{K.tolist() if K.size <= 9 else K.shape}")
    expect(isinstance(found.info, dict), f"Cameras.info: expected a dict, got {type(found.info).__name__}")
    if reg.any():
        P = poses[reg]
        expect(bool(np.isfinite(P).all()), "Cameras.poses: a registered frame's pose is not finite")
        det = np.linalg.det(P[:, :3, :3])
        expect(bool((np.abs(det - 1) < 1e-3).all()) and bool(np.allclose(P[:, 3], [0, 0, 0, 1], atol=1e-6)),
               "Cameras.poses: a registered frame's pose is not a rigid camera-to-world matrix (rotation, "
               "translation, last row 0 0 0 1)")
    poses[~reg] = np.nan
    return poses, K, reg.astype(bool), dict(found.info)


@task(name="cameras", cache_policy=NO_CACHE)
def estimate_cameras(settings: dict[str, Any], video_id: str, frames_ref: dict[str, Any]) -> dict[str, Any]:
    """The video's cameras from the configured estimator into ``cameras/<key>`` (``poses`` camera-to-world
    ``[T,4,4]``, NaN where not registered; ``registered [T]``; ``intrinsics [3,3]``, the ones the windows use)."""
    s = RunSettings.from_dict(settings)
    spec = s.spec("cameras")
    v = open_video(s.store, video_id)
    has_k = input_intrinsics(v, frames_ref)
    k = cameras_key(s, frames_ref, has_k)
    path = f"{CAMERAS}/{k}"
    rec = cache.lookup(v, "cameras", path, k, spec.name)
    if rec is not None:
        return {**_ref(k, path, rec), "cached": True}
    t0 = time.perf_counter()
    est = components.load(spec)
    T, H, W = int(frames_ref["frames"]), int(frames_ref["height"]), int(frames_ref["width"])
    frames = np.asarray(v.read(decoded_path(frames_ref, layout.FRAMES)))  # [T,H,W,3] uint8
    K_in = np.asarray(v.read(decoded_path(frames_ref, layout.INTRINSICS)), np.float64) if has_k else None
    extra: dict[str, Any] = {}
    if getattr(est, "reads_input", False):
        extra["poses"] = (v.read(decoded_path(frames_ref, layout.GT_POSES)) if frames_ref.get("has_gt_poses")
                          else None)
    wd = workdir(s.store, video_id, k)
    os.makedirs(wd, exist_ok=True)
    found = validate.call(spec, video_id, est.estimate, frames, K_in, workdir=wd, **extra)
    poses, K, reg, info = _checked(spec, video_id, found, T)
    n = int(reg.sum())
    if has_k:
        K, k_source = K_in, "input"
    elif n == 0:  # nothing registered: no camera was calibrated either; the decode's default stays
        K = np.asarray(v.read(decoded_path(frames_ref, layout.INTRINSICS)), np.float64)
        k_source = "default (the camera estimator registered no frame)"
    else:
        k_source = f"camera estimator {spec.name!r}"
    seconds = time.perf_counter() - t0
    attrs = {**provenance("cameras", s, ("cameras",), None), "frames": T, "registered": n,
             "intrinsics_source": k_source, "info": json_safe(info), "workdir": wd, "seconds": seconds,
             "size": [H, W], "why": info.get("why") if n else (info.get("why") or "no frame registered")}
    v.write_group(path, {"poses": poses, "registered": reg, "intrinsics": K}, cache_key=k, attrs=attrs,
                  array_attrs={"poses": {"convention": "camera-to-world, x right, y down, z forward; NaN where "
                                                       "not registered"},
                               "intrinsics": {"source": k_source, "size": [H, W]}},
                  requires=made_from(frames_ref))
    log().info("cameras: %s registered %d of %d frames in %.2fs; intrinsics from %s", spec.name, n, T, seconds,
               "the input" if has_k else spec.name)
    return {**_ref(k, path, attrs), "cached": False}


def _ref(k: str, path: str, rec: dict[str, Any]) -> dict[str, Any]:
    return {"key": k, "path": path, "registered": int(rec.get("registered", 0)), "frames": int(rec.get("frames", 0)),
            "intrinsics_source": rec.get("intrinsics_source"), "why": rec.get("why"),
            "estimator": ((rec.get("plugins") or {}).get("cameras") or {}).get("name")}


def read_window_cameras(v: VideoGroup, cameras_ref: dict[str, Any], start: int,
                        end: int) -> tuple[np.ndarray, np.ndarray]:
    """``(c2w [T,4,4] of frames start:end, NaN rows where not registered, K [3,3])`` for the window task."""
    poses = np.asarray(v.read(f"{cameras_ref['path']}/poses", slice(start, end)), np.float64)
    reg = np.asarray(v.read(f"{cameras_ref['path']}/registered", slice(start, end)), bool)
    poses = poses.copy()
    poses[~reg] = np.nan
    return poses, np.asarray(v.read(f"{cameras_ref['path']}/intrinsics"), np.float64)


def cameras_summary(ref: dict[str, Any]) -> str:
    """The run's line about its cameras: where they came from, how many frames were registered."""
    line = f"cameras: {ref.get('estimator')} registered {ref['registered']} of {ref['frames']} frames"
    if ref.get("why"):
        return line + f" ({ref['why']}); the windows without cameras are left as predicted (baseline's depth)"
    return line + f"; intrinsics from {ref.get('intrinsics_source')}"


def evaluated_cameras(s: RunSettings, v: VideoGroup, frames_ref: dict[str, Any]) -> dict[str, Any] | None:
    """``{"key", "path"}`` of the estimated cameras the run's windows were anchored to, for the evaluation to
    compare with the input's ground-truth poses; None without such cameras, or without ground-truth poses."""
    cfg = s.method()  # the windows' uses_cameras
    if not (frames_ref.get("has_gt_poses") and cfg.post.anchor and cfg.post.anchor_cameras == "input"
            and s.estimated_cameras()):
        return None
    k = cameras_key(s, frames_ref, input_intrinsics(v, frames_ref))
    path = f"{CAMERAS}/{k}"
    return {"key": k, "path": path} if v.is_complete(path, k) else None


def camera_metrics(v: VideoGroup, frames_ref: dict[str, Any], ref: dict[str, Any], T: int) -> dict[str, Any]:
    """The estimated cameras of ``ref`` (:func:`evaluated_cameras`) of frames ``0:T`` against the ground-truth
    poses (``evaluation.camera_accuracy``: registered frames, ATE, RPE), with the estimator's name."""
    from depthsync_tasks.evaluation.camera_accuracy import camera_accuracy

    poses = np.asarray(v.read(f"{ref['path']}/poses", slice(0, T)), np.float64)
    reg = np.asarray(v.read(f"{ref['path']}/registered", slice(0, T)), bool)
    gt = np.asarray(v.read(decoded_path(frames_ref, layout.GT_POSES), slice(0, T)), np.float64)
    rec = v.record(ref["path"]) or {}
    return {**camera_accuracy(poses, reg, gt),
            "estimator": ((rec.get("plugins") or {}).get("cameras") or {}).get("name"), "key": ref["key"]}
