"""How well a window's cameras explain its point tracks: the checks the anchoring makes before it trusts
estimated cameras (``post.anchor_min_registered``, ``post.anchor_max_reprojection``,
``post.anchor_max_motion_error``).

* :func:`track_reprojection` -- the median reprojection error (pixels) of the window's tracks, each
  triangulated with the cameras with no error threshold, so a camera that disagrees with the tracks shows
  as a large error instead of as tracks silently dropped.
* :func:`relative_motion_check` -- an independent, scale-free reading of the window's relative motion: the
  rotation between frames ``gap`` apart by PnP on the model's own predicted depth with the window's tracks,
  against the cameras' rotation between them, over the translation's parallax between them (the error that
  the triangulation would carry, against the motion it measures depth by).
* :func:`camera_gate` -- the one-line reason a window's cameras are too poor to anchor to, or None.

Conventions as in :mod:`depthsync_tasks.geometry` (world-to-camera ``[T,4,4]``, pixels x right, y down).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from depthsync_tasks.geometry.camera import pixels_to_points, sample_bilinear
from depthsync_tasks.geometry.triangulation import check_intrinsics, check_tracks, triangulate_tracks

__all__ = ["MOTION_GAP", "camera_gate", "relative_motion_check", "track_reprojection"]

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
                          iterations: int = 200, seed: int = 0) -> dict[str, Any]:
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
    for i in usable:
        later = usable[usable >= i + g]
        if not later.size:
            break
        j = int(later[0])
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
        xy, uv = xy[good], uv[good]
        X = pixels_to_points(torch.from_numpy(xy), z[torch.from_numpy(good)], Kn).numpy()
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
    r, p = float(np.median(rot)), float(np.median(par))
    out.update({"pairs": len(rot), "rotation_deg": r, "parallax_deg": p,
                "ratio": r / p if p > 0 else float("inf"), "direction_deg": float(np.median(dirs)),
                "size_spread": float(np.exp(np.subtract(*np.percentile(sizes, [90, 10]))))})
    return out


def camera_gate(posed: Any, post: Any, reprojection: dict[str, float] | None,
                motion: dict[str, Any] | None = None) -> str | None:
    """Why the window's cameras are too poor to anchor to, or None: fewer of its frames posed than
    ``post.anchor_min_registered`` (a fraction), the tracks' median reprojection error
    (:func:`track_reprojection`) above ``post.anchor_max_reprojection`` pixels, or the cameras' relative
    rotation disagreeing with PnP on the predicted depth by more than ``post.anchor_max_motion_error`` times the
    translation's parallax (:func:`relative_motion_check`; a window where the motion could not be read at all
    is left as predicted too: nothing vouches for its cameras) (0: each check off)."""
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
    return None
