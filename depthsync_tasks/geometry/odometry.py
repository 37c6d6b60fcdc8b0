"""Camera poses from point tracks alone (monocular visual odometry), for anchoring without known cameras.

DepthSync's geometry guidance gets its cameras from PnP on the model's current depth, so they carry the
depth's scale drift (``benchmarks/studies/small_model_diagnose/``). These cameras do not look at
the depth at all: an essential matrix between two frames of the window starts a reconstruction in one
arbitrary scale, every other frame is posed by PnP-RANSAC against the tracks triangulated so far, new
tracks are triangulated as frames join, and a robust bundle adjustment (Huber on the reprojection error;
L-BFGS, or converged Levenberg-Marquardt with the points eliminated) refines poses and points together. A
later window starts from the poses an earlier one gave its first frames (the overlap), which fix the world
frame and the scale, so a video's windows share one scale; what drifts is the odometry's own error, not the
depth model's.

* :func:`track_odometry` -- the poses of one window's frames (camera-to-world ``[T,4,4]``, NaN where a
  frame could not be posed) and what happened, from ``points [N,T,2]``, ``visible [N,T]``, ``K``, and
  optionally the known poses of some of its frames.

It needs translation: a camera that only turns gives no baseline, the start fails (too little parallax)
and the window gets no poses, which its info says. Conventions as in :mod:`depthsync_tasks.geometry`.
"""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from depthsync_tasks.geometry.triangulation import check_intrinsics, check_tracks, triangulate_tracks

__all__ = ["ODOMETRY_VERSION", "track_odometry"]


def _w2c(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = np.asarray(t).reshape(3)
    return P


def _triangulate(pts, vis, K, w2c, posed, min_parallax_deg, max_reprojection):
    P = np.where(posed[:, None, None], w2c, np.eye(4))
    return triangulate_tracks(pts, vis & posed[None, :], K, P, min_views=2, min_parallax_deg=min_parallax_deg,
                              max_reprojection=max_reprojection)


def _pnp(X, xy, K, reprojection_error, min_points, guess=None):
    """World-to-camera pose from 3D points and their pixels (RANSAC, then iterative refinement on the inliers)."""
    if len(X) < min_points:
        return None, 0
    try:
        found, rvec, tvec, inl = cv2.solvePnPRansac(X.reshape(-1, 1, 3), xy.reshape(-1, 1, 2), K, None,
                                                    iterationsCount=200, reprojectionError=float(reprojection_error),
                                                    flags=cv2.SOLVEPNP_ITERATIVE)
    except cv2.error:
        return None, 0
    if not found or inl is None or len(inl) < min_points:
        return None, 0
    R, _ = cv2.Rodrigues(rvec)
    P = _w2c(R, tvec)
    return (P, int(len(inl))) if np.isfinite(P).all() else (None, 0)


def _two_view(pts, vis, K, i, f, min_points, reprojection_error):
    """Essential matrix between frames ``i`` and ``f``: (the pose of ``f`` with ``i`` at the origin, the
    number of tracks it triangulates, their median parallax in degrees), or None."""
    common = vis[:, i] & vis[:, f]
    if common.sum() < max(min_points, 8):
        return None
    a, b = pts[common, i], pts[common, f]
    if np.median(np.linalg.norm(a - b, axis=1)) < 1.0:  # too little motion to try
        return None
    try:
        E, mask = cv2.findEssentialMat(a, b, K, method=cv2.USAC_ACCURATE, prob=0.999,
                                       threshold=float(reprojection_error))
    except cv2.error:
        return None
    if E is None or E.shape != (3, 3):
        return None
    n, R, t, mask2 = cv2.recoverPose(E, a, b, K, mask=mask)
    if n < min_points:
        return None
    w2c = np.stack([np.eye(4), _w2c(R, t)])
    idx = np.nonzero(common)[0][mask2.ravel() > 0]
    sel = np.zeros((pts.shape[0], 2), dtype=bool)
    sel[idx] = True
    X, ok = triangulate_tracks(pts[:, [i, f]], sel, K, w2c, min_views=2, min_parallax_deg=0.0,
                               max_reprojection=2 * reprojection_error)
    if ok.sum() < min_points:
        return None
    c = -w2c[1, :3, :3].T @ w2c[1, :3, 3]
    r1, r2 = X[ok], X[ok] - c
    cos = (r1 * r2).sum(1) / np.maximum(np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1), 1e-300)
    return w2c[1], int(ok.sum()), float(np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))))


#: bump when what ``track_odometry`` returns for the same tracks changes (the window keys of
#: ``post.anchor_cameras = "tracks"`` carry it)
ODOMETRY_VERSION = "3"

#: the frame gaps of the start pairs, widest tier first: a short-baseline start (4-16 frames) posed
#: every later frame 10-40 degrees off with 0.1-0.2 px of track noise, a 24-32-frame one to 0.1 degrees
#: (``benchmarks/studies/odometry/``); shorter gaps only when no wide pair starts
START_GAPS = ((24, 32), (4, 8, 12, 16))


def _best_pair(pts, vis, K, min_points, min_parallax_deg, reprojection_error, stride, gaps):
    """Of the frame pairs ``(i, i + g)`` (``i`` every ``stride`` frames, ``g`` in ``gaps``), the one whose
    essential matrix triangulates the most tracks with enough parallax (the tracks count, weighted by the
    median parallax up to 3 minimum parallaxes): (score, median parallax, i, f, the pose of ``f``) or None."""
    T = pts.shape[1]
    best = None
    for i in range(0, max(T - 1, 1), stride):
        for f in (i + g for g in gaps if i + g < T):
            got = _two_view(pts, vis, K, i, f, min_points, reprojection_error)
            if got is None:
                continue
            P, n, par = got
            score = n * min(par, 3 * min_parallax_deg) if par >= min_parallax_deg else 0.0
            if best is None or (score, par) > (best[0], best[1]):
                best = (score, par, i, f, P)
    return best


def _start(pts, vis, K, min_points, min_parallax_deg, reprojection_error, stride=5, gaps=START_GAPS):
    """The first two poses: :func:`_best_pair` of the first tier of ``gaps`` that gives a pair with enough
    parallax. Starting where the window is best connected keeps weak stretches (few tracks, little
    translation) to the ends of the growth, where they can be split off; starting on a wide baseline keeps
    the rotations right. Returns (median parallax, i, f, the pose of ``f`` with ``i`` at the origin) or None
    (a pair without enough parallax is returned when no tier has better, for the caller's message)."""
    kept = None
    for tier in gaps:
        best = _best_pair(pts, vis, K, min_points, min_parallax_deg, reprojection_error, stride, tier)
        if best is not None and best[0] > 0:
            return best[1:]
        if best is not None and (kept is None or best[1] > kept[1]):
            kept = best
    return None if kept is None else kept[1:]


def _skew(v: np.ndarray) -> np.ndarray:
    """``[...,3]`` -> the cross-product matrices ``[...,3,3]`` (``_skew(a) @ b == a x b``)."""
    o = np.zeros(v.shape[:-1] + (3, 3))
    o[..., 0, 1], o[..., 0, 2], o[..., 1, 0] = -v[..., 2], v[..., 1], v[..., 2]
    o[..., 1, 2], o[..., 2, 0], o[..., 2, 1] = -v[..., 0], -v[..., 1], v[..., 0]
    return o


def _rotation(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors ``[...,3]`` -> rotation matrices ``[...,3,3]``."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = _skew(w / np.maximum(th[..., 0], 1e-300))
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * (k @ k)


def _sum_by(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Per-group sums: ``out[g] = values[index == g].sum(0)`` for ``g < n`` (``values [O,...]``)."""
    flat = values.reshape(len(values), -1)
    out = np.stack([np.bincount(index, weights=flat[:, c], minlength=n) for c in range(flat.shape[1])], -1)
    return out.reshape((n,) + values.shape[1:])


def _bundle_adjust_lbfgs(pts, vis, K, w2c, posed, fixed, X, ok, iters, huber):
    """Joint refinement of the posed, not fixed frames' poses and the ok points (Huber on pixel error),
    ``iters`` L-BFGS iterations in torch: ``adjustment="lbfgs"``, the committed ``tracked-cameras``' one.
    It stops short of the minimum (a 2 cm perturbation of exact tracks' poses stays 2.4 cm off), which
    leaves noisy reconstructions biased; kept because the preset's measured figures were made with it."""
    import torch

    obs_n, obs_t = np.nonzero(vis & ok[:, None] & posed[None, :])
    free = posed & ~fixed
    if len(obs_n) == 0 or not free.any():
        return w2c, X
    dt = torch.float64
    Kt = torch.as_tensor(K, dtype=dt)
    P0 = torch.as_tensor(w2c, dtype=dt)
    Xt = torch.as_tensor(X, dtype=dt).clone().requires_grad_(True)
    free_idx = np.nonzero(free)[0]
    rot = torch.zeros(len(free_idx), 3, dtype=dt, requires_grad=True)  # left-multiplied rotation increments
    tra = torch.zeros(len(free_idx), 3, dtype=dt, requires_grad=True)
    slot = -np.ones(pts.shape[1], dtype=np.int64)
    slot[free_idx] = np.arange(len(free_idx))
    on, ot = torch.as_tensor(obs_n), torch.as_tensor(obs_t)
    uv = torch.as_tensor(pts[obs_n, obs_t], dtype=dt)
    s = torch.as_tensor(slot[obs_t])

    def rodrigues(w):
        th = torch.sqrt((w * w).sum(-1, keepdim=True) + 1e-30)
        k = w / th
        Kx = torch.zeros(w.shape[0], 3, 3, dtype=dt)
        Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 0] = -k[:, 2], k[:, 1], k[:, 2]
        Kx[:, 1, 2], Kx[:, 2, 0], Kx[:, 2, 1] = -k[:, 0], -k[:, 1], k[:, 0]
        th = th[..., None]
        return torch.eye(3, dtype=dt) + torch.sin(th) * Kx + (1 - torch.cos(th)) * Kx @ Kx

    def poses():
        R = P0[:, :3, :3].clone()
        t = P0[:, :3, 3].clone()
        dR = rodrigues(rot)
        R[free_idx] = dR @ R[free_idx]
        t[free_idx] = (dR @ t[free_idx][..., None])[..., 0] + tra
        return R, t

    opt = torch.optim.LBFGS([rot, tra, Xt], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        R, t = poses()
        Xc = (R[ot] @ Xt[on][..., None])[..., 0] + t[ot]
        z = Xc[:, 2].clamp_min(1e-6)
        proj = torch.stack([Kt[0, 0] * Xc[:, 0] / z + Kt[0, 2], Kt[1, 1] * Xc[:, 1] / z + Kt[1, 2]], -1)
        r = (proj - uv).norm(dim=-1)
        loss = torch.where(r <= huber, 0.5 * r * r, huber * (r - 0.5 * huber)).sum()
        loss.backward()
        return loss

    del s
    opt.step(closure)
    with torch.no_grad():
        R, t = poses()
    out = w2c.copy()
    out[:, :3, :3] = R.numpy()
    out[:, :3, 3] = t.numpy()
    Xn = Xt.detach().numpy()
    if not (np.isfinite(out).all() and np.isfinite(Xn).all()):
        return w2c, X
    return out, np.where(ok[:, None], Xn, X)


def _bundle_adjust_lm(pts, vis, K, w2c, posed, fixed, X, ok, iters, huber, tol=1e-7):
    """Joint refinement of the posed, not fixed frames' poses and the ok points: Levenberg-Marquardt on
    the Huber-weighted pixel error (the weights recomputed every step), the points eliminated by their
    Schur complement, so each step solves one ``6F x 6F`` system for the ``F`` free frames. Stops after
    ``iters`` accepted steps or when a step lowers the cost by less than ``tol`` of it.

    ``adjustment="lm"``. Converged, it removes the bias 100 L-BFGS iterations leave: with the true tracks plus
    0.2 px of noise and the true cameras on the overlap, the frames past it came out 3.1 % short of the
    true path on average over 7 windows of a validation walkthrough, now +0.05 % (docs/measurements.md, "Converging
    the bundle adjustment"), a bias that compounds along a chain of windows."""
    obs_n, obs_t = np.nonzero(vis & ok[:, None] & posed[None, :])
    free = posed & ~fixed
    if len(obs_n) == 0 or not free.any():
        return w2c, X
    N, T = vis.shape
    pids = np.nonzero(ok)[0]
    P = len(pids)
    pslot = np.full(N, -1)
    pslot[pids] = np.arange(P)
    fidx = np.nonzero(free)[0]
    F = len(fidx)
    fslot = np.full(T, -1)
    fslot[fidx] = np.arange(F)
    op = pslot[obs_n]
    fo = np.nonzero(fslot[obs_t] >= 0)[0]  # the observations in free frames
    of = fslot[obs_t[fo]]
    uv = pts[obs_n, obs_t]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R, t, Xp = w2c[:, :3, :3].copy(), w2c[:, :3, 3].copy(), X[pids].copy()

    def evaluate(R, t, Xp):
        Xc = np.einsum("oij,oj->oi", R[obs_t], Xp[op]) + t[obs_t]
        front = Xc[:, 2] > 1e-6
        z = np.where(front, Xc[:, 2], 1.0)
        r = np.stack([fx * Xc[:, 0] / z + cx, fy * Xc[:, 1] / z + cy], -1) - uv
        r[~front] = 0.0
        n = np.linalg.norm(r, axis=1)
        rho = np.where(n <= huber, 0.5 * n * n, huber * (n - 0.5 * huber))
        rho[~front] = 10.0 * huber * huber  # a point behind a camera costs more than any error in front
        return float(rho.sum()), r, n, Xc, front

    cost, r, n, Xc, front = evaluate(R, t, Xp)
    if not np.isfinite(cost):
        return w2c, X
    lam = 1e-4
    eye6, eye3 = np.eye(6), np.eye(3)
    for _ in range(int(iters)):
        w = np.where(n <= huber, 1.0, huber / np.maximum(n, 1e-300)) * front
        z = np.where(front, Xc[:, 2], 1.0)
        Jp = np.zeros((len(z), 2, 3))  # d pixel / d camera-frame point
        Jp[:, 0, 0], Jp[:, 0, 2] = fx / z, -fx * Xc[:, 0] / z ** 2
        Jp[:, 1, 1], Jp[:, 1, 2] = fy / z, -fy * Xc[:, 1] / z ** 2
        JX = Jp @ R[obs_t]
        Jc = np.concatenate([Jp[fo] @ -_skew(Xc[fo]), Jp[fo]], axis=2)  # left rotation increment, translation
        wr = w[:, None] * r
        gX = _sum_by(op, np.einsum("oki,ok->oi", JX, wr), P)
        V = _sum_by(op, w[:, None, None] * np.einsum("oki,okj->oij", JX, JX), P)
        gc = _sum_by(of, np.einsum("oki,ok->oi", Jc, wr[fo]), F)
        U = _sum_by(of, w[fo, None, None] * np.einsum("oki,okj->oij", Jc, Jc), F)
        Wd = _sum_by(op[fo] * F + of, w[fo, None, None] * np.einsum("oki,okj->oij", Jc, JX[fo]),
                     P * F).reshape(P, F, 6, 3)
        B = Wd.transpose(1, 2, 0, 3).reshape(F * 6, P * 3)
        done = False
        while True:
            Vi = np.linalg.inv(V + lam * (V * eye3) + 1e-9 * eye3)
            A = (Wd @ Vi[:, None]).transpose(1, 2, 0, 3).reshape(F * 6, P * 3)
            S = -(A @ B.T)
            Ud = U + lam * (U * eye6) + 1e-9 * eye6
            for f in range(F):
                S[6 * f:6 * f + 6, 6 * f:6 * f + 6] += Ud[f]
            try:
                dc = np.linalg.solve(S, -gc.reshape(-1) + A @ gX.reshape(-1)).reshape(F, 6)
            except np.linalg.LinAlgError:
                dc = None
            if dc is not None and np.isfinite(dc).all():
                dX = -np.einsum("pij,pj->pi", Vi, gX + np.einsum("pfai,fa->pi", Wd, dc))
                dR = _rotation(dc[:, :3])
                Rn, tn = R.copy(), t.copy()
                Rn[fidx] = dR @ R[fidx]
                tn[fidx] = np.einsum("fij,fj->fi", dR, t[fidx]) + dc[:, 3:]
                got = evaluate(Rn, tn, Xp + dX)
                if got[0] < cost:
                    done = cost - got[0] < tol * cost
                    R, t, Xp = Rn, tn, Xp + dX
                    cost, r, n, Xc, front = got
                    lam = max(lam / 3, 1e-9)
                    break
            lam *= 4
            if lam > 1e8:  # no step lowers the cost: at a minimum
                done = True
                break
        if done:
            break
    out = w2c.copy()
    out[:, :3, :3], out[:, :3, 3] = R, t
    Xo = X.copy()
    Xo[pids] = Xp
    if not (np.isfinite(out).all() and np.isfinite(Xo).all()):
        return w2c, X
    return out, Xo


def track_odometry(
    points: Any,
    visible: Any,
    K: Any,
    known_c2w: Any | None = None,
    min_points: int = 12,
    min_parallax_deg: float = 1.0,
    reprojection_error: float = 1.0,
    ba_iters: int | None = None,
    adjustment: str = "lbfgs",
    weak_fraction: float = 0.4,
    median_depth: float = 1.0,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Camera-to-world poses of a window's frames from its point tracks.

    Args:
        points, visible: the window's tracks, ``[N,T,2]`` pixels (x, y) and ``[N,T]`` bool.
        K: ``[3,3]`` intrinsics.
        known_c2w: ``[T,4,4]`` with the known camera-to-world poses of some frames (e.g. the overlap with the
            previous window) and NaN elsewhere; they are kept as given and fix the world frame and the scale
            (at least two with parallax between them are needed). ``None``: start from an essential matrix
            between two frames of the window (the first at the origin, the scale arbitrary; see ``_start``).
        min_points: fewest inlier correspondences for a pose (the start, and each PnP).
        min_parallax_deg: smallest angle between a track's first and last rays for it to be triangulated.
        reprojection_error: RANSAC inlier threshold in pixels (PnP, essential matrix); points whose error
            exceeds twice it in any view are dropped.
        ba_iters: iterations of the final bundle adjustment (0: none; None: 100 L-BFGS iterations, or at most
            50 Levenberg-Marquardt steps, which converge in about 5).
        adjustment: the bundle adjustment: ``"lbfgs"`` (torch's L-BFGS; the committed ``tracked-cameras``'),
            ``"lm"`` (Levenberg-Marquardt with the points eliminated; converged: docs/measurements.md, "Converging the
            bundle adjustment").
        weak_fraction: judged on the finished reconstruction: a frame PnP posed that sees fewer of its
            points than this fraction of the posed frames' median is a weak pose and is left unposed; and
            where fewer points than this fraction of the median are seen on both sides of a cut between two
            posed frames (the tracks break there, and the scale can jump), the frames on either side become
            separate ``segments``, each with its own scale; never between two known frames (0: neither).
        median_depth: without ``known_c2w``, the reconstruction's scale is set so that the median depth of
            its points, over the frames that see them, is this (with ``known_c2w`` the known poses set it).

    Returns:
        (c2w ``[T,4,4]`` float64, NaN for frames that could not be posed; info: ``posed`` frames, ``points``
        triangulated, ``start`` (the two frames of the essential matrix, the first at the origin, or ``"known"``),
        ``reprojection_median`` (pixels, after the adjustment), ``inliers`` (per frame, PnP's; 0 for the
        start and known frames), ``support`` (per frame, the points it sees), ``span`` (per cut between
        consecutive posed frames, the points seen on both sides), ``segment`` (per frame: 0, 1, ... in frame
        order, -1 unposed; frames of one segment share one scale, two segments' scales are unrelated), and
        ``why`` when nothing could be posed.)
    """
    pts, vis = check_tracks(points, visible)
    Kn = check_intrinsics(K)
    N, T = vis.shape
    if not (np.isfinite(median_depth) and median_depth > 0):
        raise ValueError(f"median_depth must be a positive number, got {median_depth!r}")
    if adjustment not in ("lbfgs", "lm"):
        raise ValueError(f"adjustment must be 'lbfgs' or 'lm', got {adjustment!r}")
    if min_points < 6:
        raise ValueError(f"min_points must be >= 6 (PnP and the essential matrix need more than 5), got {min_points}")
    w2c = np.tile(np.eye(4), (T, 1, 1))
    posed = np.zeros(T, dtype=bool)
    fixed = np.zeros(T, dtype=bool)
    nan = np.full((T, 4, 4), np.nan)
    info: dict[str, Any] = {"frames": T, "tracks": N}
    if known_c2w is not None:
        kc = np.asarray(known_c2w, dtype=np.float64)
        if kc.shape != (T, 4, 4):
            raise ValueError(f"known_c2w must be [T,4,4] with T={T} (the tracks' frames), got shape {kc.shape}")
        fixed = np.isfinite(kc).all(axis=(1, 2))
        if fixed.sum() < 2:
            raise ValueError(f"known_c2w must give at least two frames' poses (finite rows), got {int(fixed.sum())}")
        from depthsync_tasks.geometry.poses import invert_pose

        w2c[fixed] = invert_pose(kc[fixed])
        posed = fixed.copy()
        info["start"] = "known"
    else:
        best = _start(pts, vis, Kn, min_points, min_parallax_deg, reprojection_error)
        if best is None or best[0] < min_parallax_deg:
            why = ("no frame pair with enough parallax for an essential matrix (a camera that only turns, or too "
                   f"few tracks): best median parallax {0.0 if best is None else best[0]:.2f} deg, "
                   f"needed {min_parallax_deg}")
            return nan, {**info, "posed": 0, "points": 0, "why": why}
        _, i0, f, Pf = best
        w2c[f] = Pf
        posed[[i0, f]] = True
        fixed[i0] = True  # the origin; the scale is kept by f's pose until the adjustment
        info["start"] = [int(i0), int(f)]
    X, ok = _triangulate(pts, vis, Kn, w2c, posed, min_parallax_deg, 2 * reprojection_error)
    if ok.sum() < min_points:
        why = f"only {int(ok.sum())} tracks triangulate from the first poses (needed {min_points}): too little parallax"
        return nan, {**info, "posed": int(posed.sum()), "points": int(ok.sum()), "why": why}
    # grow: of the frames next to the posed span (or past a failed frame), the one that sees the most points,
    # until none can be posed
    failed = np.zeros(T, dtype=bool)
    inliers = np.zeros(T, dtype=np.int64)
    while True:
        # next to the posed span, or past a frame that failed (its neighbours may still see enough points)
        reach = posed | failed
        cand = [t for t in range(T) if not reach[t] and ((t > 0 and reach[t - 1]) or (t + 1 < T and reach[t + 1]))]
        if not cand:
            break
        seen = [(int((ok & vis[:, t]).sum()), t) for t in cand]
        _, t = max(seen)
        sel = ok & vis[:, t]
        P, n_in = _pnp(X[sel], pts[sel, t], Kn, reprojection_error, min_points)
        if P is None:
            failed[t] = True
            continue
        inliers[t] = n_in
        w2c[t] = P
        posed[t] = True
        X, ok = _triangulate(pts, vis, Kn, w2c, posed, min_parallax_deg, 2 * reprojection_error)
    if ba_iters is None:
        ba_iters = 100 if adjustment == "lbfgs" else 50
    if ba_iters > 0:
        adjust = _bundle_adjust_lbfgs if adjustment == "lbfgs" else _bundle_adjust_lm
        w2c, X = adjust(pts, vis, Kn, w2c, posed, fixed, X, ok, ba_iters, huber=reprojection_error)
        X, ok = _triangulate(pts, vis, Kn, w2c, posed, min_parallax_deg, 2 * reprojection_error)
    Xc = np.einsum("tij,nj->nti", w2c[:, :3, :3], X) + w2c[None, :, :3, 3]
    obs = vis & ok[:, None] & posed[None, :]
    if known_c2w is None and obs.any():
        z = Xc[..., 2][obs]
        k = float(median_depth) / float(np.median(z[z > 0])) if (z > 0).any() else 1.0
        w2c[:, :3, 3] *= k
        X = X * k
        Xc = Xc * k
        info["scaled_by"] = k
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([Kn[0, 0] * Xc[..., 0] / Xc[..., 2] + Kn[0, 2],
                       Kn[1, 1] * Xc[..., 1] / Xc[..., 2] + Kn[1, 2]], -1)
    err = np.linalg.norm(uv - pts, axis=-1)[obs]
    from depthsync_tasks.geometry.poses import invert_pose

    # weak links, judged on the finished reconstruction (not on PnP's inliers while it grew: the first
    # frames posed past the known overlap see only the points the overlap triangulated, and split the
    # chain where its scale holds): a PnP-posed frame that sees few of the points is left unposed, and
    # the reconstruction is split between two posed frames that few points span (seen on both sides)
    support = (vis & ok[:, None]).sum(0)
    pnp_posed = posed & (inliers > 0)
    if weak_fraction > 0 and pnp_posed.any():
        weak = pnp_posed & (support < weak_fraction * np.median(support[posed]))
        posed &= ~weak
    frames = np.nonzero(posed)[0]
    # points seen at or before frames[j] and at or after frames[j+1]
    span = np.zeros(max(len(frames) - 1, 0), dtype=np.int64)
    if len(frames) > 1:
        seen = vis[:, frames] & ok[:, None]
        has = seen.any(1)
        first = np.where(has, seen.argmax(1), len(frames))
        last = np.where(has, len(frames) - 1 - seen[:, ::-1].argmax(1), -1)
        j = np.arange(len(frames) - 1)
        span = ((first[:, None] <= j) & (last[:, None] > j)).sum(0)
    cut = (span < weak_fraction * np.median(span)) if (weak_fraction > 0 and len(span)) else np.zeros(len(span), bool)
    cut &= ~(fixed[frames[:-1]] & fixed[frames[1:]])  # known frames share one scale
    segment = np.full(T, -1, dtype=np.int64)
    k = 0
    for j, t in enumerate(frames):
        if j > 0 and cut[j - 1]:
            k += 1
        segment[t] = k
    k = k if len(frames) else -1
    c2w = nan.copy()
    c2w[posed] = invert_pose(w2c[posed])
    info.update({"posed": int(posed.sum()), "points": int(ok.sum()), "inliers": inliers.tolist(),
                 "segment": segment.tolist(), "segments": int(k + 1), "support": support.tolist(),
                 "span": span.tolist(),
                 "reprojection_median": float(np.median(err)) if err.size else float("nan")})
    return c2w, info
