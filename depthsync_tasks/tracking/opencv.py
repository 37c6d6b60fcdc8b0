"""OpenCV point trackers: pyramidal Lucas-Kanade and DIS dense optical flow.

Both implement ``depthsync_tasks.protocols.PointTracker``:
``track(rgb [T,3,H,W] float in [0,1]) -> Tracks(points [N,T,2] float32 (x, y), visible [N,T] bool)``.

Semantics shared by both trackers:

* Points are tracked frame to frame (t -> t+1) and kept only where a forward-backward check passes
  (tracking the new position back to frame t lands within ``fb_threshold`` pixels of where it
  started) and the point stays inside the image. A point that fails is lost for good.
* Whenever fewer than ``max_points`` points are alive, new points are seeded in image regions that
  have no live point nearby (at least ``grid_spacing`` pixels away), so ``N`` grows along the video.
* A track is visible from the frame it was seeded in to the last frame it passed the checks in.
  Outside that span ``visible`` is False and ``points`` holds the nearest known position (the seed
  position before, the last tracked position after), so that every coordinate is finite.
* Pixel coordinates follow OpenCV: pixel centres at integer (x, y).

The algorithms are deterministic for a given input (no random sampling).
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from depthsync_tasks.protocols import Tracks
from depthsync_tasks.tracking.versions import DIS_VERSION, LK_VERSION

__all__ = ["LucasKanadeTracker", "DISFlowTracker", "LK_VERSION", "DIS_VERSION", "to_gray_uint8"]



def to_gray_uint8(rgb) -> np.ndarray:
    """RGB ``[T,3,H,W]`` float in [0,1] (torch or numpy) -> grey ``[T,H,W]`` uint8."""
    if isinstance(rgb, torch.Tensor):
        a = rgb.detach().to("cpu", torch.float32).numpy()
    else:
        a = np.asarray(rgb, dtype=np.float32)
    if a.ndim != 4 or a.shape[1] != 3:
        raise ValueError(f"rgb must be [T,3,H,W] float in [0,1], got shape {tuple(a.shape)}")
    if a.shape[0] < 1 or a.shape[2] < 8 or a.shape[3] < 8:
        raise ValueError(f"rgb must have T >= 1 frames of at least 8x8 pixels, got shape {tuple(a.shape)}")
    g = 0.299 * a[:, 0] + 0.587 * a[:, 1] + 0.114 * a[:, 2]
    return np.clip(np.round(g * 255.0), 0, 255).astype(np.uint8)


def _check_int(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    return int(value)


def _check_float(name: str, value, lo: float, strict: bool = True) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or (v <= lo if strict else v < lo):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {lo}, got {value!r}")
    return v


class _TrackBuffer:
    """Growing set of tracks: positions per frame and visibility, with nearest-known filling."""

    def __init__(self, T: int):
        self.T = T
        self.points: list[np.ndarray] = []  # per track [T,2]
        self.visible: list[np.ndarray] = []
        self.alive: list[int] = []  # indices of live tracks
        self.first: list[int] = []
        self.last: list[int] = []

    def seed(self, t: int, xy: np.ndarray) -> None:
        for p in np.asarray(xy, np.float32).reshape(-1, 2):
            k = len(self.points)
            pts = np.zeros((self.T, 2), np.float32)
            pts[:] = p
            vis = np.zeros(self.T, bool)
            vis[t] = True
            self.points.append(pts)
            self.visible.append(vis)
            self.alive.append(k)
            self.first.append(t)
            self.last.append(t)

    def alive_xy(self, t: int) -> np.ndarray:
        if not self.alive:
            return np.zeros((0, 2), np.float32)
        return np.stack([self.points[k][t] for k in self.alive]).astype(np.float32)

    def advance(self, t: int, new_xy: np.ndarray, keep: np.ndarray) -> None:
        """Set positions at frame ``t`` of the live tracks; those with ``keep`` False are lost."""
        still = []
        for k, p, ok in zip(self.alive, new_xy, keep):
            if ok:
                self.points[k][t:] = p
                self.visible[k][t] = True
                self.last[k] = t
                still.append(k)
        self.alive = still

    def result(self) -> Tracks:
        if not self.points:
            return Tracks(points=np.zeros((0, self.T, 2), np.float32), visible=np.zeros((0, self.T), bool))
        return Tracks(points=np.stack(self.points).astype(np.float32), visible=np.stack(self.visible))


def _free_mask(shape, xy: np.ndarray, radius: int, border: int) -> np.ndarray:
    """uint8 mask, 255 where a new point may be seeded: away from ``xy`` and from the border."""
    H, W = shape
    mask = np.zeros((H, W), np.uint8)
    mask[border:H - border, border:W - border] = 255
    for x, y in np.round(xy).astype(int):
        cv2.circle(mask, (int(x), int(y)), radius, 0, -1)
    return mask


class LucasKanadeTracker:
    """Pyramidal Lucas-Kanade on Shi-Tomasi corners with a forward-backward check and re-seeding.

    Args:
        max_points: most live points at any time (new ones are seeded up to this number).
        grid_spacing: minimum distance in pixels between seeded points and from live points.
        fb_threshold: forward-backward error in pixels above which a point is lost.
        win_size: LK window size (odd, pixels).
        pyramid_levels: LK pyramid levels above the base image.
        quality_level: Shi-Tomasi quality, relative to the best corner of the frame.
        reseed: seed new points where tracks were lost (False: only the first frame's points).
        border: no points are seeded within this many pixels of the image border.
    """

    name = "lk"
    version = LK_VERSION

    def __init__(self, max_points: int = 1000, grid_spacing: int = 8, fb_threshold: float = 1.0,
                 win_size: int = 21, pyramid_levels: int = 3, quality_level: float = 0.01,
                 reseed: bool = True, border: int = 4):
        self.max_points = _check_int("max_points", max_points, 1)
        self.grid_spacing = _check_int("grid_spacing", grid_spacing, 1)
        self.fb_threshold = _check_float("fb_threshold", fb_threshold, 0.0)
        self.win_size = _check_int("win_size", win_size, 3)
        if self.win_size % 2 == 0:
            raise ValueError(f"win_size must be odd, got {win_size}")
        self.pyramid_levels = _check_int("pyramid_levels", pyramid_levels, 0)
        self.quality_level = _check_float("quality_level", quality_level, 0.0)
        if self.quality_level >= 1.0:
            raise ValueError(f"quality_level must be in (0, 1), got {quality_level}")
        if not isinstance(reseed, bool):
            raise ValueError(f"reseed must be True or False, got {reseed!r}")
        self.reseed = reseed
        self.border = _check_int("border", border, 0)

    def __repr__(self) -> str:
        return (f"LucasKanadeTracker(max_points={self.max_points}, grid_spacing={self.grid_spacing}, "
                f"fb_threshold={self.fb_threshold}, win_size={self.win_size}, pyramid_levels={self.pyramid_levels})")

    def _detect(self, gray: np.ndarray, live: np.ndarray, budget: int) -> np.ndarray:
        if budget <= 0:
            return np.zeros((0, 2), np.float32)
        mask = _free_mask(gray.shape, live, self.grid_spacing, self.border)
        pts = cv2.goodFeaturesToTrack(gray, maxCorners=budget, qualityLevel=self.quality_level,
                                      minDistance=self.grid_spacing, mask=mask, blockSize=5)
        if pts is None:
            return np.zeros((0, 2), np.float32)
        pts = pts.reshape(-1, 2)
        # sub-pixel refinement of the corners
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.03)
        pts = cv2.cornerSubPix(gray, np.ascontiguousarray(pts, np.float32), (3, 3), (-1, -1), crit)
        return pts.reshape(-1, 2)

    def track(self, rgb: torch.Tensor) -> Tracks:
        """RGB ``[T,3,H,W]`` float in [0,1] -> :class:`Tracks` ``points [N,T,2]``, ``visible [N,T]``."""
        gray = to_gray_uint8(rgb)
        T, H, W = gray.shape
        buf = _TrackBuffer(T)
        buf.seed(0, self._detect(gray[0], np.zeros((0, 2)), self.max_points))
        lk = dict(winSize=(self.win_size, self.win_size), maxLevel=self.pyramid_levels,
                  criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01))
        for t in range(T - 1):
            p0 = buf.alive_xy(t)
            if len(p0):
                p1, st1, _ = cv2.calcOpticalFlowPyrLK(gray[t], gray[t + 1], p0.reshape(-1, 1, 2), None, **lk)
                pb, st2, _ = cv2.calcOpticalFlowPyrLK(gray[t + 1], gray[t], p1, None, **lk)
                p1, pb = p1.reshape(-1, 2), pb.reshape(-1, 2)
                fb = np.linalg.norm(pb - p0, axis=1)
                inside = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
                keep = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.fb_threshold) & inside
                buf.advance(t + 1, p1, keep)
            if self.reseed:
                live = buf.alive_xy(t + 1)
                buf.seed(t + 1, self._detect(gray[t + 1], live, self.max_points - len(live)))
        return buf.result()


class DISFlowTracker:
    """Grid points chained through OpenCV DIS optical flow, with a forward-backward check.

    Dense flow is computed forward (t -> t+1) and backward (t+1 -> t) between adjacent frames; a point
    moves by the bilinearly sampled forward flow and is kept when the backward flow at its new
    position brings it back within ``fb_threshold`` pixels. Grid cells left without a live point are
    re-seeded at their centre, where the image has texture (minimum eigenvalue of the structure
    tensor above ``min_texture``).

    Args:
        grid_spacing: spacing in pixels of the seeding grid (and minimum distance to live points).
        max_points: most live points at any time.
        fb_threshold: forward-backward error in pixels above which a point is lost.
        preset: DIS preset, ``"ultrafast"``, ``"fast"`` or ``"medium"``.
        min_texture: minimum eigenvalue (on [0,1] intensities, 5x5 window) for seeding; 0 seeds everywhere.
        reseed: seed new points where tracks were lost.
        border: no points are seeded within this many pixels of the image border.
    """

    name = "dis"
    version = DIS_VERSION
    _PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}

    def __init__(self, grid_spacing: int = 8, max_points: int = 4000, fb_threshold: float = 1.0,
                 preset: str = "medium", min_texture: float = 1e-4, reseed: bool = True, border: int = 4):
        self.grid_spacing = _check_int("grid_spacing", grid_spacing, 2)
        self.max_points = _check_int("max_points", max_points, 1)
        self.fb_threshold = _check_float("fb_threshold", fb_threshold, 0.0)
        if preset not in self._PRESETS:
            raise ValueError(f"preset must be one of {sorted(self._PRESETS)}, got {preset!r}")
        self.preset = preset
        self.min_texture = _check_float("min_texture", min_texture, 0.0, strict=False)
        if not isinstance(reseed, bool):
            raise ValueError(f"reseed must be True or False, got {reseed!r}")
        self.reseed = reseed
        self.border = _check_int("border", border, 0)

    def __repr__(self) -> str:
        return (f"DISFlowTracker(grid_spacing={self.grid_spacing}, max_points={self.max_points}, "
                f"fb_threshold={self.fb_threshold}, preset={self.preset!r})")

    def _seed_points(self, gray: np.ndarray, live: np.ndarray, budget: int) -> np.ndarray:
        if budget <= 0:
            return np.zeros((0, 2), np.float32)
        H, W = gray.shape
        s = self.grid_spacing
        b = max(self.border, 0)
        xs = np.arange(b + s / 2 - 0.5, W - b, s)
        ys = np.arange(b + s / 2 - 0.5, H - b, s)
        gx, gy = np.meshgrid(xs, ys)
        cand = np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)
        if self.min_texture > 0:
            eig = cv2.cornerMinEigenVal(gray.astype(np.float32) / 255.0, 5, 3)
            ci = np.clip(np.round(cand).astype(int), 0, [W - 1, H - 1])
            cand = cand[eig[ci[:, 1], ci[:, 0]] > self.min_texture]
        if len(live) and len(cand):
            occ = np.zeros((H, W), np.uint8)
            for x, y in np.round(live).astype(int):
                cv2.circle(occ, (int(x), int(y)), s - 1, 1, -1)
            ci = np.clip(np.round(cand).astype(int), 0, [W - 1, H - 1])
            cand = cand[occ[ci[:, 1], ci[:, 0]] == 0]
        return cand[:budget]

    @staticmethod
    def _sample(flow: np.ndarray, xy: np.ndarray) -> np.ndarray:
        m = np.ascontiguousarray(xy, np.float32).reshape(1, -1, 2)
        out = cv2.remap(flow, m[..., 0], m[..., 1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(-1, 2)

    def track(self, rgb: torch.Tensor) -> Tracks:
        """RGB ``[T,3,H,W]`` float in [0,1] -> :class:`Tracks` ``points [N,T,2]``, ``visible [N,T]``."""
        gray = to_gray_uint8(rgb)
        T, H, W = gray.shape
        dis = cv2.DISOpticalFlow_create(self._PRESETS[self.preset])
        buf = _TrackBuffer(T)
        buf.seed(0, self._seed_points(gray[0], np.zeros((0, 2)), self.max_points))
        for t in range(T - 1):
            p0 = buf.alive_xy(t)
            if len(p0):
                fwd = dis.calc(gray[t], gray[t + 1], None)
                bwd = dis.calc(gray[t + 1], gray[t], None)
                p1 = p0 + self._sample(fwd, p0)
                pb = p1 + self._sample(bwd, p1)
                fb = np.linalg.norm(pb - p0, axis=1)
                inside = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
                buf.advance(t + 1, p1, (fb < self.fb_threshold) & inside)
            if self.reseed:
                live = buf.alive_xy(t + 1)
                buf.seed(t + 1, self._seed_points(gray[t + 1], live, self.max_points - len(live)))
        return buf.result()


def endpoint_errors(tracks: Tracks, true_correspondence, gap: int = 1) -> np.ndarray:
    """End-point errors of ``tracks`` against known correspondences, over frame pairs ``gap`` apart.

    ``true_correspondence(i, j, pixels [M,2]) -> (points_j [M,2], visible [M])`` gives where pixels of
    frame ``i`` truly are in frame ``j`` (e.g. ``functools.partial(synthetic.true_correspondences,
    scene)``). For every track visible in frames ``i`` and ``i + gap`` whose point is truly visible in
    frame ``i + gap``, the error is ``|tracked - true|`` in pixels. Returns the errors, float64 ``[K]``.
    """
    if gap < 1:
        raise ValueError(f"gap must be >= 1, got {gap}")
    N, T = tracks.visible.shape
    errs = []
    for i in range(T - gap):
        j = i + gap
        sel = tracks.visible[:, i] & tracks.visible[:, j]
        if not sel.any():
            continue
        true_j, vis = true_correspondence(i, j, tracks.points[sel, i].astype(np.float64))
        errs.append(np.linalg.norm(tracks.points[sel, j] - true_j, axis=1)[vis])
    return np.concatenate(errs) if errs else np.zeros(0)
