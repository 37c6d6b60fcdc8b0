"""Point clouds of a depth video: per-frame clouds, the fused cloud (voxel-subsampled, also built
frame by frame: :class:`FusedCloud`), and binary PLY files (``x y z`` float32, ``red green blue``
uint8; camera axes x right, y down, z forward).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from depthsync_tasks.outputs.files import atomic_file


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
