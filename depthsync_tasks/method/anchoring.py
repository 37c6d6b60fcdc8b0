"""``post.anchor`` (the ``known-cameras`` preset): a window's frames anchored to its point tracks
triangulated with known camera poses (``depthsync_tasks.geometry.triangulation``).

Not the paper's method: DepthSync gets its cameras from PnP on the current depth, and so inherits the
depth's drift (``benchmarks/studies/small_model_diagnose/`` measures both). With cameras
from outside (a matchmove solve, a dataset's poses) every frame's scale and shift can be read off
the triangulated points instead.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from depthsync_tasks.protocols import Tracks

__all__ = ["anchor_window"]

#: the depth units of a reconstruction the odometry starts (``post.anchor_cameras = "tracks"``): its points'
#: median depth is set to this, a room's depth in metres, the units the post geometry's lr was chosen in
#: (``known-cameras``, with the input's poses in metres); the units are otherwise arbitrary
ODOMETRY_MEDIAN_DEPTH = 3.0


def _anchor_from_tracks(raw: np.ndarray, pts: np.ndarray, vis: np.ndarray, K: np.ndarray, post: Any, space: str,
                        prev: Any | None, prev_anchor: dict[str, Any], overlap: int, info: dict[str, Any]):
    """``post.anchor_cameras = "tracks"``: the anchored values ``[T,H,W]`` in the video's reference units
    (the first reconstruction's), their summary and the post geometry's cameras, or None (``info["why"]``).

    The odometry's segments (``track_odometry``: split where few tracks carry it) each have their own
    scale. Each is anchored on its own; segment ``k + 1``'s units are brought to segment ``k``'s by the
    ratio of the per-frame fitted scales on either side of the split (the model's disparity holds its
    scale over those few frames, the odometry's does not). The first segment takes the previous window's
    units when it starts from the overlap's cameras (``"unit"``), else its unit is fitted on the overlap,
    scale only, to the previous window's anchored values there (a restart); the first window's is 1."""
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import anchor_values, parallax_ratio, triangulate_tracks

    T = raw.shape[0]
    c2w, oinfo = _odometry(pts, vis, K, prev, prev_anchor, T, overlap, getattr(post, "anchor_chain", "cameras"),
                           getattr(post, "anchor_adjustment", "lbfgs"))
    info["odometry"] = oinfo
    info.update({"tracks": int(pts.shape[0]), "triangulated": 0})
    if oinfo.get("why"):
        info["why"] = oinfo["why"]
        return None
    seg = np.asarray(oinfo["segment"])
    posed = seg >= 0
    w2c = invert_pose(np.where(posed[:, None, None], c2w, np.eye(4)))
    scale, shift, counts = np.full(T, np.nan), np.full(T, np.nan), np.zeros(T, dtype=np.int64)
    units: list[float] = []
    segs: list[dict[str, Any]] = []
    motion: list[dict[str, float]] = []  # each segment's parallax_ratio info
    ends: list[tuple[int, int, list]] = []  # each anchored segment's first and last frame, its pooled end fits
    edge = int(getattr(post, "anchor_edge_frames", 0))
    shortest = int(getattr(post, "anchor_min_segment_frames", 0))
    for k in range(int(oinfo["segments"])):
        fr = seg == k
        if k > 0 and fr.sum() < shortest:
            segs.append({"frames": int(fr.sum()), "anchored": False,
                         "why": f"a segment of {int(fr.sum())} frames (post.anchor_min_segment_frames {shortest})"})
            units.append(float("nan"))
            continue
        v = vis & fr[None, :]
        X, ok = triangulate_tracks(pts, v, K, w2c, min_parallax_deg=post.anchor_min_parallax_deg)
        info["triangulated"] += int(ok.sum())
        motion.append(parallax_ratio(np.where(fr[:, None, None], w2c, np.nan), X, ok, v)[1])
        try:
            _, a = anchor_values(raw, pts, v, K, w2c, X, ok, min_points=post.anchor_min_points,
                                 prior_points=post.anchor_prior_points, space=space,
                                 smooth_frames=post.anchor_smooth_frames, edge_frames=edge)
        except ValueError as exc:
            segs.append({"frames": int(fr.sum()), "anchored": False, "why": str(exc)})
            units.append(float("nan"))
            continue
        own = fr & (a["points"] >= post.anchor_min_points)
        if not own.any():
            segs.append({"frames": int(fr.sum()), "anchored": False, "why": "no frame sees enough points"})
            units.append(float("nan"))
            continue
        idx = np.nonzero(fr)[0]
        sc_k, sh_k = a["scale"][idx], a["shift"][idx]
        # unit of this segment in the previous anchored segment's
        if any(np.isfinite(u) for u in units):
            if getattr(post, "anchor_link", "ratio") == "fits" and edge and ends and a["ends"]:
                # the two segments' pooled fits next to the split (one prediction across it), each applied to the
                # predicted values of the frames around the split: the scale that brings this one's onto the other's
                (_, f_prev, (_, (s0, t0))), f_next = ends[-1], int(idx[0])
                r = raw[max(f_prev - edge + 1, 0):min(f_next + edge, T)]
                mine, theirs = a["ends"][0][0] * r + a["ends"][0][1], s0 * r + t0
                ratio = float((mine * theirs).sum() / max((mine * mine).sum(), 1e-300))
            else:  # the fitted scales' ratio across the split
                last = np.nonzero(np.isfinite(scale))[0][-3:]
                first = sc_k[:3]
                ratio = float(np.median(scale[last]) / np.median(first)) if np.all(np.isfinite(first)) else float("nan")
            unit = ratio if np.isfinite(ratio) and ratio > 0 else float("nan")
            if not np.isfinite(unit):
                segs.append({"frames": int(fr.sum()), "anchored": False,
                             "why": "its scale cannot be linked to the previous segment's"})
                units.append(float("nan"))
                continue
        else:
            unit = 1.0
        units.append(unit)
        scale[idx], shift[idx] = unit * sc_k, unit * sh_k
        ends.append((int(idx[0]), int(idx[-1]), [(unit * x, unit * y) for x, y in a["ends"]]))
        counts[idx] = a["points"][idx]
        segs.append({"frames": int(fr.sum()), "anchored": True, "unit": unit,
                     "points_median": float(np.median(a["points"][idx]))})
    info["segments"] = segs
    why = _turning(motion, post, info)
    if why:
        info["why"] = why
        return None
    have = np.isfinite(scale)
    if not have.any():
        info["why"] = "no odometry segment could be anchored: " + "; ".join(s.get("why", "") for s in segs)
        return None
    # the first anchored segment's units in the video's reference units
    o = min(int(overlap), T)
    if oinfo["start"] == "known" and np.all(seg[oinfo["known_frames"]] == 0) and np.isfinite(units[0]):
        base = float(prev_anchor.get("unit", 1.0))
        info["unit_from"] = "overlap cameras"
    elif prev is not None and prev_anchor.get("map") is not None and o > 0:
        m = prev_anchor["map"]
        # the previous window in reference units
        prev_ref = (prev.values[-o:].detach().cpu().double().numpy() - m[1]) / m[0]
        idx = np.arange(T)
        s_i = np.interp(idx, idx[have], scale[have])[:o]
        t_i = np.interp(idx, idx[have], shift[have])[:o]
        mine = s_i[:, None, None] * raw[:o] + t_i[:, None, None]
        base = float((mine * prev_ref).sum() / max((mine * mine).sum(), 1e-300))
        info["unit_from"] = "overlap values (restart)"
        if not np.isfinite(base) or base <= 0:
            info["why"] = ("the restarted odometry's scale fits the previous window's with a non-positive factor "
                           f"({base:.3g})")
            return None
    else:
        base = 1.0
        info["unit_from"] = "first reconstruction"
    idx = np.arange(T)
    scale = base * np.interp(idx, idx[have], scale[have])
    shift = base * np.interp(idx, idx[have], shift[have])
    if ends and ends[0][2]:
        # frames before the first anchored segment and past the last (unposed, or seeing too few points) take
        # the pooled fit of its post.anchor_edge_frames nearest fitted frames, not the edge frame's own fit
        (f0, _, (head, _)), (_, f1, (_, tail)) = ends[0], ends[-1]
        scale[:f0], shift[:f0] = base * head[0], base * head[1]
        scale[f1 + 1:], shift[f1 + 1:] = base * tail[0], base * tail[1]
    anchored = scale[:, None, None] * raw + shift[:, None, None]
    # the last segment's cameras and unit go on to the next window; cameras in the reference units for the post geometry
    last = int(max(k for k in range(len(units)) if np.isfinite(units[k])))
    info["unit"] = base * units[last]
    info["cameras"] = [[float(x) for x in c2w[t].ravel()] if seg[t] == last else None for t in range(T)]
    cams = np.full((T, 4, 4), np.nan)
    if int(oinfo["segments"]) == 1 and np.isfinite(units[0]):
        cams = c2w.copy()
        cams[:, :3, 3] = cams[:, :3, 3] / (base * units[0])  # depth in reference units = odometry depth / unit
    return anchored, {"anchored_frames": int(have.sum()), "points": counts, "window_fit": [None, None]}, cams


def _turning(motion: list[dict[str, float]], post: Any, info: dict[str, Any]) -> str | None:
    """``post.anchor_min_parallax_ratio``: records in ``info["parallax_ratio"]`` the window's ratio of
    translation parallax to rotation over ``motion``, the :func:`parallax_ratio` infos of its parts (the
    odometry's segments, each in its own scale; one for the input's poses); the reason to leave the window as
    predicted when it is below the minimum, else None."""
    seen = [m for m in motion if np.isfinite(m["median_depth"])]
    moved = sum(m["path"] / m["median_depth"] for m in seen)
    turned = sum(np.radians(m["rotation_deg"]) for m in seen)
    ratio = moved / turned if turned > 0 else (float("inf") if moved > 0 else float("nan"))
    info["parallax_ratio"] = ratio if np.isfinite(ratio) else (None if np.isnan(ratio) else "inf")
    least = float(getattr(post, "anchor_min_parallax_ratio", 0.0))
    if least > 0 and np.isfinite(ratio) and ratio < least:
        return (f"the cameras mostly turn: translation parallax / rotation {ratio:.3f} < "
                f"post.anchor_min_parallax_ratio {least:g} (the points' depths would carry the rotation's errors)")
    return None


def _odometry(pts: np.ndarray, vis: np.ndarray, K: np.ndarray, prev: Any | None, prev_anchor: dict[str, Any],
              T: int, o: int, chain: str = "cameras", adjustment: str = "lbfgs") -> tuple[np.ndarray, dict[str, Any]]:
    """``post.anchor_cameras = "tracks"``: the window's cameras by visual odometry on its tracks, starting
    from the cameras the previous window's anchoring gave the overlap frames (its ``"cameras"``, one
    row of 16 numbers or None per frame) when it gave them all, else from scratch (a new scale)."""
    from depthsync_tasks.geometry.odometry import track_odometry

    known = None
    if prev is None or chain != "cameras":
        o = o if prev is not None else 0
    else:
        rows = prev_anchor.get("cameras")
        tail = rows[-o:] if o > 0 and rows is not None and len(rows) >= o else []
        have = [t for t, r in enumerate(tail) if r is not None]
        if o > 0 and 2 * len(have) >= o:
            # at least half the overlap posed in the previous window's last segment (its scale): they start this one
            known = np.full((T, 4, 4), np.nan)
            for t in have:
                known[t] = np.asarray(tail[t], dtype=np.float64).reshape(4, 4)
    c2w, info = track_odometry(pts, vis, K, known_c2w=known, median_depth=ODOMETRY_MEDIAN_DEPTH, adjustment=adjustment)
    if info.get("why") and known is not None:
        # the overlap's cameras give too little parallax to go on from: start again in a new scale
        c2w, info = track_odometry(pts, vis, K, median_depth=ODOMETRY_MEDIAN_DEPTH, adjustment=adjustment)
        info["chain_broken"] = True
    info["overlap"] = o
    info["known_frames"] = [] if known is None or info.get("chain_broken") else have
    return c2w, info


def anchor_window(values: torch.Tensor, output_space: str, tracks: Tracks | None, K: Any, poses: Any, post: Any,
                  prev: Any | None, refine: Callable[..., tuple[torch.Tensor, dict[str, Any]]] | None = None,
                  overlap: int = 0) -> tuple[torch.Tensor, dict[str, Any]]:
    """``post.anchor``: each frame of ``values [T,H,W]`` fitted to the window's tracks triangulated
    with ``poses`` (camera-to-world ``[T,4,4]``), then mapped into the model's range by one affine map
    that the first anchored window fixes (``values ~ map_scale * anchored + map_shift`` over that window)
    and every later window reads from ``prev.info["post"]["anchor"]`` (so all windows share the poses'
    scale). ``refine(anchored) -> (values, info)``, when given, runs on the anchored values, in the
    poses' units, before the map (``post.geometry`` with ``post.anchor``: the geometry losses under the
    input's poses); its info is recorded under ``"geometry"``. A window in which too few tracks
    triangulate (no baseline, no usable poses), or whose cameras turn much more than they move
    (``post.anchor_min_parallax_ratio``, :func:`~depthsync_tasks.geometry.triangulation.parallax_ratio`), is
    left as predicted (not refined), and its record says why.

    ``post.anchor_cameras = "tracks"`` (experimental): ``poses`` is not read; the cameras come from visual
    odometry on ``tracks`` (:func:`_anchor_from_tracks`), chained from window to window (``overlap``: the
    frames this window shares with ``prev``), and ``refine(anchored, cameras)`` gets them."""
    from depthsync_tasks.geometry.alignment import lstsq_scale_shift
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import anchor_values, parallax_ratio, triangulate_tracks
    from depthsync_tasks.method.fusion import model_scale

    from_tracks = getattr(post, "anchor_cameras", "input") == "tracks"

    def scored(out: torch.Tensor, record: dict[str, Any], m: Any) -> tuple[torch.Tensor, dict[str, Any]]:
        """``out`` and its record with ``model_scale``: the prediction against ``out`` about the map's shift
        (``fusion.model_scale``; 1 for a window left as predicted), what ``stitch.scale_fusion`` reads."""
        shift = float(m[1]) if m is not None else 0.0
        a = 1.0 if out is values else model_scale(out.detach().cpu().numpy(), raw, shift)
        return out, {**record, "model_scale": a if np.isfinite(a) else None}

    def left(record: dict[str, Any]) -> tuple[torch.Tensor, dict[str, Any]]:
        """The window left as predicted, with ``post.anchor_bridge`` fitted to the previous window's values
        on the overlap (scale and shift, least squares), so that the video's units go on through it."""
        o = min(int(overlap), T)
        if not getattr(post, "anchor_bridge", False) or prev is None or o <= 0 or prev_map is None:
            return scored(values, record, prev_map)
        a, b = lstsq_scale_shift(values[:o].detach().cpu().double(), prev.values[-o:].detach().cpu().double())
        a, b = float(a), float(b)
        if not (np.isfinite(a) and a > 0 and np.isfinite(b)):
            return scored(values, {**record, "bridge": None,
                                   "bridge_why": f"the overlap fits with a non-positive scale ({a:.3g})"},
                          prev_map)
        return scored(values * a + b, {**record, "bridge": [a, b]}, prev_map)

    if tracks is None or (poses is None and not from_tracks):
        raise ValueError("post.anchor (preset known-cameras) needs the window's point tracks and the input's camera "
                         f"poses; got tracks={'none' if tracks is None else 'given'}, "
                         f"poses={'none' if poses is None else 'given'}")
    T = values.shape[0]
    if K is None:
        from depthsync_tasks.geometry import default_intrinsics

        K = default_intrinsics(values.shape[1], values.shape[2])
    Kn = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
    pts = np.asarray(tracks.points, dtype=np.float64)
    prev_anchor = ((prev.info.get("post") or {}).get("anchor") or {}) if prev is not None else {}
    prev_map = prev_anchor.get("map")
    info: dict[str, Any] = {}
    raw = values.detach().cpu().double().numpy()
    if from_tracks:
        got = _anchor_from_tracks(raw, pts, np.asarray(tracks.visible, dtype=bool), Kn, post, output_space, prev,
                                  prev_anchor, overlap, info)
        if got is None:
            return left({**info, "anchored": False, "map": prev_map})
        anchored, ainfo, cams = got
    else:
        c2w = np.array(poses.detach().cpu() if isinstance(poses, torch.Tensor) else poses, dtype=np.float64)
        if c2w.shape != (T, 4, 4):
            raise ValueError(f"poses must be [T,4,4] camera-to-world matrices with T={T} (the window), "
                             f"got shape {c2w.shape}")
        # frames without a usable pose (NaN rows of a dataset's pose file, a singular matrix) see no track
        known = np.isfinite(c2w).all(axis=(1, 2))
        known[known] = np.abs(np.linalg.det(c2w[known, :3, :3])) > 1e-9
        c2w[~known] = np.eye(4)
        w2c = invert_pose(c2w)
        vis = np.asarray(tracks.visible, dtype=bool) & known[None, :]
        X, ok = triangulate_tracks(pts, vis, Kn, w2c, min_parallax_deg=post.anchor_min_parallax_deg)
        info.update({"triangulated": int(ok.sum()), "tracks": int(len(ok)), "frames_without_pose": int((~known).sum())})
        gates = (getattr(post, "anchor_min_registered", 0.0), getattr(post, "anchor_max_reprojection", 0.0),
                 getattr(post, "anchor_max_motion_error", 0.0), getattr(post, "anchor_max_size_spread", 0.0))
        if any(g > 0 for g in gates):  # estimated cameras' gates (depthsync_tasks.geometry.camera_quality)
            from depthsync_tasks.geometry.camera_quality import (camera_gate, relative_motion_check, track_reprojection,
                                                                 translation_size_check)

            rep = (track_reprojection(pts, vis, Kn, w2c, known, min_parallax_deg=post.anchor_min_parallax_deg)
                   if gates[1] > 0 else None)
            info["reprojection_px"] = None if rep is None else rep["median_px"]
            motion = None
            if gates[2] > 0:  # PnP on the prediction as depth (disparity inverted with no shift, as geometry's)
                from depthsync_tasks.geometry.alignment import depth_from_disparity

                depth = raw if output_space != "disparity" else (
                    depth_from_disparity(raw) if np.nanmax(raw) > 0 else np.full_like(raw, np.nan))  # none: unread
                motion = relative_motion_check(depth, pts, vis, Kn, w2c, known,
                                               pool=int(getattr(post, "anchor_motion_pool", 0)))
                info["motion"] = {k: (v if np.isfinite(v) else None) for k, v in motion.items()}
            size = None
            if gates[3] > 0:  # the triangulated points against the prediction, frame by frame
                size = translation_size_check(raw, pts, vis, w2c, X, ok, space=output_space)
                info["size"] = {k: (v if np.isfinite(v) else None) for k, v in size.items()}
            why = camera_gate(known, post, rep, motion, size)
            if why:
                return left({**info, "anchored": False, "why": why, "map": prev_map})
        why = _turning([parallax_ratio(np.where(known[:, None, None], w2c, np.nan), X, ok, vis)[1]], post, info)
        if why:
            return left({**info, "anchored": False, "why": why, "map": prev_map})
        try:
            anchored, ainfo = anchor_values(raw, pts, vis, Kn, w2c, X, ok, min_points=post.anchor_min_points,
                                            prior_points=post.anchor_prior_points, space=output_space,
                                            smooth_frames=post.anchor_smooth_frames,
                                            edge_frames=getattr(post, "anchor_edge_frames", 0))
        except ValueError as exc:
            # too few points triangulated (no baseline, no poses), or no contrast: nothing to anchor to
            return left({**info, "anchored": False, "why": str(exc), "map": prev_map})
    if refine is not None:
        a = torch.from_numpy(anchored).to(values)
        refined, info["geometry"] = refine(a, cams) if from_tracks else refine(a)
        anchored = refined.detach().cpu().double().numpy()
    if prev_map is None:
        prev_map = [float(v) for v in lstsq_scale_shift(anchored, raw)]
        if from_tracks and not prev_map[0] > 0:
            # the anchored window runs against the prediction, so the window keeps its prediction: on validation
            # walkthrough 9,100,001 (its baseline windows re-anchored offline) this gave AbsRel 0.293 against
            # 0.338 for a map by the two value ranges, which cannot flip but carried a wrong reconstruction on
            return scored(values, {**info, "anchored": False, "map": None,
                                   "why": "the anchored window maps onto the prediction with a non-positive scale "
                                          f"({prev_map[0]:.3g})"},
                          None)
    out = prev_map[0] * anchored + prev_map[1]
    info.update({"anchored": True, "map": prev_map, "anchored_frames": ainfo["anchored_frames"],
                 "points_median": float(np.median(ainfo["points"])), "window_fit": list(ainfo["window_fit"])})
    return scored(torch.from_numpy(out).to(values), info, prev_map)
