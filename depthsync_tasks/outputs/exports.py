"""Files a user takes away from a depth video: mp4, npz, 16-bit PNG, OpenEXR and PLY writers, the
robust colour range, the colour bar, point clouds, and the metric fit to sparse anchors. Every
writer also takes a video in parts (the ``*_frames`` writers, :class:`NpzWriter`, :class:`VoxelGrid`,
:class:`OrderStats`), so that a video of any length is exported with memory flat in its length,
to the same files as the whole-array writers.

The colours live in ``outputs.colour``, the point clouds in ``outputs.clouds`` and the atomic
writing in ``outputs.files``; their names are importable from here too.

Every writer writes under a temporary name in the destination folder and renames it into place
(``os.replace``; per-frame formats write a temporary folder and swap it in), so an interrupted
export never leaves a half-written file under a final name.

* :func:`depth_colour_video` ``(depth [T,H,W], rgb uint8 [T,H,W,3])``: RGB | colour-mapped depth |
  colour bar, uint8 ``[T,H,W',3]``. The colour map is matplotlib's ``turbo`` (:data:`COLOUR_MAP`)
  with **near = warm (red), far = cold (blue)**, over one robust range per video (the 2nd and
  98th percentiles of the valid depths of all frames), so colours do not flicker between frames.
  :func:`depth_colour_frames` makes the frames of a part of the video from that range;
  :class:`OrderStats` gives the range exactly (the values of ``np.percentile``) from two passes over
  the video in chunks (a histogram of the float32 bit patterns, then one inside the bins that hold
  the ranks asked for), as it gives the median of the fused cloud's voxel size.
* :func:`write_npz`: ``depth`` float32 ``[T,H,W]``, ``disparity``, ``intrinsics`` ``[3,3]``,
  ``fps``, ``timestamps`` (the export's) and ``meta`` (a JSON string: relative or metric, units, the
  conversion), the members of ``np.savez_compressed``; :func:`write_npz_frames` / :class:`NpzWriter`
  write ``[T,...]`` members from their chunks (an ``.npy`` header, then the chunks' bytes in C order,
  deflated as they come).
* :func:`write_png16`: a folder of 16-bit PNGs, ``value / scale`` = the stored quantity, the scale
  in ``depth.json`` beside them (0 = invalid).
* :func:`write_exr`: a folder of float32 OpenEXR files, via the ``OpenEXR`` package, the depth in
  two channels holding the same values (:data:`EXR_CHANNELS`): ``Y`` (the luminance channel, which
  OpenCV's EXR codec and FreeImage read as a single-channel float image; a file with only ``Z``
  reads as zeros there) and ``Z`` (the depth channel compositing tools, Nuke and Blender, look for).
* :func:`write_ply` / :func:`frame_points` / :func:`fused_points`: binary little-endian PLY with
  ``x y z`` float32 and ``red green blue`` uint8; camera axes x right, y down, z forward.
  :class:`FusedCloud` builds the fused cloud frame by frame (voxel sums in the points' order, so
  the same cloud as :func:`fused_points`).
* :func:`fit_anchors`: robust scale and shift of a disparity to metric anchors (RANSAC on pairs,
  then least squares on the inliers).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from depthsync_tasks.outputs.clouds import FusedCloud, VoxelGrid, frame_points, fused_points, voxel_subsample, write_ply
from depthsync_tasks.outputs.colour import (
    COLOUR_MAP,
    COLOUR_RANGE,
    OrderStats,
    colour_bar,
    colour_info,
    depth_colour_frames,
    depth_colour_video,
    robust_range,
)
from depthsync_tasks.outputs.files import atomic_file, atomic_folder

__all__ = ["COLOUR_MAP", "COLOUR_RANGE", "robust_range", "OrderStats", "colour_bar", "depth_colour_video",
           "depth_colour_frames", "colour_info", "write_npz", "write_npz_frames", "NpzWriter", "write_png16",
           "write_png16_frames", "png16_scale", "png16_scale_for_max", "EXR_CHANNELS", "write_exr", "write_exr_frames",
           "read_exr", "write_ply",
           "frame_points", "fused_points", "FusedCloud", "voxel_subsample", "VoxelGrid", "fit_anchors",
           "atomic_file", "atomic_folder", "frame_chunks", "relative_depth", "metric_depth", "sample_valid"]

# ---------------------------------------------------------------------- a video in chunks
def frame_chunks(frames: Any, T: int, size: int) -> Iterator[tuple[int, np.ndarray]]:
    """``(start, frames[start:start + size])`` of the first ``T`` frames, in order: lazy frames
    (``depthsync_tasks.inputs.lazy.LazyFrames``) walked once by their ``chunks`` (a video decodes
    once), anything else sliced."""
    walk = frames.chunks(size) if hasattr(frames, "chunks") else (
        (a, frames[a:a + size]) for a in range(0, len(frames), size))
    for a, chunk in walk:
        if a >= T:
            break
        yield a, np.asarray(chunk[:T - a])


def relative_depth(max_disparity: float, shift: float, min_disparity: float):
    """``convert(disparity [t,H,W] float32) -> (depth float32, disparity)``: the video's
    ``geometry.alignment.depth_from_disparity(disparity, shift, min_disparity)`` chunk by chunk, its
    floor from ``max_disparity`` (the maximum over all frames); each chunk's depth is the same
    frames of the whole video's conversion, bit for bit. Checks the arguments once, up front."""
    from depthsync_tasks.geometry.alignment import depth_from_disparity

    depth_from_disparity(np.ones(1, np.float32), shift, min_disparity, max_disparity=max_disparity)  # the checks
    return lambda disp: (np.asarray(depth_from_disparity(disp, shift, min_disparity, max_disparity=max_disparity),
                                    np.float32), disp)


def metric_depth(fit: dict[str, Any]):
    """``convert(disparity) -> (depth, disparity)`` float32, metric from ``fit``'s ``scale`` and
    ``shift`` in disparity space: ``depth = clip(1 / max(scale * disparity + shift, 1/max_depth),
    1e-3, max_depth)``, its disparity ``1 / depth``."""
    s, b, md = fit["scale"], fit["shift"], fit["max_depth"]

    def convert(disp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        depth = np.clip(1.0 / np.maximum(s * disp + b, 1.0 / md), 1e-3, md).astype(np.float32)
        return depth, (1.0 / depth).astype(np.float32)

    return convert


def sample_valid(read_depth: Callable[[int, int], np.ndarray], read_values: Callable[[int, int], np.ndarray], T: int,
                 k: int, exact_limit: int, chunk: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """``k`` pixels drawn at random (seed 0) from the valid (finite, > 0) pixels of a depth video
    ``[T,H,W]`` read by ``read_depth(a, b)``: ``(values, depth)`` float32 ``[k]`` there (``values``
    from ``read_values``, e.g. the disparity). Two passes in chunks: the valid pixels per frame, then
    the drawn ones by their rank among the valid pixels in C order. Up to ``exact_limit`` valid
    pixels the draw is ``default_rng(0).permutation(n)[:k]`` (the pixels ``argwhere`` of the whole
    video then that permutation give; 4 bytes per valid pixel); beyond it ``k`` ranks without
    replacement (``Generator.choice``, memory of ``k``): another, equally uniform sample."""
    ranges = [(a, min(T, a + chunk)) for a in range(0, T, chunk)]
    counts = np.zeros(T, np.int64)
    for a, b in ranges:
        g = np.asarray(read_depth(a, b))
        counts[a:b] = (np.isfinite(g) & (g > 0)).reshape(b - a, -1).sum(1)
    n = int(counts.sum())
    rng = np.random.default_rng(0)
    if n <= exact_limit:  # shuffling an arange is rng.permutation(n): the same draws whatever the int type
        perm = np.arange(n, dtype=np.int32 if n < 2**31 else np.int64)
        rng.shuffle(perm)
        ranks = perm[:k].astype(np.int64)
    else:
        ranks = rng.choice(n, k, replace=False)
    first = np.concatenate([[0], np.cumsum(counts)])
    x, z = np.empty(len(ranks), np.float32), np.empty(len(ranks), np.float32)
    for a, b in ranges:
        sel = np.flatnonzero((ranks >= first[a]) & (ranks < first[b]))
        if sel.size:
            g, d = np.asarray(read_depth(a, b)), np.asarray(read_values(a, b))
            pix = np.flatnonzero(np.isfinite(g) & (g > 0))[ranks[sel] - first[a]]
            x[sel], z[sel] = d.reshape(-1)[pix], g.reshape(-1)[pix]
    return x, z


# ---------------------------------------------------------------------- npz
def write_npz(path: str | os.PathLike[str], depth: np.ndarray, disparity: np.ndarray | None, intrinsics: np.ndarray,
              fps: float, meta: dict[str, Any]) -> Path:
    """``depth`` float32 [T,H,W], ``disparity`` float32 [T,H,W] (when given), ``intrinsics``
    float64 [3,3], ``fps`` float and ``meta`` (JSON text) in one compressed npz."""
    depth = np.asarray(depth, np.float32)
    return write_npz_frames(path, depth.shape, [depth], None if disparity is None else [disparity], intrinsics, fps,
                            meta)


def write_npz_frames(path: str | os.PathLike[str], shape: tuple[int, ...], depth: Iterable[np.ndarray],
                     disparity: Iterable[np.ndarray] | None, intrinsics: np.ndarray, fps: float,
                     meta: dict[str, Any], times: np.ndarray | None = None) -> Path:
    """:func:`write_npz` from ``depth`` and ``disparity`` given as chunks of frames (``[t,H,W]``
    each, in order, ``shape`` = ``[T,H,W]`` of all of them): the members of ``np.savez_compressed``
    (``depth``, ``intrinsics``, ``fps``, ``meta``, ``disparity``, and ``timestamps`` float64 ``[T]``
    seconds when ``times`` is given), written as the chunks come."""
    path = Path(path)
    with NpzWriter(path) as z:
        z.add_frames("depth", shape, np.float32, depth)
        z.add("intrinsics", np.asarray(intrinsics, np.float64))
        z.add("fps", np.float64(fps))
        z.add("meta", np.array(json.dumps(meta, sort_keys=True)))
        if disparity is not None:
            z.add_frames("disparity", shape, np.float32, disparity)
        if times is not None:
            z.add("timestamps", np.asarray(times, np.float64))
    return path


class NpzWriter:
    """``with NpzWriter(path) as z: z.add(name, array); z.add_frames(name, shape, dtype, chunks)``:
    an npz as ``np.savez_compressed`` writes it (a zip, deflated, zip64; member ``name.npy`` holds
    what ``np.save`` writes), under a temporary name renamed onto ``path`` at the end (removed on an
    error). :meth:`add_frames` writes a member from its chunks: the ``.npy`` header of the whole
    array (``numpy.lib.format``, version 1.0 as ``np.save`` chooses, 2.0 for a header too long),
    then each chunk's bytes in C order, so ``np.load`` reads the array the whole-array write gives."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)

    def __enter__(self) -> "NpzWriter":
        import zipfile

        self._atomic = atomic_file(self.path)
        tmp = self._atomic.__enter__()
        try:
            self._zip = zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True)
        except BaseException as exc:
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self._zip.close()
        finally:
            self._atomic.__exit__(exc_type, exc, tb)

    def add(self, name: str, array: Any) -> None:
        """Member ``name.npy``: ``array`` as ``np.save`` writes it."""
        with self._zip.open(f"{name}.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=True)

    def add_frames(self, name: str, shape: tuple[int, ...], dtype: Any, chunks: Iterable[np.ndarray]) -> None:
        """Member ``name.npy`` of an array of ``shape`` whose chunks along axis 0 come in order."""
        from numpy.lib import format as npy

        dtype = np.dtype(dtype)
        shape = tuple(int(s) for s in shape)
        header = {"descr": npy.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
        with self._zip.open(f"{name}.npy", "w", force_zip64=True) as f:
            try:
                npy.write_array_header_1_0(f, header)
            except ValueError:  # a header longer than version 1.0 holds (as np.save then writes 2.0)
                npy.write_array_header_2_0(f, header)
            done = 0
            for chunk in chunks:
                c = np.ascontiguousarray(chunk, dtype)
                if c.shape[1:] != shape[1:] or done + c.shape[0] > shape[0]:
                    raise ValueError(f"{name}: chunk of shape {c.shape} after {done} frames does not fit {shape}")
                f.write(memoryview(c.reshape(-1)).cast("B"))
                done += c.shape[0]
            if done != shape[0]:
                raise ValueError(f"{name}: {done} frames written, expected {shape[0]}")


# ---------------------------------------------------------------------- png16
def png16_scale(values: np.ndarray, metric: bool) -> float:
    """The PNG scale: TUM's 5000 per metre for metric depth up to 13.1 m, else the largest
    scale that keeps the largest value within 16 bits (65535)."""
    v = np.asarray(values)
    vmax = float(np.nanmax(np.where(np.isfinite(v), v, 0.0))) if v.size else 0.0
    return png16_scale_for_max(vmax, metric)


def png16_scale_for_max(vmax: float, metric: bool) -> float:
    """:func:`png16_scale` from the largest finite value (0 when none), e.g. a maximum over chunks."""
    if metric and vmax * 5000.0 <= 65535.0:
        return 5000.0
    return 65535.0 / vmax if vmax > 0 else 1.0


def write_png16(folder: str | os.PathLike[str], values: np.ndarray, meta: dict[str, Any], metric: bool) -> Path:
    """``folder/000000.png ...`` (uint16, ``round(value * scale)``, 0 = invalid) and ``folder/depth.json``
    holding ``scale`` and ``meta``."""
    v = np.asarray(values, np.float64)
    return write_png16_frames(folder, [v], png16_scale(v, metric), meta)


def write_png16_frames(folder: str | os.PathLike[str], chunks: Iterable[np.ndarray], scale: float,
                       meta: dict[str, Any]) -> Path:
    """:func:`write_png16` from chunks of frames (``[t,H,W]`` each, in order) and the video's
    ``scale`` (:func:`png16_scale_for_max` of the maximum over all chunks)."""
    import cv2

    folder = Path(folder)
    i = 0
    with atomic_folder(folder) as tmp:
        for chunk in chunks:
            for f in np.asarray(chunk, np.float64):
                q = np.where(np.isfinite(f) & (f > 0), np.clip(np.round(f * scale), 0, 65535), 0).astype(np.uint16)
                if not cv2.imwrite(str(tmp / f"{i:06d}.png"), q):
                    raise OSError(f"{tmp / f'{i:06d}.png'}: OpenCV could not write the PNG")
                i += 1
        side = {"scale": scale, "meaning": "value / scale = the stored quantity; 0 = invalid", "frames": i,
                "files": "NNNNNN.png, one per frame, 16-bit single channel", **meta}
        (tmp / "depth.json").write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")
    return folder


# ---------------------------------------------------------------------- exr
#: the channels of an exr export, each holding the depth: ``Y`` for image readers (OpenCV, imageio/FreeImage),
#: ``Z`` for compositing tools
EXR_CHANNELS = ("Y", "Z")


def write_exr(folder: str | os.PathLike[str], values: np.ndarray, meta: dict[str, Any]) -> Path:
    """``folder/000000.exr ...``: float32 channels ``Y`` and ``Z`` (:data:`EXR_CHANNELS`, the same
    depth) per frame (OpenEXR, ZIP compression) and ``folder/depth.json`` with ``meta``."""
    return write_exr_frames(folder, [np.asarray(values, np.float32)], meta)


def write_exr_frames(folder: str | os.PathLike[str], chunks: Iterable[np.ndarray], meta: dict[str, Any]) -> Path:
    """:func:`write_exr` from chunks of frames (``[t,H,W]`` each, in order)."""
    import OpenEXR

    folder = Path(folder)
    i = 0
    with atomic_folder(folder) as tmp:
        for chunk in chunks:
            for f in np.asarray(chunk, np.float32):
                header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
                f = np.ascontiguousarray(f)
                with OpenEXR.File(header, {c: f for c in EXR_CHANNELS}) as exr:
                    exr.write(str(tmp / f"{i:06d}.exr"))
                i += 1
        side = {"channels": {"Y": "depth (read by OpenCV, imageio/FreeImage)",
                             "Z": "the same depth (compositing tools: Nuke, Blender)"},
                "dtype": "float32", "frames": i, **meta}
        (tmp / "depth.json").write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")
    return folder


def read_exr(path: str | os.PathLike[str], channel: str = "Z") -> np.ndarray:
    """One channel of an OpenEXR file as a float32 ``[H,W]`` array."""
    import OpenEXR

    with OpenEXR.File(str(path)) as exr:
        return np.asarray(exr.channels()[channel].pixels, np.float32)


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
