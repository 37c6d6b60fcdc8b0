"""How well a window's cameras explain its point tracks: the checks the anchoring makes before it trusts
estimated cameras (``post.anchor_min_registered``, ``post.anchor_max_reprojection``,
``post.anchor_max_motion_error``, ``post.anchor_max_size_spread``).

* :func:`track_reprojection` -- the median reprojection error (pixels) of the window's tracks, each
  triangulated with the cameras with no error threshold, so a camera that disagrees with the tracks shows
  as a large error instead of as tracks silently dropped.
* :func:`relative_motion_check` -- an independent, scale-free reading of the window's relative motion: the
  rotation between frames ``gap`` apart by PnP on the model's own predicted depth with the window's tracks,
  against the cameras' rotation between them, over the translation's parallax between them (the error that
  the triangulation would carry, against the motion it measures depth by).
* :func:`translation_size_check` -- whether the cameras' translations keep one size over the window: the
  tracks triangulated with the cameras against the model's own prediction, after the window's one affine map
  between them, frame by frame (a camera whose step is too long or too short for a stretch of the window puts
  that stretch's points too far or too near, by the same factor for every point it sees).
* :func:`camera_gate` -- the one-line reason a window's cameras are too poor to anchor to, or None.

Conventions as in :mod:`depthsync_tasks.geometry` (world-to-camera ``[T,4,4]``, pixels x right, y down).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from depthsync_tasks.geometry.camera import pixels_to_points, sample_bilinear
from depthsync_tasks.geometry.triangulation import check_intrinsics, check_tracks, triangulate_tracks

__all__ = ["MOTION_GAP", "camera_gate", "relative_motion_check", "track_reprojection", "translation_size_check"]

#: frames between the two of each pair :func:`relative_motion_check` reads (a window of 90 gives 80 pairs)
MOTION_GAP = 10


def track_reprojection(points: Any, visible: Any, K: Any, w2c: Any, posed: Any, min_views: int = 3,
                       min_parallax_deg: float = 2.0) -> dict[str, float]:
    """The tracks' reprojection error under the cameras of the ``posed [T]`` frames.

    Each track seen by at least ``min_views`` posed frames with ``min_parallax_deg`` between its first and
    last rays is triangulated (DLT) with no reprojection threshold; its error is the median over its views of
    the distance between the projected point and the tracked pixel (a point behind a camera that sees it
    counts as infinitely wrong).

    Returns:
        ``{"median_px", "tracks"}``: the median over the tracks of their errors (NaN when no track qualifies)
        and how many tracks it is over.
    """
    P = np.asarray(w2c, dtype=np.float64)
    ok_pose = np.asarray(posed, dtype=bool)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or ok_pose.shape != (P.shape[0],):
        raise ValueError(f"w2c must be [T,4,4] and posed [T] bool, got shapes {P.shape} and {ok_pose.shape}")
    pts, vis = check_tracks(points, visible, P.shape[0])
    Kn = check_intrinsics(K)
    P = np.where(ok_pose[:, None, None], P, np.eye(4))
    if not np.isfinite(P).all():
        raise ValueError("w2c: a posed frame's pose is not finite")
    v = vis & ok_pose[None, :]
    X, ok = triangulate_tracks(pts, v, Kn, P, min_views=min_views, min_parallax_deg=min_parallax_deg,
                               max_reprojection=np.inf)
    if not ok.any():
        return {"median_px": float("nan"), "tracks": 0}
    Xc = np.einsum("tij,nj->nti", P[:, :3, :3], X[ok]) + P[None, :, :3, 3]
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([Kn[0, 0] * Xc[..., 0] / z + Kn[0, 2], Kn[1, 1] * Xc[..., 1] / z + Kn[1, 2]], -1)
        err = np.linalg.norm(uv - pts[ok], axis=-1)
    err = np.where(z > 1e-9, err, np.inf)
    err = np.where(v[ok], err, np.nan)
    per_track = np.nanmedian(err, axis=1)
    return {"median_px": float(np.median(per_track)), "tracks": int(ok.sum())}


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def relative_motion_check(depth: Any, points: Any, visible: Any, K: Any, w2c: Any, posed: Any,
                          gap: int = MOTION_GAP, min_points: int = 12, reprojection_error: float = 2.0,
                          iterations: int = 200, seed: int = 0, pool: int = 0) -> dict[str, Any]:
    """The cameras' relative motion against an independent, scale-free reading of it.

    For each posed frame ``i`` and the first posed frame ``j >= i + gap`` (``gap`` shortened to ``T - 1`` in a
    shorter window; ``j = i + gap`` where every frame is posed), the tracks visible in both, back-projected
    with ``depth[i]`` (the model's own prediction, any units: its scale does not reach the rotation) and ``K``,
    give PnP-RANSAC (OpenCV, ``reprojection_error`` pixels, ``iterations``) the rotation ``R_pnp`` and
    translation ``t_pnp`` from camera ``i`` to camera ``j``.
    Against the cameras' own ``R_ij = R_j R_i^T``:

    * ``rotation_deg``: the median over the pairs of the angle of ``R_ij R_pnp^T``;
    * ``parallax_deg``: the median over the pairs of ``|t_pnp|`` over the median depth of the PnP points (the
      translation's parallax between the two views, in the depth's own units: free of scale);
    * ``ratio``: ``rotation_deg / parallax_deg``. A rotation error turns every ray by about its angle, so a
      ratio near 1 means the rotation's error is as large as the parallax the triangulation reads depth from:
      the triangulated points, and a depth anchored to them, are wrong by their own size;
    * ``direction_deg``: the median angle between the cameras' translation and PnP's (recorded, not gated:
      PnP's direction is poor where the parallax is small);
    * ``size_spread``: over the pairs, the 90th over the 10th percentile of ``|t_ij| / |t_pnp|``, the cameras'
      step against PnP's: 1 where the cameras' steps keep one scale (recorded, not gated: PnP's step on the
      predicted depth spreads 2-7x under the true cameras of the validation walk).

    With ``pool`` (frames, 0: off) the pairs are read at the gaps ``gap, 2 gap, 4 gap, ...`` up to ``pool``
    (each shortened to ``T - 1`` as ``gap`` is, so a shorter window reads its longest baseline) and pooled with
    their parallax as weight: ``rotation_deg`` and ``parallax_deg`` are then the means over all the pairs and
    ``ratio`` their quotient, the parallax-weighted mean of the pairs' ratios. PnP's rotation on the predicted
    depth errs by about a fixed angle where the parallax is small, so the longer baselines read the ratio
    with less of that error; ``gap`` is the shortest gap read.

    Returns:
        ``{"pairs", "gap", "rotation_deg", "parallax_deg", "ratio", "direction_deg", "size_spread"}``, the
        figures NaN where
        no pair could be read (fewer than ``min_points`` tracks, or PnP found no pose).
    """
    import cv2

    P = np.asarray(w2c, dtype=np.float64)
    ok_pose = np.asarray(posed, dtype=bool)
    d = np.asarray(depth, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or ok_pose.shape != (P.shape[0],) or d.ndim != 3 \
            or d.shape[0] != P.shape[0]:
        raise ValueError(f"depth must be [T,H,W], w2c [T,4,4] and posed [T] bool with one T, got shapes {d.shape}, "
                         f"{P.shape} and {ok_pose.shape}")
    pts, vis = check_tracks(points, visible, P.shape[0])
    Kn = check_intrinsics(K)
    T, H, W = d.shape
    g = int(min(gap, T - 1))
    nan = float("nan")
    out: dict[str, Any] = {"pairs": 0, "gap": g, "rotation_deg": nan, "parallax_deg": nan, "ratio": nan,
                           "direction_deg": nan, "size_spread": nan}
    if g < 1:
        return out
    cv2.setRNGSeed(int(seed))
    rot, par, dirs, sizes = [], [], [], []
    usable = np.nonzero(ok_pose & np.isfinite(P).all(axis=(1, 2)))[0]
    gaps = [g]
    while pool > 0 and gaps[-1] < min(int(pool), T - 1):
        gaps.append(min(2 * gaps[-1], int(pool), T - 1))
    pairs = [(int(i), int(later[0])) for k in gaps for i in usable
             for later in [usable[usable >= i + k]] if later.size]
    for i, j in pairs:
        sel = vis[:, i] & vis[:, j] & np.isfinite(pts[:, i]).all(1) & np.isfinite(pts[:, j]).all(1)
        xy, uv = pts[sel, i], pts[sel, j]
        inside = (xy[:, 0] >= 0) & (xy[:, 0] <= W - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= H - 1)
        xy, uv = xy[inside], uv[inside]
        if len(xy) < min_points:
            continue
        z = sample_bilinear(torch.from_numpy(d[i:i + 1]), torch.from_numpy(xy)[None])[0]
        good = (torch.isfinite(z) & (z > 0)).numpy()
        if good.sum() < min_points:
            continue
        xy, uv, z = xy[good], uv[good], z[torch.from_numpy(good)]
        X = pixels_to_points(torch.from_numpy(xy), z, Kn).numpy()
        try:
            found, rvec, tvec, inl = cv2.solvePnPRansac(X.reshape(-1, 1, 3), uv.reshape(-1, 1, 2), Kn, None,
                                                        iterationsCount=int(iterations),
                                                        reprojectionError=float(reprojection_error),
                                                        flags=cv2.SOLVEPNP_ITERATIVE)
        except cv2.error:
            continue
        if not found or inl is None or len(inl) < min_points:
            continue
        Rp = cv2.Rodrigues(rvec)[0]
        tp = np.asarray(tvec, dtype=np.float64).reshape(3)
        if not (np.isfinite(Rp).all() and np.isfinite(tp).all()):
            continue
        Rij = P[j, :3, :3] @ P[i, :3, :3].T
        tij = P[j, :3, 3] - Rij @ P[i, :3, 3]
        rot.append(_angle_deg(Rij @ Rp.T))
        par.append(float(np.degrees(np.linalg.norm(tp) / np.median(z[inl.ravel()]))))
        c = float(tij @ tp) / max(float(np.linalg.norm(tij) * np.linalg.norm(tp)), 1e-300)
        dirs.append(float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))))
        sizes.append(float(np.log(max(float(np.linalg.norm(tij)), 1e-300) / max(float(np.linalg.norm(tp)), 1e-300))))
    if not rot:
        return out
    r, p = (float(np.mean(rot)), float(np.mean(par))) if pool > 0 else (float(np.median(rot)), float(np.median(par)))
    out.update({"pairs": len(rot), "rotation_deg": r, "parallax_deg": p,
                "ratio": r / p if p > 0 else float("inf"), "direction_deg": float(np.median(dirs)),
                "size_spread": float(np.exp(np.subtract(*np.percentile(sizes, [90, 10]))))})
    return out


def translation_size_check(values: Any, points: Any, visible: Any, w2c: Any, X: Any, ok: Any,
                           space: str = "disparity", min_points: int = 8, min_frames: int = 4) -> dict[str, Any]:
    """Whether the cameras' translations keep one size over the window, read against the model's prediction.

    The triangulated tracks ``X, ok`` (``triangulation.triangulate_tracks`` with the cameras ``w2c``) give, in
    each frame that sees them, a target: the points' inverse depths (``space="disparity"``) or depths. One
    affine map of the prediction ``values [T,H,W]`` (sampled at the tracks' pixels) onto them is fitted over
    the whole window (least squares, reweighted 5 times against the relative residual's median, so a few wrong
    points do not move it); each frame's ratio is then the median over its points of the target over the
    mapped prediction. The scale of the cameras does not matter (the map takes it), only its consistency: a
    stretch of frames whose camera steps are ``s`` times too long has its points ``s`` times too far, its
    ratios off by ``s``, while within a window the model's prediction keeps one scale.

    Returns:
        ``{"frames", "points", "spread", "range"}``: how many frames see ``min_points`` points with a positive
        mapped prediction, how many tracks were triangulated, the 90th over the 10th percentile of the frames'
        ratios (1 where every frame agrees) and their largest over their smallest; ``spread`` and ``range`` NaN
        with fewer than ``min_frames`` such frames.
    """
    if space not in ("disparity", "depth"):
        raise ValueError(f"space must be 'disparity' or 'depth', got {space!r}")
    d = np.asarray(values, dtype=np.float64)
    P = np.asarray(w2c, dtype=np.float64)
    if d.ndim != 3 or P.shape != (d.shape[0], 4, 4):
        raise ValueError(f"values must be [T,H,W] and w2c [T,4,4] with one T, got shapes {d.shape} and {P.shape}")
    pts, vis = check_tracks(points, visible, d.shape[0])
    Xw, okv = np.asarray(X, dtype=np.float64), np.asarray(ok, dtype=bool)
    if Xw.shape != (pts.shape[0], 3) or okv.shape != (pts.shape[0],):
        raise ValueError(f"X must be [N,3] and ok [N] with N={pts.shape[0]} (the tracks), got {Xw.shape} and "
                         f"{okv.shape}")
    nan = float("nan")
    out: dict[str, Any] = {"frames": 0, "points": int(okv.sum()), "spread": nan, "range": nan}
    pred, target, frame = [], [], []
    for t in range(d.shape[0]):
        sel = okv & vis[:, t]
        if not sel.any():
            continue
        z = (Xw[sel] @ P[t, :3, :3].T + P[t, :3, 3])[:, 2]
        front = z > 1e-9
        if not front.any():
            continue
        p = sample_bilinear(torch.from_numpy(d[t:t + 1]), torch.from_numpy(pts[sel, t][front])[None])[0].numpy()
        good = np.isfinite(p)
        pred.append(p[good])
        target.append((1.0 / z[front] if space == "disparity" else z[front])[good])
        frame.append(np.full(int(good.sum()), t))
    if not pred:
        return out
    p, y, f = np.concatenate(pred), np.concatenate(target), np.concatenate(frame)
    A = np.stack([p, np.ones_like(p)], -1)
    w = np.ones_like(y)
    for _ in range(5):
        ab = np.linalg.lstsq(A * w[:, None], y * w, rcond=None)[0]
        r = np.abs(A @ ab - y) / np.maximum(np.abs(y), 1e-12)
        w = 1.0 / np.maximum(r / (np.median(r) + 1e-12), 1.0)
    mapped = A @ ab
    per = []
    for t in np.unique(f):
        m = (f == t) & (mapped > 0) & (y > 0)
        if m.sum() >= min_points:
            per.append(float(np.median(np.log(y[m] / mapped[m]))))
    out["frames"] = len(per)
    if len(per) >= min_frames:
        lo, hi = np.percentile(per, [10, 90])
        out.update({"spread": float(np.exp(hi - lo)), "range": float(np.exp(max(per) - min(per)))})
    return out


def camera_gate(posed: Any, post: Any, reprojection: dict[str, float] | None,
                motion: dict[str, Any] | None = None, size: dict[str, Any] | None = None) -> str | None:
    """Why the window's cameras are too poor to anchor to, or None: fewer of its frames posed than
    ``post.anchor_min_registered`` (a fraction), the tracks' median reprojection error
    (:func:`track_reprojection`) above ``post.anchor_max_reprojection`` pixels, or the cameras' relative
    rotation disagreeing with PnP on the predicted depth by more than ``post.anchor_max_motion_error`` times the
    translation's parallax (:func:`relative_motion_check`; a window where the motion could not be read at all
    is left as predicted too: nothing vouches for its cameras), or the frames' ratios of the triangulated points
    to the prediction spreading by more than ``post.anchor_max_size_spread`` (:func:`translation_size_check`;
    likewise where it cannot be read) (0: each check off)."""
    have = np.asarray(posed, dtype=bool)
    least = float(getattr(post, "anchor_min_registered", 0.0))
    if least > 0 and have.size and have.mean() < least:
        return (f"{int(have.sum())} of the window's {have.size} frames have a camera (post.anchor_min_registered "
                f"{least:g}): too few registered to anchor to")
    most = float(getattr(post, "anchor_max_reprojection", 0.0))
    if most > 0 and reprojection is not None and np.isfinite(reprojection["median_px"]) \
            and reprojection["median_px"] > most:
        return (f"the tracks reproject under the cameras with a median error of {reprojection['median_px']:.3g} px "
                f"(post.anchor_max_reprojection {most:g}): the cameras do not explain the tracks")
    worst = float(getattr(post, "anchor_max_motion_error", 0.0))
    if worst > 0 and motion is not None:
        if not motion["pairs"]:
            return (f"no pair of posed frames {motion['gap']} or more apart gives a pose by PnP on the predicted depth "
                    f"(post.anchor_max_motion_error {worst:g}): the cameras' relative motion cannot be checked")
        if not motion["ratio"] <= worst:
            return (f"the cameras' rotation over {motion['gap']}+ frames differs from PnP's on the predicted depth by "
                    f"{motion['rotation_deg']:.3g} deg against a translation parallax of {motion['parallax_deg']:.3g} "
                    f"deg: {motion['ratio']:.3g} > post.anchor_max_motion_error {worst:g} (the relative motion is "
                    f"wrong for its size)")
    widest = float(getattr(post, "anchor_max_size_spread", 0.0))
    if widest > 0 and size is not None:
        if not np.isfinite(size["spread"]):
            return (f"only {size['frames']} frames see enough triangulated points to compare with the prediction "
                    f"(post.anchor_max_size_spread {widest:g}): the size of the cameras' translation cannot be "
                    f"checked")
        if not size["spread"] <= widest:
            return (f"the triangulated points over the prediction, after the window's one affine map, spread by "
                    f"x{size['spread']:.3g} over the window's frames: > post.anchor_max_size_spread {widest:g} "
                    f"(the cameras' translation does not keep one size)")
    return None
