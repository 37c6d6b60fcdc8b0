"""``post.anchor`` (the ``known-cameras`` preset): a window's frames anchored to its point tracks
triangulated with known camera poses (``depthsync_tasks.geometry.triangulation``).

Not the paper's method: DepthSync gets its cameras from PnP on the current depth, and so inherits the
depth's drift (``benchmarks/small_model_diagnose.py --checks anchors`` measures both). With cameras
from outside (a matchmove solve, a dataset's poses) every frame's scale and shift can be read off
the triangulated points instead.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from depthsync_tasks.protocols import Tracks

__all__ = ["anchor_window"]


def anchor_window(values: torch.Tensor, output_space: str, tracks: Tracks | None, K: Any, poses: Any, post: Any,
                  prev: Any | None, refine: Callable[[torch.Tensor], tuple[torch.Tensor, dict[str, Any]]] | None = None,
                  ) -> tuple[torch.Tensor, dict[str, Any]]:
    """``post.anchor``: each frame of ``values [T,H,W]`` fitted to the window's tracks triangulated
    with ``poses`` (camera-to-world ``[T,4,4]``), then mapped into the model's range by one affine map
    that the first anchored window fixes (``values ~ map_scale * anchored + map_shift`` over that window)
    and every later window reads from ``prev.info["post"]["anchor"]`` (so all windows share the poses'
    scale). ``refine(anchored) -> (values, info)``, when given, runs on the anchored values, in the
    poses' units, before the map (``post.geometry`` with ``post.anchor``: the geometry losses under the
    input's poses); its info is recorded under ``"geometry"``. A window in which too few tracks
    triangulate (no baseline, no usable poses) is left as predicted (not refined), and its record says why."""
    from depthsync_tasks.geometry.alignment import lstsq_scale_shift
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import anchor_values, triangulate_tracks

    if tracks is None or poses is None:
        raise ValueError("post.anchor (preset known-cameras) needs the window's point tracks and the input's camera "
                         f"poses; got tracks={'none' if tracks is None else 'given'}, poses={'none' if poses is None else 'given'}")
    T = values.shape[0]
    c2w = np.array(poses.detach().cpu() if isinstance(poses, torch.Tensor) else poses, dtype=np.float64)
    if c2w.shape != (T, 4, 4):
        raise ValueError(f"poses must be [T,4,4] camera-to-world matrices with T={T} (the window), got shape {c2w.shape}")
    # frames without a usable pose (NaN rows of a dataset's pose file, a singular matrix) see no track
    known = np.isfinite(c2w).all(axis=(1, 2))
    known[known] = np.abs(np.linalg.det(c2w[known, :3, :3])) > 1e-9
    c2w[~known] = np.eye(4)
    w2c = invert_pose(c2w)
    if K is None:
        from depthsync_tasks.geometry import default_intrinsics

        K = default_intrinsics(values.shape[1], values.shape[2])
    Kn = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
    pts = np.asarray(tracks.points, dtype=np.float64)
    vis = np.asarray(tracks.visible, dtype=bool) & known[None, :]
    X, ok = triangulate_tracks(pts, vis, Kn, w2c, min_parallax_deg=post.anchor_min_parallax_deg)
    info: dict[str, Any] = {"triangulated": int(ok.sum()), "tracks": int(len(ok)), "frames_without_pose": int((~known).sum())}
    raw = values.detach().cpu().double().numpy()
    prev_map = ((prev.info.get("post") or {}).get("anchor") or {}).get("map") if prev is not None else None
    try:
        anchored, ainfo = anchor_values(raw, pts, vis, Kn, w2c, X, ok, min_points=post.anchor_min_points,
                                        prior_points=post.anchor_prior_points, space=output_space,
                                        smooth_frames=post.anchor_smooth_frames)
    except ValueError as exc:  # too few points triangulated (no baseline, no poses), or no contrast: nothing to anchor to
        return values, {**info, "anchored": False, "why": str(exc), "map": prev_map}
    if refine is not None:
        refined, info["geometry"] = refine(torch.from_numpy(anchored).to(values))
        anchored = refined.detach().cpu().double().numpy()
    if prev_map is None:
        prev_map = [float(v) for v in lstsq_scale_shift(anchored, raw)]
    out = prev_map[0] * anchored + prev_map[1]
    info.update({"anchored": True, "map": prev_map, "anchored_frames": ainfo["anchored_frames"],
                 "points_median": float(np.median(ainfo["points"])), "window_fit": list(ainfo["window_fit"])})
    return torch.from_numpy(out).to(values), info
