"""One link of ``tracked-cameras``' chain, measured alone: does a window's odometry carry the scale of the
overlap's cameras to the frames past it? (docs/measurements.md, "Converging the bundle adjustment".)

On a validation walkthrough (96x128; never the held-out 910001), windows of 90 frames start every 60; each
gets the *true* cameras for its first 30 frames (the overlap, as a perfect previous window would give them)
and exact tracks (``depthsync_tasks.tracking.exact.exact_tracks``) with Gaussian pixel noise. Printed per window:
the median ratio of the estimated to the true distance of the frames past the overlap from the last overlap
frame (1.0: the scale carried over), then the mean of its log over the windows: the bias per link, which a chain
of windows compounds.

    python -m benchmarks.studies.odometry.odometry_link [--seed 9100001] [--noise 0.2] [--set KEY=JSON ...]
        [--out FILE.json]

``--set`` passes keyword arguments to ``track_odometry`` (``ba_iters=0``: no bundle adjustment).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=9_100_001)
    ap.add_argument("--noise", type=float, default=0.2, help="pixel noise on the exact tracks")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="a track_odometry keyword")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from benchmarks.common import parse_sets
    from depthsync_tasks.tracking.exact import exact_tracks

    kw = parse_sets(ap, a.set, "ba_iters=0")
    torch.set_num_threads(1)

    from depthsync_tasks.geometry.odometry import track_odometry
    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough

    sc = render_walkthrough(a.seed, num_frames=510, height=96, width=128, rooms=2)
    rows = []
    for start in range(60, 421, 60):
        pts, vis = exact_tracks(sc, start, 90, a.noise, seed=start)
        true = sc.poses[start:start + 90]
        known = np.full((90, 4, 4), np.nan)
        known[:30] = true[:30]
        t0 = time.perf_counter()
        try:
            c2w, info = track_odometry(pts, vis, sc.intrinsics, known_c2w=known, median_depth=3.0, **kw)
        except TypeError as exc:
            ap.error(f"--set: {exc}")
        seconds = time.perf_counter() - t0
        posed = np.isfinite(c2w).all(axis=(1, 2))
        new = np.arange(30, 90)[posed[30:]]
        c0 = true[29, :3, 3]
        est = np.linalg.norm(c2w[new, :3, 3] - c0, axis=1)
        gt = np.linalg.norm(true[new, :3, 3] - c0, axis=1)
        far = gt > 0.05
        ratio = float(np.median(est[far] / gt[far])) if far.any() else float("nan")
        rows.append({"start": start, "posed": int(info.get("posed", 0)), "path_ratio": ratio, "seconds": seconds})
        print(f"window at {start:3d}: {rows[-1]['posed']} posed, path ratio {ratio:.4f}, {seconds:.1f} s", flush=True)
    logs = np.log([r["path_ratio"] for r in rows if np.isfinite(r["path_ratio"])])
    out = {"command": "python -m benchmarks.studies.odometry.odometry_link "
                      + " ".join(argv if argv is not None else sys.argv[1:]),
           "seed": a.seed, "noise": a.noise, "odometry": kw, "windows": rows, "mean_log_ratio": float(logs.mean())}
    print(f"mean log path ratio {out['mean_log_ratio']:+.4f}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
