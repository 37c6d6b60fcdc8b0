"""The ``tracks`` camera estimator: the project's visual odometry on point tracks
(``depthsync_tasks.geometry.odometry.track_odometry``), run over the whole video before the windows, so that
``known-cameras`` can take it with ``--cameras tracks`` like any other estimator (kept for comparison with
``colmap``; ``tracked-cameras`` runs the same odometry inside the anchoring instead, window after window).

The video is cut into chunks of ``window`` frames overlapping by ``overlap`` (the plan of the windows).
Each chunk is tracked (DIS optical flow on a grid, or Lucas-Kanade) and posed by the odometry, starting from
the poses the previous chunk gave the overlap frames, which fix its world frame and scale. Where that fails
(too little parallax across the overlap) the chunk's odometry starts afresh and its scale is linked to the
previous chunk's by the depths of the points both see from the overlap frames (the median ratio), its world
frame by the first overlap frame's pose. A chunk that can be linked to nothing (its overlap unposed) and the
frames of an odometry segment other than the chain's (split where few tracks carry it) are not registered:
their windows are left as predicted, never given a pose of another scale.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from depthsync_tasks.protocols import Cameras

TRACK_CAMERAS_VERSION = "1"

#: the odometry's scale: its points' median depth (a room's in metres, the units the post geometry's lr was
#: chosen in; ``anchoring.ODOMETRY_MEDIAN_DEPTH``)
MEDIAN_DEPTH = 3.0


def _point_depths(pts: np.ndarray, vis: np.ndarray, K: np.ndarray, c2w: np.ndarray,
                  frames: np.ndarray) -> dict[int, float]:
    """Per frame of ``frames`` (indices into the chunk, each posed), the median depth of the tracks
    triangulated with the chunk's poses that the frame sees."""
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import triangulate_tracks

    posed = np.isfinite(c2w).all(axis=(1, 2))
    w2c = invert_pose(np.where(posed[:, None, None], c2w, np.eye(4)))
    X, ok = triangulate_tracks(pts, vis & posed[None, :], K, w2c, min_views=2, min_parallax_deg=1.0)
    out: dict[int, float] = {}
    for t in frames:
        sel = ok & vis[:, t]
        if sel.sum() < 8:
            continue
        z = (X[sel] @ w2c[t, :3, :3].T + w2c[t, :3, 3])[:, 2]
        z = z[z > 0]
        if z.size >= 8:
            out[int(t)] = float(np.median(z))
    return out


class TrackCameras:
    """Options: ``window`` and ``overlap`` (the chunks, 90 and 30 frames), ``tracker`` (``dis``, default, or
    ``lk``), ``grid_spacing`` (the tracker's seeding grid in pixels of the frames it is given, 4: DIS at the
    processing resolution on the grid ``tracked-cameras`` uses at 4x), ``adjustment`` (the odometry's bundle
    adjustment, ``lbfgs`` or ``lm``), ``min_registered`` (fewer registered frames than this, 3, is a
    failure: none are used)."""

    name = "tracks"
    version = TRACK_CAMERAS_VERSION

    def __init__(self, window: int = 90, overlap: int = 30, tracker: str = "dis", grid_spacing: int = 4,
                 adjustment: str = "lbfgs", min_registered: int = 3):
        for opt, v, least in (("window", window, 8), ("overlap", overlap, 2), ("grid_spacing", grid_spacing, 2),
                              ("min_registered", min_registered, 2)):
            if not isinstance(v, int) or isinstance(v, bool) or v < least:
                raise ValueError(f"tracks: {opt} must be an integer >= {least}, got {v!r}")
        if overlap >= window:
            raise ValueError(f"tracks: overlap ({overlap}) must be smaller than window ({window})")
        if tracker not in ("dis", "lk"):
            raise ValueError(f"tracks: tracker must be 'dis' or 'lk', got {tracker!r}")
        if adjustment not in ("lbfgs", "lm"):
            raise ValueError(f"tracks: adjustment must be 'lbfgs' or 'lm', got {adjustment!r}")
        self.window, self.overlap, self.tracker, self.grid_spacing = window, overlap, tracker, grid_spacing
        self.adjustment, self.min_registered = adjustment, min_registered

    def _tracks(self, frames: np.ndarray):
        import torch

        from depthsync_tasks.tracking.opencv import DISFlowTracker, LucasKanadeTracker

        rgb = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float().div_(255.0)
        if self.tracker == "dis":
            tr = DISFlowTracker(grid_spacing=self.grid_spacing, border=self.grid_spacing)
        else:
            tr = LucasKanadeTracker(grid_spacing=self.grid_spacing)
        t = tr.track(rgb)
        return np.asarray(t.points, np.float64), np.asarray(t.visible, bool)

    def estimate(self, frames: np.ndarray, intrinsics: np.ndarray | None = None,
                 workdir: str | None = None) -> Cameras:
        from depthsync_tasks.geometry import default_intrinsics
        from depthsync_tasks.geometry.odometry import track_odometry
        from depthsync_tasks.method.windows import plan_windows

        T, H, W = (int(v) for v in frames.shape[:3])
        K = default_intrinsics(H, W) if intrinsics is None else np.asarray(intrinsics, np.float64)
        poses = np.tile(np.full((4, 4), np.nan), (T, 1, 1))
        depth_at: dict[int, float] = {}  # the chain's point depths at the last chunk's frames
        chunks: list[dict[str, Any]] = []
        for a, b in plan_windows(T, min(self.window, T), min(self.overlap, max(T - 1, 0))):
            pts, vis = self._tracks(frames[a:b])
            known = poses[a:b].copy()
            have = np.isfinite(known).all(axis=(1, 2))
            rec: dict[str, Any] = {"frames": [a, b], "tracks": int(pts.shape[0])}
            c2w = info = None
            if have.sum() >= 2:
                c2w, info = track_odometry(pts, vis, K, known_c2w=known, median_depth=MEDIAN_DEPTH,
                                           adjustment=self.adjustment)
                rec["start"] = "overlap" if not info.get("why") else "restart"
            if c2w is None or info.get("why"):
                c2w, info = track_odometry(pts, vis, K, median_depth=MEDIAN_DEPTH, adjustment=self.adjustment)
                rec["start"] = "first" if not poses[:b].size or not np.isfinite(poses).any() else "restart"
            if info.get("why"):
                rec["why"] = info["why"]
                chunks.append(rec)
                continue
            seg = np.asarray(info["segment"])
            if rec["start"] == "overlap":  # the chain's segment: the known frames'
                chain = int(seg[np.nonzero(have)[0][0]])
            else:
                counts = np.bincount(seg[seg >= 0])
                chain = int(np.argmax(counts)) if counts.size else -1
            keep = seg == chain
            c2w = np.where(keep[:, None, None], c2w, np.nan)
            if rec["start"] == "restart":
                common = [t for t in range(b - a) if have[t] and keep[t] and (a + t) in depth_at]
                mine = _point_depths(pts, vis, K, c2w, np.array(common, dtype=int))
                ratios = [depth_at[a + t] / mine[t] for t in common if t in mine and mine[t] > 0]
                if not ratios:
                    rec["why"] = "the restarted odometry shares no posed frame with points with the previous chunk"
                    chunks.append(rec)
                    depth_at = {}
                    continue
                s = float(np.median(ratios))
                c2w[:, :3, 3] *= s
                t0 = common[0]
                M = poses[a + t0] @ np.linalg.inv(c2w[t0])
                c2w = np.einsum("ij,tjk->tik", M, c2w)
                rec["linked_scale"] = s
            new = keep & ~have
            poses[a:b][new] = c2w[new]
            posed_now = np.isfinite(poses[a:b]).all(axis=(1, 2))
            rec["posed"] = int((keep & posed_now).sum())
            rec["reprojection_median"] = info.get("reprojection_median")
            depth_at = {a + t: d for t, d in
                        _point_depths(pts, vis, K, poses[a:b], np.nonzero(posed_now)[0]).items()}
            chunks.append(rec)
        registered = np.isfinite(poses).all(axis=(1, 2))
        info_out: dict[str, Any] = {"chunks": chunks, "tracker": self.tracker, "grid_spacing": self.grid_spacing,
                                    "intrinsics": "input" if intrinsics is not None else "default",
                                    "units": f"the odometry's (points' median depth {MEDIAN_DEPTH:g} in the first)"}
        n = int(registered.sum())
        info_out["registered"] = n
        if n < self.min_registered:
            info_out["why"] = next((c["why"] for c in chunks if c.get("why")), None) or \
                f"fewer than min_registered {self.min_registered} frames posed"
            registered[:] = False
            poses[:] = np.nan
        poses[~registered] = np.nan
        return Cameras(poses, K, registered, info_out)
