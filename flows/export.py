"""Exports of a stored result: mp4, npz, png16, exr, ply, cameras, at the processing resolution or the
input's (joint bilateral upsampling guided by the RGB, cached in the store as its own task), relative or metric.

    export(store, formats=["mp4", "npz"], out="exports/", video=None, output_resolution="native")

This module runs an export from end to end; each step has its own module:

- ``export_request``: what is asked and whether it can run (formats, output resolution, anchors
  file, output folder, videos, which stitched result: :func:`~depthsync_flows.export_request.find_stitched`),
  all checked before the first file is written, a bad request an
  :class:`~depthsync_flows.export_request.ExportError` with one line naming it;
- ``tasks.upsampling``: the ``upsample`` task, the disparity at the output resolution, cached in the store;
- ``export_values``: the disparity read in chunks and its conversion to relative or metric depth;
- ``export_cameras``: the camera path of the ply and cameras exports;
- ``export_write``: the files, one format after the other.

Memory is flat in the video's length: nothing reads a whole video (but the PnP camera path without
ground-truth poses, ``export_cameras``), and the files are the same whatever the chunk sizes.
"""
from __future__ import annotations

import json
import os
import time
from typing import Any

import numpy as np

from depthsync_flows.export_request import (
    ExportError,
    check_out,
    find_stitched,
    input_source,
    open_for_export,
    output_hw,
    parse_output_resolution,
    read_anchors,
)
from depthsync_flows.export_values import ExportVideo, check_export_size, depth_values
from depthsync_flows.export_write import Output, write_files
from depthsync_flows.tasks.store import stitch_decoded_path
from depthsync_flows.tasks.upsampling import upsample
from depthsync_storage import DepthStore, VideoGroup, layout
from depthsync_storage.redact import redact_url


def export(store_url: str, formats: list[str], out: str, video: str | None = None, *, stitched: str | None = None,
           config: dict[str, Any] | None = None, output_resolution: str | tuple[int, int] = "native",
           align_to_gt: bool = False, anchors: str | None = None, ply_every: int = 10,
           preset: str | None = None) -> list[dict[str, Any]]:
    """Export every requested format of one video (or of each video in the store) into ``out``
    (the latest finished result, of ``preset`` when given, unless ``stitched`` names one).
    Returns one record per video: files written, what the values are, the resolution; with every video
    asked for, one without a finished result is passed over (``{"video", "skipped": why, "files": {}}``)."""
    formats = list(dict.fromkeys(formats))
    store, ids = open_for_export(store_url, video, formats)
    if isinstance(output_resolution, str) and output_resolution not in ("native", "processing"):
        output_resolution = parse_output_resolution(output_resolution)
    jobs, skipped = [], []
    for vid in ids:  # everything checked before the first file is written
        v = DepthStore.open(store.url).video(vid)
        try:
            path = find_stitched(v, stitched, config, preset)
        except ExportError as exc:  # a failed or unfinished run in a collection's store: passed over
            if video is not None or stitched is not None or config is not None:
                raise
            skipped.append({"video": vid, "skipped": str(exc), "files": {}})
            continue
        if align_to_gt and v.node(stitch_decoded_path(v, path, layout.GT_DEPTH)) is None:
            raise ExportError(f"--align-to-gt: video {vid!r} has no ground-truth depth in the store")
        if output_resolution == "native" or anchors not in (None, "gt", "poses"):
            src = input_source(v, path)
            if "://" not in str(src) and not os.path.exists(str(src)):
                raise ExportError(f"video {vid!r}: its input {src!r} is gone; the input's resolution needs its frames "
                                  "(use --output-resolution processing)")
        if anchors == "poses":
            from depthsync_flows.metric_units import pose_metric

            if pose_metric(v, path) is None:
                raise ExportError(f"--anchors poses: video {vid!r}'s result {path} is not anchored to cameras; "
                                  "expected a result of preset known-cameras (export --preset known-cameras)")
        if {"cameras", "ply"} & set(formats) and (align_to_gt or anchors is not None):
            check_gt_poses(v, path)
        jobs.append((v, path))
    if not jobs:
        why = "; ".join(r["skipped"] for r in skipped)
        raise ExportError(f"store {store_url!r}: no video has a finished stitched result ({why})")
    anchor_rows = read_anchors(anchors) if anchors not in (None, "gt", "poses") else None
    check_out(out)
    done = []
    for v, path in jobs:
        with writing(v):  # the upsample writes the store; prune must not remove what is read meanwhile
            done.append(export_video(v, path, formats, out, output_resolution, align_to_gt, anchors, anchor_rows,
                                     ply_every))
    return done + skipped


def writing(v: VideoGroup):
    """The video's lock (``DepthStore.lock_video``), held as a run holds it: an export or upsample waits
    for a run or prune of the video (``DEPTHSYNC_LOCK_TIMEOUT`` bounds the wait; 0: the one-line
    "video X is in use by process N since T" at once), and a prune skips a video being exported."""
    from depthsync_flows.tasks.runlog import log
    from depthsync_storage.lock import timeout_from_env

    return DepthStore.open(v.store_url).lock_video(v.video_id, timeout=timeout_from_env(),
                                                   on_wait=lambda line: log().info("%s", line))


def frame_times(v: VideoGroup, stitch_path: str, T: int, fps: float) -> tuple[np.ndarray, float, str]:
    """The exported frames' times in seconds, the one rate where a file needs one, and where the
    times come from: the input's own (the decode's ``timestamps``) and their mean rate, else (a
    store decoded before they were kept, an input without times) frame index / the stored fps."""
    path = stitch_decoded_path(v, stitch_path, layout.TIMESTAMPS)
    if v.node(path) is not None:
        t = np.asarray(v.read(path), np.float64)[:T]
        if len(t) == T:
            if T > 1 and t[-1] > t[0]:
                fps = (T - 1) / float(t[-1] - t[0])
            return t, fps, "the input's own timestamps (seconds); fps is their mean rate"
    return np.arange(T) / fps, fps, "frame index / fps (the store holds no timestamps of the input)"


def check_gt_poses(v: VideoGroup, path: str) -> None:
    """The ground-truth poses a metric ply or cameras export uses, checked before any work: rotations a
    little off orthonormal (pose files written with few digits) are re-orthonormalised when the camera
    path is read (said here once, with the largest deviation); a pose that is no rotation is an
    :class:`ExportError` naming the input's file and the frame."""
    from depthsync_flows.tasks.runlog import log
    from depthsync_tasks.outputs.cameras import nearest_rotations

    gt = stitch_decoded_path(v, path, layout.GT_POSES)
    if v.node(gt) is None:
        return
    T = v.shape(f"{path}/disparity")[0] if v.node(f"{path}/disparity") is not None else None
    P = np.asarray(v.read(gt, slice(0, T)), np.float64)
    try:
        _, dev = nearest_rotations(P)
    except ValueError as exc:
        R = P[:, :3, :3]
        err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
        k = int(np.flatnonzero((err > 1e-2) | (np.linalg.det(R) <= 0))[0])
        raise ExportError(f"video {v.video_id!r}: the ground-truth pose of frame {k} ({pose_file(v, path, k)}) "
                          f"{str(exc).split(' is ', 1)[1]}") from None
    if dev > 1e-9:
        log().warning("%s", f"export: video {v.video_id}: ground-truth rotations up to {dev:.2g} off orthonormal "
                            "(|R R^T - I|), re-orthonormalised (nearest rotation)")


def pose_file(v: VideoGroup, path: str, k: int) -> str:
    """The input's file that holds frame ``k``'s ground-truth pose (a 7-Scenes frame's own file; the
    TUM or generic folder's pose list)."""
    from pathlib import Path

    fattrs = v.read_attrs(stitch_decoded_path(v, path, layout.FRAMES))
    src, kind = Path(str(input_source(v, path))), fattrs.get("input_kind")
    if kind == "7scenes" and src.is_dir():
        from depthsync_tasks.inputs.base import natural_key
        from depthsync_tasks.inputs.folders import SEVEN_SCENES_RE

        colour = sorted((p for p in src.iterdir() if SEVEN_SCENES_RE.match(p.name)), key=natural_key)
        i = k * int(fattrs.get("stride") or 1)
        if i < len(colour):
            return str(src / f"{colour[i].name.split('.color.')[0]}.pose.txt")
    if kind == "tum":
        return str(src / "groundtruth.txt")
    if kind == "generic":
        return f"{src / 'poses.txt'} (pose {k * int(fattrs.get('stride') or 1) + 1})"
    return str(src)


def upsample_to(store_url: str, video: str, stitched: str | None,
                output_resolution: str | tuple[int, int]) -> dict[str, Any]:
    """The stitched disparity upsampled into the store (the ``upsample`` task) without writing
    files (``depthsync run --output-resolution`` without ``--export``): the task's reference
    plus ``resolution``; at the processing resolution nothing is computed."""
    store, _ = open_for_export(store_url, video, ["npz"])
    v = DepthStore.open(store.url).video(video)
    with writing(v):
        return _upsample_locked(v, stitched, output_resolution)


def _upsample_locked(v: VideoGroup, stitched: str | None, output_resolution: str | tuple[int, int]) -> dict[str, Any]:
    video = v.video_id
    path = find_stitched(v, stitched)
    if v.node(f"{path}/disparity") is None:
        raise ExportError(f"video {video!r}: the stitched result holds no disparity to upsample")
    _, h, w = v.shape(f"{path}/disparity")
    hw = output_hw(v, path, output_resolution, (h, w))
    if tuple(hw) == (h, w):
        return {"path": path, "cached": True, "resolution": [h, w]}
    return {**upsample.fn(v.store_url, v.video_id, path, tuple(hw)), "resolution": list(hw)}


def export_video(v: VideoGroup, stitch_path: str, formats: list[str], out: str,
                 output_resolution: str | tuple[int, int], align_to_gt: bool, anchors: str | None,
                 anchor_rows, ply_every: int) -> dict[str, Any]:
    """One video's export of the stitched result at ``stitch_path`` (the request checked by
    :func:`export`): its record (files, values, meaning, resolution, seconds)."""
    from depthsync_tasks.geometry.camera import scale_intrinsics
    from depthsync_tasks.inputs.lazy import LazyFrames

    t0 = time.perf_counter()
    srec = v.read_attrs(stitch_path)
    disp_p_path = f"{stitch_path}/disparity"  # [T,h,w] processing resolution
    T, h, w = v.shape(disp_p_path)
    fpath = stitch_decoded_path(v, stitch_path, layout.FRAMES)
    K_p = v.read(stitch_decoded_path(v, stitch_path, layout.INTRINSICS))
    fattrs = v.read_attrs(fpath)
    fps = float((fattrs.get("ref") or {}).get("fps") or 0.0) or 30.0
    times, fps, time_source = frame_times(v, stitch_path, T, fps)
    src = fattrs.get("source") or v.attrs.get("source")
    hw = output_hw(v, stitch_path, output_resolution, (h, w))
    check_export_size(v.video_id, T, hw, (h, w), formats, out)  # before anything is allocated
    if hw == (h, w):
        rgb = LazyFrames(T, (h, w, 3), np.uint8, lambda a, b: v.read(fpath, slice(a, b)))
        video, resampling = ExportVideo(v, stitch_path, disp_p_path, T, rgb, src), "none (processing resolution)"
    else:
        from depthsync_tasks.inputs import open_input

        ref = upsample.fn(v.store_url, v.video_id, stitch_path, hw)
        rgb = open_input(src, resolution=tuple(hw), stride=int(fattrs.get("stride") or 1),
                         max_frames=fattrs.get("max_frames"), lazy=True).frames
        video = ExportVideo(v, stitch_path, f"{ref['path']}/disparity", T, rgb, src)
        resampling = f"joint bilateral upsampling ({ref['path']}) from {h}x{w}"
    K = scale_intrinsics(K_p, (h, w), hw)
    values = depth_values(video, align_to_gt, anchors, anchor_rows)
    video.convert, video.far = values.convert, values.far
    metric = values.metric
    meta = {"values": "metric" if metric else "relative", "meaning": values.meaning,
            "units": "metres" if metric else "relative depth (1 / disparity units)", "conversion": values.conversion,
            "video": v.video_id, "store": redact_url(v.store_url), "stitched": stitch_path, "resolution": list(hw),
            "resampling": resampling, "fps": fps, "timestamps": time_source,
            "depth": "z-depth along the camera's forward axis",
            "preset": json.loads(srec.get("config_json", "{}")).get("preset")}
    files = write_files(video, formats, Output(out, K, hw, fps, meta, metric, values.unit, ply_every, times))
    return {"video": v.video_id, "files": files, "values": meta["values"], "meaning": values.meaning,
            "resolution": list(hw), "stitched": stitch_path, "seconds": round(time.perf_counter() - t0, 2)}
