"""Two other readings of the relative-motion gate tried at small parallax (issue 42) and not used, on the
windows ``benchmarks/cameras_eval.py`` left in its stores (the ``baseline`` run's prediction and tracks), for
each camera setting and window, over the pairs of frames 10, 20, 40 and 80 apart pooled as
``relative_motion_check(pool=80)`` pools them:

* ``cameras_parallax``: PnP's rotation error on the predicted depth over the parallax the cameras themselves
  claim (their translation between the two frames over the median depth, in the first, of the tracks
  triangulated with them as the anchoring does);
* ``fitted_shift``: frames 10 apart, PnP on the prediction's disparity plus a shift (multiples of its median,
  ``SHIFTS``) chosen by the smallest mean reprojection error of PnP over the window's pairs, against the
  cameras' rotation over that PnP's parallax.

Run from the checkout's root::

    python -m benchmarks.studies.camera_checks.alternatives --results benchmarks/report/cameras/results.json \\
        --work /tmp/camx/bench_work --sequence walk_9100004 --sequence tum_fr1_rpy
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

#: the shifts ``fitted_shift`` tries, as multiples of the window's median positive disparity
SHIFTS = (-0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 2.0, 4.0)


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _pnp_pairs(depth, pts, vis, K, P, posed, gaps, min_points=12):
    """Per pair ``(i, j)`` (frames ``gap`` apart as ``relative_motion_check`` pairs them): PnP-RANSAC on
    ``depth[i]`` with the tracks, as there; ``(i, rotation error°, PnP's parallax°, mean reprojection px)``."""
    import cv2
    import torch

    from depthsync_tasks.geometry.camera import pixels_to_points, sample_bilinear

    cv2.setRNGSeed(0)
    T, H, W = depth.shape
    usable = np.nonzero(posed)[0]
    out = []
    for g in gaps:
        g = min(g, T - 1)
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
            z = sample_bilinear(torch.from_numpy(depth[i:i + 1]), torch.from_numpy(xy)[None])[0].numpy()
            good = np.isfinite(z) & (z > 0)
            if good.sum() < min_points:
                continue
            xy, uv, z = xy[good], uv[good], z[good]
            X = pixels_to_points(torch.from_numpy(xy), torch.from_numpy(z), K).numpy()
            try:
                found, rv, tv, inl = cv2.solvePnPRansac(X.reshape(-1, 1, 3), uv.reshape(-1, 1, 2), K, None,
                                                        iterationsCount=200, reprojectionError=2.0,
                                                        flags=cv2.SOLVEPNP_ITERATIVE)
            except cv2.error:
                continue
            if not found or inl is None or len(inl) < min_points:
                continue
            proj = cv2.projectPoints(X, rv, tv, K, None)[0].reshape(-1, 2)
            Rij = P[j, :3, :3] @ P[i, :3, :3].T
            out.append((int(i), j, _angle(Rij @ cv2.Rodrigues(rv)[0].T),
                        float(np.degrees(np.linalg.norm(tv) / np.median(z[inl.ravel()]))),
                        float(np.minimum(np.linalg.norm(proj - uv, axis=1), 2.0).mean())))
    return out


def read_window(values, pts, vis, K, w2c, posed, min_parallax_deg):
    from depthsync_tasks.geometry.alignment import depth_from_disparity
    from depthsync_tasks.geometry.triangulation import triangulate_tracks

    out: dict[str, Any] = {"cameras_parallax": None, "fitted_shift": None, "shift": None}
    X, ok = triangulate_tracks(pts, vis, K, w2c, min_parallax_deg=min_parallax_deg)
    rot, claim = [], []
    for i, j, r, _, _ in _pnp_pairs(depth_from_disparity(values), pts, vis, K, w2c, posed, (10, 20, 40, 80)):
        sel = ok & vis[:, i]
        if sel.sum() < 8:
            continue
        z = (X[sel] @ w2c[i, :3, :3].T + w2c[i, :3, 3])[:, 2]
        z = z[z > 0]
        if not len(z):
            continue
        t = w2c[j, :3, 3] - (w2c[j, :3, :3] @ w2c[i, :3, :3].T) @ w2c[i, :3, 3]
        rot.append(r)
        claim.append(float(np.degrees(np.linalg.norm(t) / np.median(z))))
    if rot:
        out["cameras_parallax"] = float(np.sum(rot) / np.sum(claim))
    med, top = float(np.median(values[values > 0])), float(values.max())
    best = None
    for m in SHIFTS:
        b = m * med
        depth = 1.0 / np.maximum(values + b, 0.01 * (top + b))
        got = _pnp_pairs(depth, pts, vis, K, w2c, posed, (10,))
        if got:
            a = np.array([g[2:] for g in got])
            if best is None or a[:, 2].mean() < best[0]:
                best = (float(a[:, 2].mean()), m, float(np.median(a[:, 0]) / np.median(a[:, 1])))
    if best is not None:
        out["shift"], out["fitted_shift"] = best[1], best[2]
    return out


def main(argv: list[str] | None = None) -> int:
    import zarr

    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.method.presets import get_preset

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", required=True, help="cameras_eval's results.json")
    p.add_argument("--work", required=True, help="cameras_eval's --work folder (the stores)")
    p.add_argument("--sequence", action="append", required=True)
    a = p.parse_args(argv)
    if not Path(a.results).is_file():
        raise SystemExit(f"--results {a.results}: no such file")
    results = json.loads(Path(a.results).read_text())
    min_par = get_preset("known-cameras").post.anchor_min_parallax_deg
    print("| sequence | cameras | per window: cameras' parallax, pooled; fitted shift (×median) and its ratio |")
    print("|---|---|---|")
    for name in a.sequence:
        if name not in results:
            raise SystemExit(f"--sequence {name}: not in {a.results}")
        seq = results[name]
        vi = open_input(seq["path"], resolution=(96, 128), max_frames=seq["frames"])
        K = np.asarray(vi.intrinsics, np.float64)
        root = zarr.open_group(str(Path(a.work) / f"{name}.zarr"), mode="r")
        video = root[next(iter(root.group_keys()))]
        tracks = video["tracks"][next(iter(video["tracks"].group_keys()))]
        base = next(video["windows"][k] for k in video["windows"].group_keys()
                    if json.loads(dict(video["windows"][k]["w000"].attrs)["config_json"]).get("preset") == "baseline")
        cams = {"input": np.asarray(vi.gt_poses, np.float64)}
        cams.update({s: np.loadtxt(c["poses_txt"]).reshape(-1, 4, 4) for s, c in seq["cameras"].items()
                     if s != "input" and os.path.isfile(c.get("poses_txt") or "")})
        for setting, c2w in cams.items():
            cells = []
            for w in sorted(base.group_keys()):
                r = dict(base[w].attrs)
                c = c2w[int(r["start"]):int(r["end"])]
                posed = np.isfinite(c).all(axis=(1, 2))
                if posed.sum() < 12:
                    cells.append("—")
                    continue
                w2c = invert_pose(np.where(posed[:, None, None], c, np.eye(4)))
                vis = np.asarray(tracks[w]["visible"][:], bool) & posed[None, :]
                got = read_window(np.asarray(base[w]["values"][:], np.float64),
                                  np.asarray(tracks[w]["points"][:], np.float64), vis, K, w2c, posed, min_par)
                f = lambda x: "—" if x is None else f"{x:.2f}"  # noqa: E731
                cells.append(f"{f(got['cameras_parallax'])}; {f(got['shift'])}: {f(got['fitted_shift'])}")
            print(f"| {name} | `{setting}` | " + " · ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
