"""Files a user takes away from a depth video: mp4, npz, 16-bit PNG, OpenEXR and PLY writers, the
robust colour range, the colour bar, point clouds, and the metric fit to sparse anchors. Every
writer also takes a video in parts (the ``*_frames`` writers, :class:`NpzWriter`, :class:`VoxelGrid`,
:class:`OrderStats`), so that a video of any length is exported with memory flat in its length,
to the same files as the whole-array writers.

Why this module is long: each format's whole-array writer and its writer of a video in parts sit
side by side (the first calls the second), so that the two cannot drift apart.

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
  ``fps`` and ``meta`` (a JSON string: relative or metric, units, the conversion), the members of
  ``np.savez_compressed``; :func:`write_npz_frames` / :class:`NpzWriter` write ``[T,...]`` members
  from their chunks (an ``.npy`` header, then the chunks' bytes in C order, deflated as they come).
* :func:`write_png16`: a folder of 16-bit PNGs, ``value / scale`` = the stored quantity, the scale
  in ``depth.json`` beside them (0 = invalid).
* :func:`write_exr`: a folder of float32 single-channel (``Z``) OpenEXR files, via the ``OpenEXR``
  package (OpenCV's registry wheels are built without an EXR codec; imageio needs a FreeImage
  binary downloaded at run time).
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
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from depthsync_tasks.outputs.visualize import _lut, colorize

__all__ = ["COLOUR_MAP", "COLOUR_RANGE", "robust_range", "OrderStats", "colour_bar", "depth_colour_video",
           "depth_colour_frames", "colour_info", "write_npz", "write_npz_frames", "NpzWriter", "write_png16",
           "write_png16_frames",
           "png16_scale", "png16_scale_for_max", "write_exr", "write_exr_frames", "read_exr", "write_ply",
           "frame_points", "fused_points", "FusedCloud", "voxel_subsample", "VoxelGrid", "fit_anchors",
           "atomic_file", "atomic_folder", "frame_chunks", "relative_depth", "metric_depth", "sample_valid"]

#: the colour map of the mp4 export (matplotlib name); near is warm
COLOUR_MAP = "turbo"
#: what the mp4's colour range is (its side file's ``range``)
COLOUR_RANGE = "2nd-98th percentile of the valid depths of all frames (one range per video)"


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


# ---------------------------------------------------------------------- colour
def robust_range(values: np.ndarray, lo: float = 2.0, hi: float = 98.0) -> tuple[float, float]:
    """The ``lo``/``hi`` percentiles of the finite, positive values of all frames."""
    v = np.asarray(values, np.float64)
    ok = v[np.isfinite(v) & (v > 0)]
    if ok.size == 0:
        return 0.0, 1.0
    a, b = np.percentile(ok, [lo, hi])
    return float(a), float(b if b > a else a + 1e-6)


class OrderStats:
    """Exact order statistics of the valid (finite, > 0) float32 values of a video seen in chunks,
    with memory independent of its length: the values ``np.percentile`` / ``np.median`` give on all
    of them at once, bit for bit.

    Pass 1, :meth:`add` on every chunk: counts by the high 16 bits of the float32 bit pattern (for
    positive floats the pattern's order is the value's order). :meth:`want` then names the
    percentiles / the median asked for; pass 2, :meth:`refine` on the same chunks again: counts by the
    low 16 bits inside the (at most six) bins holding their ranks. :meth:`percentile`,
    :meth:`median` and :meth:`robust_range` are then exact (numpy's ``linear`` interpolation between
    the two ranks around ``(n - 1) * q / 100``, as ``np.percentile`` computes it)."""

    _BINS = 1 << 16

    def __init__(self) -> None:
        self.n = 0
        self._hi = np.zeros(self._BINS, np.int64)
        self._where: dict[int, tuple[int, int]] = {}  # rank -> (high bin, rank inside it)
        self._lo: dict[int, np.ndarray] = {}  # high bin -> counts by the low 16 bits

    @staticmethod
    def _bits(values: np.ndarray) -> np.ndarray:
        v = np.asarray(values, np.float32).reshape(-1)
        return v[np.isfinite(v) & (v > 0)].view(np.uint32)

    def add(self, values: np.ndarray) -> None:
        """Pass 1: count ``values`` (any shape, float32; invalid ones left out)."""
        b = self._bits(values)
        self.n += int(b.size)
        self._hi += np.bincount(b >> 16, minlength=self._BINS)

    def _ranks(self, q: float) -> tuple[int, int, float]:
        """The ranks below and above ``np.percentile``'s virtual index of ``q`` and the weight."""
        v = (self.n - 1) * (float(q) / 100)
        if v >= self.n - 1:
            return self.n - 1, self.n - 1, v + 1.0
        i = int(np.floor(v))
        return i, i + 1, v - i

    def want(self, percentiles: tuple[float, ...] = (), median: bool = False) -> bool:
        """Name what is asked for after pass 1; True when pass 2 (:meth:`refine`) is needed."""
        ranks: list[int] = []
        if self.n:
            for q in percentiles:
                ranks += self._ranks(q)[:2]
            if median:
                ranks += [self.n // 2 - 1, self.n // 2] if self.n % 2 == 0 else [(self.n - 1) // 2]
        cum = np.cumsum(self._hi)
        for r in ranks:
            k = int(np.searchsorted(cum, r, side="right"))
            self._where[r] = (k, r - (int(cum[k - 1]) if k else 0))
            self._lo.setdefault(k, np.zeros(self._BINS, np.int64))
        return bool(self._lo)

    def refine(self, values: np.ndarray) -> None:
        """Pass 2: count ``values`` (the chunks of pass 1 again) inside the bins asked for."""
        if not self._lo:
            return
        b = self._bits(values)
        hi = b >> 16
        for k, counts in self._lo.items():
            counts += np.bincount(b[hi == k] & 0xFFFF, minlength=self._BINS)

    def value(self, rank: int) -> np.float32:
        """The value of ``rank`` (0 = the smallest), as ``np.sort(values)[rank]``."""
        k, r = self._where[rank]
        lo = int(np.searchsorted(np.cumsum(self._lo[k]), r, side="right"))
        return np.array([(k << 16) | lo], np.uint32).view(np.float32)[0]

    def percentile(self, q: float) -> float:
        """``np.percentile(values.astype(np.float64), q)`` (``linear``)."""
        i, j, t = self._ranks(q)
        a, b = float(self.value(i)), float(self.value(j))
        d = b - a
        return b - d * (1 - t) if t >= 0.5 else a + d * t  # numpy's _lerp

    def median(self) -> np.float32:
        """``np.median(values)`` of the float32 values (the mean of the two middle ones in float32)."""
        if self.n % 2:
            return self.value((self.n - 1) // 2)
        return np.float32(self.value(self.n // 2 - 1) + self.value(self.n // 2)) / np.float32(2)

    def robust_range(self, lo: float = 2.0, hi: float = 98.0) -> tuple[float, float]:
        """:func:`robust_range` of the values (``want(percentiles=(lo, hi))`` and pass 2 first)."""
        if self.n == 0:
            return 0.0, 1.0
        a, b = self.percentile(lo), self.percentile(hi)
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
    return depth_colour_frames(d, rgb, vmin, vmax, unit, valid=ok, gap=gap), colour_info(vmin, vmax)


def colour_info(vmin: float, vmax: float) -> dict[str, Any]:
    """What :func:`depth_colour_video` says about its colours: ``{"colour_map", "vmin", "vmax", "range"}``."""
    return {"colour_map": f"matplotlib {COLOUR_MAP}, near = warm (red), far = cold (blue)", "vmin": vmin,
            "vmax": vmax, "range": COLOUR_RANGE}


def depth_colour_frames(depth: np.ndarray, rgb: np.ndarray, vmin: float, vmax: float, unit: str,
                        valid: np.ndarray | None = None, gap: int = 2) -> np.ndarray:
    """The frames of :func:`depth_colour_video` for a part of the video (``depth [t,H,W]``, ``rgb``
    uint8 ``[t,H,W,3]``) with the video's colour range ``vmin``/``vmax`` -> uint8 ``[t,H,W',3]``."""
    d = np.asarray(depth, np.float64)
    rgb = np.asarray(rgb, np.uint8)
    if d.ndim != 3 or rgb.shape != d.shape + (3,):
        raise ValueError(f"depth [T,H,W] and rgb [T,H,W,3] must match, got {d.shape} and {rgb.shape}")
    ok = np.isfinite(d) & (d > 0) if valid is None else np.asarray(valid, bool)
    colour = colorize(d, invert=True, vmin=vmin, vmax=vmax, cmap=COLOUR_MAP, mask=ok)  # near (small) = warm
    T, H, W = d.shape
    bar = colour_bar(H, vmin, vmax, unit)
    sep = np.zeros((T, H, gap, 3), np.uint8)
    frames = np.concatenate([rgb, sep, colour, sep, np.broadcast_to(bar, (T,) + bar.shape)], axis=2)
    return np.ascontiguousarray(frames)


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
                     meta: dict[str, Any]) -> Path:
    """:func:`write_npz` from ``depth`` and ``disparity`` given as chunks of frames (``[t,H,W]``
    each, in order, ``shape`` = ``[T,H,W]`` of all of them): the members of ``np.savez_compressed``
    (``depth``, ``intrinsics``, ``fps``, ``meta``, ``disparity``), written as the chunks come."""
    path = Path(path)
    with NpzWriter(path) as z:
        z.add_frames("depth", shape, np.float32, depth)
        z.add("intrinsics", np.asarray(intrinsics, np.float64))
        z.add("fps", np.float64(fps))
        z.add("meta", np.array(json.dumps(meta, sort_keys=True)))
        if disparity is not None:
            z.add_frames("disparity", shape, np.float32, disparity)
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
def write_exr(folder: str | os.PathLike[str], values: np.ndarray, meta: dict[str, Any]) -> Path:
    """``folder/000000.exr ...``: float32 channel ``Z`` per frame (OpenEXR, ZIP compression) and
    ``folder/depth.json`` with ``meta``."""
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
                with OpenEXR.File(header, {"Z": np.ascontiguousarray(f)}) as exr:
                    exr.write(str(tmp / f"{i:06d}.exr"))
                i += 1
        side = {"channel": "Z", "dtype": "float32", "frames": i, **meta}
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
    """One point per occupied voxel of size ``voxel``: the mean position and colour of its points
    (voxels in ``np.unique``'s order of their integer coordinates)."""
    if voxel <= 0 or len(points) == 0:
        return points, colours
    grid = VoxelGrid(voxel)
    grid.add(points, colours)
    return grid.result()


class VoxelGrid:
    """:func:`voxel_subsample` of points given in parts (``add(points [n,3], colours [n,3])`` in
    order, then ``result()``): the same cloud as one call on all the points, bit for bit. Each
    voxel's sums are float64 additions in the points' order (``np.add.at``, continued from part to
    part) and the voxels come in ``np.unique``'s order. Parts are merged when ``batch`` points are
    pending (memory: the occupied voxels plus one batch, whatever the number of parts)."""

    def __init__(self, voxel: float, batch: int = 1 << 21):
        if not voxel > 0:
            raise ValueError(f"voxel must be > 0, got {voxel}")
        self.voxel, self.batch = float(voxel), int(batch)
        self._keys = np.zeros((0, 3), np.int64)
        self._pos, self._col, self._count = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._n = 0

    def add(self, points: np.ndarray, colours: np.ndarray) -> None:
        if len(points):
            self._pending.append((points, colours))
            self._n += len(points)
            if self._n >= self.batch:
                self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        points = np.concatenate([p for p, _ in self._pending])
        colours = np.concatenate([c for _, c in self._pending])
        self._pending, self._n = [], 0
        idx = np.floor(points / self.voxel).astype(np.int64)
        keys, inverse = np.unique(np.concatenate([self._keys, idx]), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        old, new = inverse[:len(self._keys)], inverse[len(self._keys):]
        pos, col, count = np.zeros((len(keys), 3)), np.zeros((len(keys), 3)), np.zeros(len(keys), np.int64)
        pos[old], col[old], count[old] = self._pos, self._col, self._count
        np.add.at(pos, new, points)
        np.add.at(col, new, colours.astype(np.float64))
        count += np.bincount(new, minlength=len(keys))
        self._keys, self._pos, self._col, self._count = keys, pos, col, count

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(points float32 ``[M,3]``, colours uint8 ``[M,3]``): one per occupied voxel."""
        self._merge()
        c = self._count[:, None]
        return (self._pos / c).astype(np.float32), np.round(self._col / c).astype(np.uint8)


class FusedCloud:
    """:func:`fused_points` built frame by frame: ``add(depth [H,W], rgb [H,W,3], K, c2w [4,4])`` for
    frames ``0, every, 2*every...`` in order, then ``result()`` -> (points, colours), the same cloud.
    ``voxel`` is the video's (1 % of the median valid depth of all frames: :class:`OrderStats`); with
    ``voxel`` 0 (no valid depth) the points are kept as they are."""

    def __init__(self, voxel: float, step: int = 2):
        self.voxel, self.step = float(voxel), int(step)
        self._grid = VoxelGrid(self.voxel) if self.voxel > 0 else None
        self._raw: list[tuple[np.ndarray, np.ndarray]] = []

    def add(self, depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> None:
        p, c = frame_points(depth, rgb, K, self.step)
        P = np.asarray(c2w, np.float64)
        p = (p.astype(np.float64) @ P[:3, :3].T + P[:3, 3]).astype(np.float32)
        if self._grid is not None:
            self._grid.add(p, c)
        else:
            self._raw.append((p, c))

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if self._grid is not None:
            return self._grid.result()
        if not self._raw:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        return np.concatenate([p for p, _ in self._raw]), np.concatenate([c for _, c in self._raw])


def fused_points(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, c2w: np.ndarray, every: int = 10,
                 voxel: float | None = None, step: int = 2) -> tuple[np.ndarray, np.ndarray, float]:
    """One cloud over the video in the world frame of ``c2w [T,4,4]``: frames ``0, every, 2*every...``
    back-projected (every ``step``-th pixel), moved by their poses, voxel-subsampled. ``voxel``
    defaults to 1 % of the median valid depth. Returns (points, colours, voxel)."""
    d = np.asarray(depth)
    if voxel is None:
        ok = d[np.isfinite(d) & (d > 0)]
        voxel = float(np.median(ok)) * 0.01 if ok.size else 0.0
    cloud = FusedCloud(voxel, step)
    for t in range(0, d.shape[0], max(1, int(every))):
        cloud.add(d[t], rgb[t], K, c2w[t])
    points, colours = cloud.result()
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
