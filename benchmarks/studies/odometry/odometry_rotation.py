"""How far the odometry's rotations go wrong inside one window, from exact tracks with a little noise:
the check behind "Tracking at the input's resolution" in the README (seed 9,100,001's first window keeps
its distorted reconstruction even with tracks at the source resolution).

For validation walkthroughs (seeds 9,100,001.., 510 frames, 2 rooms, never trained on), the window starting
at ``--start`` (90 frames) is posed by ``track_odometry`` from the true correspondences of grid points
(``depthsync_tasks.tracking.exact.exact_tracks``) with Gaussian noise of 0, 0.1, 0.2 and 0.4 pixels; printed: the
start pair the odometry chose, the points it kept, and the error of each frame's rotation relative to the window's
first frame (degrees) against the true cameras, at frames 30, 60 and 89.

    python -m benchmarks.studies.odometry.odometry_rotation [--seeds 9100001 9100002 9100003] [--start 0]
        [--out FILE.json]
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def rotation_error_deg(c2w: np.ndarray, truth: np.ndarray, t: int) -> float | None:
    if not np.isfinite(c2w[[0, t]]).all():
        return None
    Re = c2w[0, :3, :3].T @ c2w[t, :3, :3]
    Rt = truth[0, :3, :3].T @ truth[t, :3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(Re.T @ Rt) - 1) / 2, -1, 1))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[9_100_001, 9_100_002, 9_100_003])
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.4])
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from depthsync_tasks.geometry.odometry import track_odometry
    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough
    from depthsync_tasks.method.anchoring import ODOMETRY_MEDIAN_DEPTH
    from depthsync_tasks.tracking.exact import exact_tracks

    rows = []
    for seed in a.seeds:
        sc = render_walkthrough(seed, num_frames=510, height=96, width=128, rooms=2)
        truth = sc.poses[a.start:a.start + 90]
        for noise in a.noise:
            pts, vis = exact_tracks(sc, a.start, 90, noise, seed=0)
            c2w, info = track_odometry(pts, vis, sc.intrinsics, median_depth=ODOMETRY_MEDIAN_DEPTH)
            err = {t: rotation_error_deg(c2w, truth, t) for t in (30, 60, 89)}
            rows.append({"seed": seed, "start": a.start, "noise_px": noise, "start_pair": info.get("start"),
                         "points": info.get("points"), "posed": info.get("posed"),
                         "reprojection_median": info.get("reprojection_median"),
                         "rotation_error_deg": err})
            print(f"seed {seed} noise {noise:.1f} px  start pair {info.get('start')}  points {info.get('points')}  "
                  "rotation error at 30/60/89: " + " ".join("-" if v is None else f"{v:.1f}" for v in err.values()),
                  flush=True)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"command": "python -m benchmarks.studies.odometry.odometry_rotation "
                                  + " ".join(argv or sys.argv[1:]),
                       "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
