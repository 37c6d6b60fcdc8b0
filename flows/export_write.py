"""Writing an export's files, one format after the other: mp4 (encoded as it goes, with its
sidecar JSON), npz (members written in chunks), png16 / exr / ply (one file per frame, and the
fused cloud) and cameras (``depthsync_tasks.outputs.cameras``). Files are written under temporary
names and renamed into place (``depthsync_tasks.outputs.exports``).

What needs the whole video comes from passes before the writing (:func:`depth_statistics`): the
largest depth (png16 scale) and exact order statistics of the depth (``exports.OrderStats``: the
mp4's 2nd-98th percentile range and the fused cloud's voxel from the median, the values
``np.percentile`` / ``np.median`` give on all frames). The files are the same whatever the chunk
sizes (byte for byte; the mp4: the same frames encoded).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from depthsync_flows.export_cameras import camera_path
from depthsync_flows.export_values import ExportVideo, without_clamped
from depthsync_flows.tasks.runlog import log


@dataclass
class Output:
    """Where and how an export writes: ``out`` (folder), the intrinsics ``K`` at the output size
    ``hw``, ``fps`` (the mean rate of ``times``), ``meta`` (what the values are: written beside
    every file), whether the depth is ``metric``, the colour bar's ``unit``, ``ply_every`` (the
    fused cloud's frame step) and ``times`` (each frame's time in seconds: the input's own, else
    index / fps)."""

    out: str
    K: np.ndarray
    hw: tuple[int, int]
    fps: float
    meta: dict[str, Any]
    metric: bool
    unit: str
    ply_every: int = 10
    times: np.ndarray | None = None


def depth_statistics(video: ExportVideo, formats: list[str]) -> tuple[Any, float | None]:
    """What the formats need of the whole video: the depth's order statistics (mp4 range, ply
    voxel; ``exports.OrderStats``) and its largest finite value (png16 scale; None without a pass)."""
    from depthsync_tasks.outputs import exports as X

    stats, top = X.OrderStats(), None
    if {"mp4", "ply", "png16"} & set(formats):
        for d in video.depth():
            m = float(np.max(np.where(np.isfinite(d), d, 0.0))) if d.size else 0.0
            top = m if top is None else max(top, m)
            stats.add(without_clamped(d, video.far))  # the clamp's pixels left out of the range and voxel
        if stats.want(percentiles=(2.0, 98.0) if "mp4" in formats else (), median="ply" in formats):
            for d in video.depth():
                stats.refine(without_clamped(d, video.far))
    return stats, top


def write_files(video: ExportVideo, formats: list[str], o: Output) -> dict[str, str]:
    """Every format of ``formats`` written for ``video`` into ``o.out`` (``<video>_...``):
    format -> the file or folder written, each logged as ``export: <format> -> <path>``."""
    from depthsync_tasks.outputs import exports as X

    stats, top = depth_statistics(video, formats)  # order statistics without the clamped pixels
    files: dict[str, str] = {}
    base = os.path.join(o.out, video.v.video_id)
    meta, K, T = o.meta, o.K, video.T
    cams: list[tuple[np.ndarray, str]] = []  # the camera path, computed once for ply and cameras

    def cameras() -> tuple[np.ndarray, str]:
        if not cams:
            cams.append(camera_path(video, o.metric))
        return cams[0]

    for fmt in formats:
        t = time.perf_counter()
        if fmt == "mp4":
            from depthsync_tasks.outputs.visualize import VideoWriter

            vmin, vmax = stats.robust_range()
            meta_mp4 = {**meta, **X.colour_info(vmin, vmax),
                        "range_leaves_out": "pixels at the depth clamp (near-zero disparity)"}
            dst = f"{base}_depth.mp4"
            with X.atomic_file(dst) as tmp, VideoWriter(tmp, fps=o.fps) as mp4:
                for _, d, _, frames in video.chunks(rgb=True):
                    mp4.write(X.depth_colour_frames(d, frames, vmin, vmax, o.unit))
            with X.atomic_file(f"{base}_depth.mp4.json") as tmp:
                tmp.write_text(json.dumps(meta_mp4, indent=2, sort_keys=True, default=str) + "\n")
        elif fmt == "npz":
            dst = str(X.write_npz_frames(f"{base}_depth.npz", (T, *o.hw), video.depth(),
                                         (p for _, _, p, _ in video.chunks()), K, o.fps, meta, times=o.times))
        elif fmt == "png16":
            dst = str(X.write_png16_frames(f"{base}_png16", video.depth(),
                                           X.png16_scale_for_max(top or 0.0, o.metric), {**meta, "quantity": "depth"}))
        elif fmt == "exr":
            dst = str(X.write_exr_frames(f"{base}_exr", video.depth(), {**meta, "quantity": "depth"}))
        elif fmt == "cameras":
            from depthsync_tasks.outputs.cameras import write_cameras

            poses, pose_src = cameras()
            dst = f"{base}_cameras"
            units = "metres" if o.metric else "the exported depth's relative units"
            with X.atomic_folder(dst) as tmp:
                write_cameras(tmp, poses, K, o.hw, o.fps, {**meta, "poses": pose_src, "translation_units": units},
                              times=o.times, rgb=((a, f) for a, _, _, f in video.chunks(rgb=True)))
        else:
            voxel = float(stats.median()) * 0.01 if stats.n else 0.0
            dst = write_ply(base, video, K, meta, o.ply_every, voxel, *cameras())
        files[fmt] = dst
        log().info("%s", f"export: {fmt} -> {dst} in {time.perf_counter() - t:.1f}s")
    return files


def write_ply(base: str, video: ExportVideo, K: np.ndarray, meta: dict[str, Any], every: int, voxel: float,
              poses: np.ndarray, pose_src: str) -> str:
    """Per-frame clouds and the fused one (every ``every``-th frame, voxel ``voxel``), frame by frame."""
    from depthsync_tasks.outputs import exports as X

    folder = f"{base}_ply"
    far = video.far
    comments = [f"depthsync {meta['video']}: {meta['values']} depth, units {meta['units']}",
                f"pixels at the depth clamp (near-zero disparity, depth {far:.6g}) left out" if far else
                "every valid pixel"]
    cam_axes = "camera axes x right, y down, z forward"
    step = max(1, int(every))
    with X.atomic_folder(folder) as tmp:
        cloud = X.FusedCloud(voxel)
        for a, depth, _, rgb in video.chunks(rgb=True):
            depth = without_clamped(depth, far)  # no points 30-100x the median depth away
            for i in range(len(depth)):
                p, c = X.frame_points(depth[i], rgb[i], K)
                X.write_ply(tmp / f"{a + i:06d}.ply", p, c, comments + [cam_axes, f"frame {a + i}, camera coordinates"])
                if (a + i) % step == 0:
                    cloud.add(depth[i], rgb[i], K, poses[a + i])
        pts, cols = cloud.result()
        X.write_ply(tmp / "fused.ply", pts, cols,
                    comments + ["world axes: the camera path's (poses.txt, camera-to-world; its first camera's "
                                "axes for a PnP chain)",
                                f"world coordinates, every {every}th frame, voxel {voxel:.4g}, poses: {pose_src}"])
        np.savetxt(tmp / "poses.txt", np.asarray(poses).reshape(video.T, 16), fmt="%.9g",
                   header=f"camera-to-world, row-major 4x4 per line; {pose_src}")
        np.savetxt(tmp / "intrinsics.txt", K.reshape(1, 9), fmt="%.9g", header="3x3 row-major, pixels")
    return folder
