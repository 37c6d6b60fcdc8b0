"""Files a user takes away from a depth video: mp4, npz, 16-bit PNG, OpenEXR and PLY writers, the
robust colour range, the colour bar, point clouds, and the metric fit to sparse anchors.

Every writer writes under a temporary name in the destination folder and renames it into place
(``os.replace``; per-frame formats write a temporary folder and swap it in), so an interrupted
export never leaves a half-written file under a final name.

* :func:`depth_colour_video` ``(depth [T,H,W], rgb uint8 [T,H,W,3])``: RGB | colour-mapped depth |
  colour bar, uint8 ``[T,H,W',3]``. The colour map is matplotlib's ``turbo`` (:data:`COLOUR_MAP`)
  with **near = warm (red), far = cold (blue)**, over one robust range per video (the 2nd and
  98th percentiles of the valid depths of all frames), so colours do not flicker between frames.
* :func:`write_npz`: ``depth`` float32 ``[T,H,W]``, ``disparity``, ``intrinsics`` ``[3,3]``,
  ``fps`` and ``meta`` (a JSON string: relative or metric, units, the conversion).
* :func:`write_png16`: a folder of 16-bit PNGs, ``value / scale`` = the stored quantity, the scale
  in ``depth.json`` beside them (0 = invalid).
* :func:`write_exr`: a folder of float32 single-channel (``Z``) OpenEXR files, via the ``OpenEXR``
  package (OpenCV's registry wheels are built without an EXR codec; imageio needs a FreeImage
  binary downloaded at run time).
* :func:`write_ply` / :func:`frame_points` / :func:`fused_points`: binary little-endian PLY with
  ``x y z`` float32 and ``red green blue`` uint8; camera axes x right, y down, z forward.
* :func:`fit_anchors`: robust scale and shift of a disparity to metric anchors (RANSAC on pairs,
  then least squares on the inliers).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from depthsync_tasks.outputs.visualize import _lut, colorize

__all__ = ["COLOUR_MAP", "robust_range", "colour_bar", "depth_colour_video", "write_npz", "write_png16",
           "png16_scale", "write_exr", "read_exr", "write_ply", "frame_points", "fused_points", "voxel_subsample",
           "fit_anchors", "atomic_file", "atomic_folder"]

#: the colour map of the mp4 export (matplotlib name); near is warm
COLOUR_MAP = "turbo"


# ---------------------------------------------------------------------- atomic writing
class atomic_file:
    """``with atomic_file(path) as tmp: write(tmp)``: ``tmp`` is a hidden name in the same folder
    with the same suffix; renamed onto ``path`` on success, removed on error."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)

    def __enter__(self) -> Path:
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=f".tmp{self.path.suffix}", dir=self.path.parent)
        os.close(fd)
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)


class atomic_folder:
    """``with atomic_folder(path) as tmp: fill(tmp)``: a hidden temporary folder beside ``path``,
    swapped in for ``path`` on success (an older ``path`` is removed after the swap), removed on error."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)

    def __enter__(self) -> Path:
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent))
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return
        old = None
        if self.path.exists():
            old = self.path.parent / f".{self.path.name}.old-{os.getpid()}"
            os.replace(self.path, old)
        os.replace(self.tmp, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------- colour
def robust_range(values: np.ndarray, lo: float = 2.0, hi: float = 98.0) -> tuple[float, float]:
    """The ``lo``/``hi`` percentiles of the finite, positive values of all frames."""
    v = np.asarray(values, np.float64)
    ok = v[np.isfinite(v) & (v > 0)]
    if ok.size == 0:
        return 0.0, 1.0
    a, b = np.percentile(ok, [lo, hi])
    return float(a), float(b if b > a else a + 1e-6)


def colour_bar(height: int, vmin: float, vmax: float, unit: str, width: int = 16, label_width: int = 76) -> np.ndarray:
    """uint8 ``[height, width + label_width, 3]``: the colour map top = near (``vmin``, warm) to
    bottom = far (``vmax``), with the two values and the unit written beside it."""
    import cv2

    t = np.linspace(1.0, 0.0, height)  # top warm
    bar = _lut(COLOUR_MAP)[np.round(t * 255).astype(np.int64)]  # [height,3]
    out = np.zeros((height, width + label_width, 3), np.uint8)
    out[:, :width] = bar[:, None, :]
    scale = max(0.3, min(0.45, height / 400))
    for text, y in ((f"{vmin:.3g}", int(14 * scale / 0.4)), (f"{vmax:.3g}", height - 4), (unit, height // 2)):
        cv2.putText(out, text, (width + 3, max(10, y)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def depth_colour_video(depth: np.ndarray, rgb: np.ndarray, unit: str, valid: np.ndarray | None = None,
                       gap: int = 2) -> tuple[np.ndarray, dict[str, Any]]:
    """RGB, colour-mapped depth (near warm) and a colour bar side by side -> (uint8 ``[T,H,W',3]``,
    ``{"colour_map", "vmin", "vmax", "range"}``). ``depth [T,H,W]``; ``rgb`` uint8 ``[T,H,W,3]``."""
    d = np.asarray(depth, np.float64)
    rgb = np.asarray(rgb, np.uint8)
    if d.ndim != 3 or rgb.shape != d.shape + (3,):
        raise ValueError(f"depth [T,H,W] and rgb [T,H,W,3] must match, got {d.shape} and {rgb.shape}")
    ok = np.isfinite(d) & (d > 0) if valid is None else np.asarray(valid, bool)
    vmin, vmax = robust_range(np.where(ok, d, np.nan))
    colour = colorize(d, invert=True, vmin=vmin, vmax=vmax, cmap=COLOUR_MAP, mask=ok)  # near (small) = warm
    T, H, W = d.shape
    bar = colour_bar(H, vmin, vmax, unit)
    sep = np.zeros((T, H, gap, 3), np.uint8)
    frames = np.concatenate([rgb, sep, colour, sep, np.broadcast_to(bar, (T,) + bar.shape)], axis=2)
    info = {"colour_map": f"matplotlib {COLOUR_MAP}, near = warm (red), far = cold (blue)", "vmin": vmin,
            "vmax": vmax, "range": "2nd-98th percentile of the valid depths of all frames (one range per video)"}
    return np.ascontiguousarray(frames), info


# ---------------------------------------------------------------------- npz
def write_npz(path: str | os.PathLike[str], depth: np.ndarray, disparity: np.ndarray | None, intrinsics: np.ndarray,
              fps: float, meta: dict[str, Any]) -> Path:
    """``depth`` float32 [T,H,W], ``disparity`` float32 [T,H,W] (when given), ``intrinsics``
    float64 [3,3], ``fps`` float and ``meta`` (JSON text) in one compressed npz."""
    arrays: dict[str, Any] = {"depth": np.asarray(depth, np.float32), "intrinsics": np.asarray(intrinsics, np.float64),
                              "fps": np.float64(fps), "meta": np.array(json.dumps(meta, sort_keys=True))}
    if disparity is not None:
        arrays["disparity"] = np.asarray(disparity, np.float32)
    path = Path(path)
    with atomic_file(path) as tmp:
        np.savez_compressed(tmp, **arrays)
    return path


# ---------------------------------------------------------------------- png16
def png16_scale(values: np.ndarray, metric: bool) -> float:
    """The PNG scale: TUM's 5000 per metre for metric depth up to 13.1 m, else the largest
    scale that keeps the largest value within 16 bits (65535)."""
    v = np.asarray(values)
    vmax = float(np.nanmax(np.where(np.isfinite(v), v, 0.0))) if v.size else 0.0
    if metric and vmax * 5000.0 <= 65535.0:
        return 5000.0
    return 65535.0 / vmax if vmax > 0 else 1.0


def write_png16(folder: str | os.PathLike[str], values: np.ndarray, meta: dict[str, Any], metric: bool) -> Path:
    """``folder/000000.png ...`` (uint16, ``round(value * scale)``, 0 = invalid) and ``folder/depth.json``
    holding ``scale`` and ``meta``."""
    import cv2

    v = np.asarray(values, np.float64)
    scale = png16_scale(v, metric)
    folder = Path(folder)
    with atomic_folder(folder) as tmp:
        for i, f in enumerate(v):
            q = np.where(np.isfinite(f) & (f > 0), np.clip(np.round(f * scale), 0, 65535), 0).astype(np.uint16)
            if not cv2.imwrite(str(tmp / f"{i:06d}.png"), q):
                raise OSError(f"{tmp / f'{i:06d}.png'}: OpenCV could not write the PNG")
        side = {"scale": scale, "meaning": "value / scale = the stored quantity; 0 = invalid", "frames": int(v.shape[0]),
                "files": "NNNNNN.png, one per frame, 16-bit single channel", **meta}
        (tmp / "depth.json").write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")
    return folder


# ---------------------------------------------------------------------- exr
def write_exr(folder: str | os.PathLike[str], values: np.ndarray, meta: dict[str, Any]) -> Path:
    """``folder/000000.exr ...``: float32 channel ``Z`` per frame (OpenEXR, ZIP compression) and
    ``folder/depth.json`` with ``meta``."""
    import OpenEXR

    v = np.asarray(values, np.float32)
    folder = Path(folder)
    with atomic_folder(folder) as tmp:
        for i, f in enumerate(v):
            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            with OpenEXR.File(header, {"Z": np.ascontiguousarray(f)}) as exr:
                exr.write(str(tmp / f"{i:06d}.exr"))
        side = {"channel": "Z", "dtype": "float32", "frames": int(v.shape[0]), **meta}
        (tmp / "depth.json").write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")
    return folder


def read_exr(path: str | os.PathLike[str], channel: str = "Z") -> np.ndarray:
    """One channel of an OpenEXR file as a float32 ``[H,W]`` array."""
    import OpenEXR

    with OpenEXR.File(str(path)) as exr:
        return np.asarray(exr.channels()[channel].pixels, np.float32)


# ---------------------------------------------------------------------- ply
def frame_points(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Back-projection of one frame: ``depth [H,W]``, ``rgb`` uint8 ``[H,W,3]``, ``K [3,3]`` ->
    (points float32 ``[N,3]`` camera axes, colours uint8 ``[N,3]``) of the valid pixels (finite,
    > 0), every ``step``-th pixel in x and y."""
    d = np.asarray(depth, np.float64)[::step, ::step]
    v, u = np.mgrid[0:depth.shape[0]:step, 0:depth.shape[1]:step].astype(np.float64)
    ok = np.isfinite(d) & (d > 0)
    z = d[ok]
    x = (u[ok] - K[0, 2]) * z / K[0, 0]
    y = (v[ok] - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], -1).astype(np.float32), np.asarray(rgb)[::step, ::step][ok].astype(np.uint8)


def voxel_subsample(points: np.ndarray, colours: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel of size ``voxel``: the mean position and colour of its points."""
    if voxel <= 0 or len(points) == 0:
        return points, colours
    idx = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    n = len(counts)
    pos = np.zeros((n, 3))
    col = np.zeros((n, 3))
    np.add.at(pos, inverse, points)
    np.add.at(col, inverse, colours.astype(np.float64))
    return (pos / counts[:, None]).astype(np.float32), np.round(col / counts[:, None]).astype(np.uint8)


def fused_points(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, c2w: np.ndarray, every: int = 10,
                 voxel: float | None = None, step: int = 2) -> tuple[np.ndarray, np.ndarray, float]:
    """One cloud over the video in the world frame of ``c2w [T,4,4]``: frames ``0, every, 2*every...``
    back-projected (every ``step``-th pixel), moved by their poses, voxel-subsampled. ``voxel``
    defaults to 1 % of the median valid depth. Returns (points, colours, voxel)."""
    d = np.asarray(depth)
    if voxel is None:
        ok = d[np.isfinite(d) & (d > 0)]
        voxel = float(np.median(ok)) * 0.01 if ok.size else 0.0
    pts, cols = [], []
    for t in range(0, d.shape[0], max(1, int(every))):
        p, c = frame_points(d[t], rgb[t], K, step)
        P = np.asarray(c2w[t], np.float64)
        pts.append((p.astype(np.float64) @ P[:3, :3].T + P[:3, 3]).astype(np.float32))
        cols.append(c)
    points, colours = np.concatenate(pts), np.concatenate(cols)
    points, colours = voxel_subsample(points, colours, voxel)
    return points, colours, float(voxel)


def write_ply(path: str | os.PathLike[str], points: np.ndarray, colours: np.ndarray, comments: list[str] = ()) -> Path:
    """Binary little-endian PLY: vertex ``x y z`` float32, ``red green blue`` uint8."""
    pts = np.asarray(points, np.float32)
    cols = np.asarray(colours, np.uint8)
    if pts.ndim != 2 or pts.shape[1] != 3 or cols.shape != pts.shape:
        raise ValueError(f"points and colours must both be [N,3], got {pts.shape} and {cols.shape}")
    rec = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                                    ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["red"], rec["green"], rec["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    head = ["ply", "format binary_little_endian 1.0"]
    head += [f"comment {' '.join(str(c).split())}" for c in comments]
    head += [f"element vertex {len(pts)}", "property float x", "property float y", "property float z",
             "property uchar red", "property uchar green", "property uchar blue", "end_header"]
    path = Path(path)
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(("\n".join(head) + "\n").encode("ascii"))
            f.write(rec.tobytes())
    return path


# ---------------------------------------------------------------------- anchors
def fit_anchors(disparity: np.ndarray, depth: np.ndarray, threshold: float = 0.1, trials: int = 500,
                seed: int = 0) -> dict[str, Any]:
    """Robust ``1 / depth ~ scale * disparity + shift`` over anchors (``disparity [N]`` the
    prediction at the anchors' pixels, ``depth [N]`` their metric depth): RANSAC over pairs with
    inliers those whose depth the fit reproduces within ``threshold`` (relative), then least
    squares on the inliers. Returns ``{"scale", "shift", "inliers", "anchors", "median_rel_error"}``."""
    x = np.asarray(disparity, np.float64).reshape(-1)
    z = np.asarray(depth, np.float64).reshape(-1)
    ok = np.isfinite(x) & np.isfinite(z) & (z > 0)
    x, z = x[ok], z[ok]
    if x.size < 2 or np.ptp(x) <= 0:
        raise ValueError(f"fit_anchors: needs at least 2 anchors with different predicted disparities, got {x.size}")
    y = 1.0 / z
    rng = np.random.default_rng(seed)

    def inliers(s: float, b: float) -> np.ndarray:
        pred = s * x + b
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.abs(1.0 / pred - z) / z
        return (pred > 0) & (rel < threshold)

    best = np.zeros(x.size, bool)
    for _ in range(trials):
        i, j = rng.choice(x.size, 2, replace=False)
        if x[i] == x[j]:
            continue
        s = (y[i] - y[j]) / (x[i] - x[j])
        b = y[i] - s * x[i]
        m = inliers(s, b)
        if m.sum() > best.sum():
            best = m
    if best.sum() < 2:
        best = np.ones(x.size, bool)
    for _ in range(2):  # least squares on the inliers, inliers again
        A = np.stack([x[best], np.ones(int(best.sum()))], -1)
        s, b = np.linalg.lstsq(A, y[best], rcond=None)[0]
        m = inliers(s, b)
        if m.sum() >= 2:
            best = m
    pred = s * x + b
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(1.0 / pred - z) / z
    return {"scale": float(s), "shift": float(b), "inliers": int(best.sum()), "anchors": int(x.size),
            "median_rel_error": float(np.nanmedian(rel[best]))}
