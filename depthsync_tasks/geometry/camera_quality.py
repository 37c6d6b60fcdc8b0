"""How well a window's cameras explain its point tracks: the checks the anchoring makes before it trusts
estimated cameras (``post.anchor_min_registered``, ``post.anchor_max_reprojection``).

* :func:`track_reprojection` -- the median reprojection error (pixels) of the window's tracks, each
  triangulated with the cameras with no error threshold, so a camera that disagrees with the tracks shows
  as a large error instead of as tracks silently dropped.
* :func:`camera_gate` -- the one-line reason a window's cameras are too poor to anchor to, or None.

Conventions as in :mod:`depthsync_tasks.geometry` (world-to-camera ``[T,4,4]``, pixels x right, y down).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from depthsync_tasks.geometry.triangulation import check_intrinsics, check_tracks, triangulate_tracks

__all__ = ["camera_gate", "track_reprojection"]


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


def camera_gate(posed: Any, post: Any, reprojection: dict[str, float] | None) -> str | None:
    """Why the window's cameras are too poor to anchor to, or None: fewer of its frames posed than
    ``post.anchor_min_registered`` (a fraction), or the tracks' median reprojection error
    (:func:`track_reprojection`) above ``post.anchor_max_reprojection`` pixels (0: each check off)."""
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
    return None
