"""Sequence folders: TUM RGB-D (and Bonn), 7-Scenes (and SUN3D / 3DMatch ``seq-XX``), the generic
folder format and plain folders of images; formats described in ``depthsync_tasks.inputs.readers``.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from depthsync_tasks.inputs.base import (
    intrinsics_matrix,
    TUM_MAX_POSE_DT,
    ROS_DEFAULT_INTRINSICS,
    SEVEN_SCENES_INTRINSICS,
    TUM_DEPTH_SCALE,
    TUM_INTRINSICS,
    InputError,
    VideoInput,
    list_images,
    natural_key,
    read_depth_png,
    read_intrinsics,
    read_rgb,
    map_frames,
    read_frames,
    select_frames,
)


def _read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    ts, names = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            ts.append(float(parts[0]))
            names.append(parts[1])
        except (ValueError, IndexError):
            raise InputError(f"{path}:{n}: expected 'timestamp filename', got {line!r}") from None
        name = Path(parts[1])
        if name.is_absolute() or ".." in name.parts:  # would be read outside the input folder
            how = "absolute" if name.is_absolute() else "outside the folder (it has '..')"
            raise InputError(f"{path}:{n}: file name {parts[1]!r} is {how}; "
                             "expected a path relative to the folder, without '..'")
    return np.asarray(ts, np.float64), names


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Quaternions ``[N,4]`` (x, y, z, w) -> rotations ``[N,3,3]``."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    a = a[:, None]
    small = s < 1e-8
    w0 = np.where(small, 1 - a, np.sin((1 - a) * theta) / np.where(small, 1, s))
    w1 = np.where(small, a, np.sin(a * theta) / np.where(small, 1, s))
    return w0 * q0 + w1 * q1


def _tum_poses(gt_path: Path, times: np.ndarray) -> np.ndarray | None:
    rows = []
    for n, line in enumerate(gt_path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise InputError(f"{gt_path}:{n}: expected 'timestamp tx ty tz qx qy qz qw', got {line!r}") from None
        if len(vals) != 8:
            raise InputError(f"{gt_path}:{n}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(vals)}")
        if not all(np.isfinite(vals)):
            raise InputError(f"{gt_path}:{n}: non-finite number in {line!r}; "
                             "expected finite 'timestamp tx ty tz qx qy qz qw'")
        if not np.linalg.norm(vals[4:8]) > 1e-12:  # normalising it gives NaN rotations
            raise InputError(f"{gt_path}:{n}: zero quaternion (qx qy qz qw = 0 0 0 0); "
                             "expected a rotation quaternion (unit length, or any non-zero length)")
        rows.append(vals)
    if not rows:
        raise InputError(f"{gt_path}: no poses; expected lines 'timestamp tx ty tz qx qy qz qw'")
    gt = np.asarray(rows)
    gt = gt[np.argsort(gt[:, 0])]
    gts = gt[:, 0]
    nearest = np.abs(gts[np.clip(np.searchsorted(gts, times), 0, len(gts) - 1)] - times)
    nearest = np.minimum(nearest, np.abs(gts[np.clip(np.searchsorted(gts, times) - 1, 0, len(gts) - 1)] - times))
    if np.any(nearest > TUM_MAX_POSE_DT):
        return None
    hi = np.clip(np.searchsorted(gts, times), 1, len(gts) - 1)
    lo = hi - 1
    span = gts[hi] - gts[lo]
    a = np.clip((times - gts[lo]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    t = gt[lo, 1:4] * (1 - a[:, None]) + gt[hi, 1:4] * a[:, None]
    q = _slerp(gt[lo, 4:8], gt[hi, 4:8], a)
    P = np.tile(np.eye(4), (len(times), 1, 1))
    P[:, :3, :3] = _quat_to_rot(q)
    P[:, :3, 3] = t
    return P


def _tum_default_intrinsics(folder: Path) -> np.ndarray:
    name = folder.resolve().name.lower()
    for key, full in (("fr1", "freiburg1"), ("fr2", "freiburg2"), ("fr3", "freiburg3")):
        if re.search(rf"(^|[^a-z0-9]){key}([^0-9]|$)", name) or full in name:
            return intrinsics_matrix(*TUM_INTRINSICS[key])
    return intrinsics_matrix(*ROS_DEFAULT_INTRINSICS)


def open_tum(folder: Path, stride, max_frames) -> VideoInput:
    rgb_list = folder / "rgb.txt"
    times, names = _read_tum_list(rgb_list)
    if not names:
        raise InputError(f"{rgb_list}: lists no colour frames; expected lines 'timestamp rgb/file.png'")
    order = np.argsort(times, kind="stable")
    times, names = times[order], [names[k] for k in order]
    sel = select_frames(len(names), stride, max_frames)
    files = [folder / names[k] for k in sel]
    for p in files:
        if not p.is_file():
            raise InputError(f"{p}: listed in {rgb_list} but missing; expected the colour frame")
    frames = read_frames(files, read_rgb, "colour frame")
    used = [rgb_list, *files]
    depth = None
    if (folder / "depth.txt").is_file():
        dts, dnames = _read_tum_list(folder / "depth.txt")
        if not dnames:
            raise InputError(f"{folder / 'depth.txt'}: lists no depth frames")
        dorder = np.argsort(dts)
        dts = dts[dorder]
        dnames = [dnames[k] for k in dorder]
        t_sel = times[sel]
        j = np.clip(np.searchsorted(dts, t_sel), 0, len(dts) - 1)  # nearest depth timestamp
        jm = np.clip(j - 1, 0, len(dts) - 1)
        j = np.where(np.abs(dts[jm] - t_sel) <= np.abs(dts[j] - t_sel), jm, j)
        dfiles = [folder / dnames[k] for k in j]
        for p in dfiles:
            if not p.is_file():
                raise InputError(f"{p}: listed in {folder / 'depth.txt'} but missing; expected the depth frame")
        depth = map_frames(read_frames(dfiles, read_depth_png, "depth frame"),
                       lambda raw: raw.astype(np.float32) / np.float32(TUM_DEPTH_SCALE))
        used += [folder / "depth.txt", *dfiles]
    poses = None
    if (folder / "groundtruth.txt").is_file():
        poses = _tum_poses(folder / "groundtruth.txt", times[sel])
        used.append(folder / "groundtruth.txt")
    if (folder / "intrinsics.txt").is_file():
        K = read_intrinsics(folder / "intrinsics.txt")
        used.append(folder / "intrinsics.txt")
    else:
        K = _tum_default_intrinsics(folder)
    dt = np.diff(times)
    fps = 1.0 / float(np.median(dt)) if len(dt) and np.median(dt) > 0 else 30.0
    return VideoInput(frames=frames, intrinsics=K, gt_depth=depth, gt_poses=poses, kind="tum", source=str(folder),
                      fps=fps / stride, timestamps=times[sel], files=used)


SEVEN_SCENES_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


def open_7scenes(folder: Path, stride, max_frames) -> VideoInput:
    colour = sorted((p for p in folder.iterdir() if SEVEN_SCENES_RE.match(p.name)), key=natural_key)
    sel = select_frames(len(colour), stride, max_frames)
    files = [colour[k] for k in sel]
    stems = [p.name.split(".color.")[0] for p in files]
    frames = read_frames(files, read_rgb, "colour frame")
    used = list(files)
    n_depth = sum(1 for p in folder.iterdir() if p.name.endswith(".depth.png"))
    depth = None
    if n_depth:
        if n_depth != len(colour):
            raise InputError(f"{folder}: {n_depth} depth frames for {len(colour)} colour frames; "
                             "expected one frame-XXXXXX.depth.png per colour frame")
        dfiles = [folder / f"{s}.depth.png" for s in stems]
        for p in dfiles:
            if not p.is_file():
                raise InputError(f"{p}: missing; expected the depth frame of {p.name.split('.')[0]}")
        depth = map_frames(read_frames(dfiles, read_depth_png, "depth frame"),
                       lambda raw: np.where((raw == 0) | (raw == 65535), 0, raw).astype(np.float32) / 1000.0)
        used += dfiles
    poses = None
    pfiles = [folder / f"{s}.pose.txt" for s in stems]
    have = [p.is_file() for p in pfiles]
    if any(have):
        if not all(have):
            missing = pfiles[have.index(False)]
            raise InputError(f"{missing}: missing; expected one frame-XXXXXX.pose.txt per colour frame")
        mats = []
        for p in pfiles:
            try:
                m = np.array(p.read_text().split(), dtype=np.float64)
            except ValueError:
                raise InputError(f"{p}: could not parse; expected a 4x4 camera-to-world matrix") from None
            if m.size != 16:
                raise InputError(f"{p}: {m.size} numbers; expected a 4x4 camera-to-world matrix (16 numbers)")
            if not np.isfinite(m).all():
                bad = next(n for n, ln in enumerate(p.read_text().splitlines(), 1)
                           if ln.split() and not np.isfinite(np.array(ln.split(), dtype=np.float64)).all())
                raise InputError(f"{p}:{bad}: non-finite number; expected a finite 4x4 camera-to-world matrix")
            mats.append(m.reshape(4, 4))
        poses = np.stack(mats)
        used += pfiles
    for name in ("camera-intrinsics.txt", "intrinsics.txt"):
        if (folder / name).is_file():
            K = read_intrinsics(folder / name)
            used.append(folder / name)
            break
    else:
        K = intrinsics_matrix(*SEVEN_SCENES_INTRINSICS)
    return VideoInput(frames=frames, intrinsics=K, gt_depth=depth, gt_poses=poses, kind="7scenes",
                      source=str(folder), fps=30.0 / stride, files=used)


def open_generic(folder: Path, stride, max_frames) -> VideoInput:
    cdir = folder / "rgb" if (folder / "rgb").is_dir() else folder / "color"
    colour = list_images(cdir)
    if not colour:
        raise InputError(f"{cdir}: no frames; expected .png/.jpg colour frames")
    meta: dict[str, Any] = {}
    used: list[Path] = []
    if (folder / "meta.json").is_file():
        try:
            meta = json.loads((folder / "meta.json").read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{folder / 'meta.json'}: invalid JSON ({exc}); "
                             "expected e.g. {\"depth_scale\": 1000}") from None
        if not isinstance(meta, dict):
            raise InputError(f"{folder / 'meta.json'}: expected a JSON object such as {{\"depth_scale\": 1000}}")
        used.append(folder / "meta.json")
    sel = select_frames(len(colour), stride, max_frames)
    files = [colour[k] for k in sel]
    frames = read_frames(files, read_rgb, "colour frame")
    used += files
    depth = None
    if (folder / "depth").is_dir():
        dall = sorted((p for p in (folder / "depth").iterdir() if p.suffix.lower() == ".png"), key=natural_key)
        if len(dall) != len(colour):
            raise InputError(f"{folder / 'depth'}: {len(dall)} depth frames for {len(colour)} colour frames in "
                             f"{cdir}; expected one 16-bit PNG per colour frame")
        scale = float(meta.get("depth_scale", 1000.0))
        if not scale > 0:
            raise InputError(f"{folder / 'meta.json'}: depth_scale must be > 0, got {meta.get('depth_scale')!r}")
        dfiles = [dall[k] for k in sel]
        depth = map_frames(read_frames(dfiles, read_depth_png, "depth frame"),
                           lambda raw: raw.astype(np.float32) / scale)
        used += dfiles
    poses = None
    if (folder / "poses.txt").is_file():
        pp = folder / "poses.txt"
        numbered = [(n, ln) for n, ln in enumerate(pp.read_text().splitlines(), 1)
                    if ln.strip() and not ln.lstrip().startswith("#")]
        rows = []
        for n, ln in numbered:
            try:
                rows.append(np.array(ln.split(), dtype=np.float64))
            except ValueError:
                raise InputError(f"{pp}:{n}: could not parse; expected one row-major 4x4 matrix (16 numbers) "
                                 "per line") from None
            if not np.isfinite(rows[-1]).all():
                raise InputError(f"{pp}:{n}: non-finite number (nan or inf); expected a finite row-major 4x4 "
                                 "camera-to-world matrix (16 numbers) per line")
        if len(rows) != len(colour) or any(r.size != 16 for r in rows):
            raise InputError(f"{pp}: {len(rows)} lines for {len(colour)} colour frames; expected one line of "
                             "16 numbers (row-major 4x4 camera-to-world) per frame")
        poses = np.stack([rows[k].reshape(4, 4) for k in sel])
        used.append(pp)
    K = None
    if (folder / "intrinsics.txt").is_file():
        K = read_intrinsics(folder / "intrinsics.txt")
        used.append(folder / "intrinsics.txt")
    fps = meta.get("fps", 30.0)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (math.isfinite(fps) and fps > 0):
        raise InputError(f"{folder / 'meta.json'}: fps must be a number > 0 (frames per second), got {fps!r}")
    fps = float(fps)
    times = None
    if (folder / "timestamps.txt").is_file():  # optional: the frames' own times, one per colour frame
        tp = folder / "timestamps.txt"
        rows = [(n, ln.split()[0]) for n, ln in enumerate(tp.read_text().splitlines(), 1)
                if ln.strip() and not ln.lstrip().startswith("#")]
        try:
            t_all = np.array([float(x) for _, x in rows], np.float64)
        except ValueError:
            raise InputError(f"{tp}: could not parse; expected one time in seconds per line") from None
        if len(t_all) != len(colour) or not np.isfinite(t_all).all() or (np.diff(t_all) <= 0).any():
            raise InputError(f"{tp}: {len(t_all)} times for {len(colour)} colour frames; expected one finite, "
                             "increasing time in seconds per colour frame")
        times = t_all[sel]
        used.append(tp)
    return VideoInput(frames=frames, intrinsics=K, gt_depth=depth, gt_poses=poses, kind="generic",
                      source=str(folder), fps=fps / stride, timestamps=times, files=used)


def open_images(folder: Path, images: list[Path], stride, max_frames) -> VideoInput:
    sel = select_frames(len(images), stride, max_frames)
    files = [images[k] for k in sel]
    frames = read_frames(files, read_rgb, "image")
    used = list(files)
    K = None
    if (folder / "intrinsics.txt").is_file():
        K = read_intrinsics(folder / "intrinsics.txt")
        used.append(folder / "intrinsics.txt")
    return VideoInput(frames=frames, intrinsics=K, gt_depth=None, gt_poses=None, kind="images", source=str(folder),
                      fps=30.0 / stride, files=used)
