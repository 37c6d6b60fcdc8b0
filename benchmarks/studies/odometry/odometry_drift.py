"""How well visual odometry on point tracks keeps one scale over a long video: the experimental
``post.anchor_cameras = "tracks"`` (``depthsync_tasks.geometry.odometry``) against the truth.

On held-out validation walkthroughs (synthetic seeds 9_100_001.., never trained on, not the benchmark's
910001), windows of 90 frames overlapping by 30 are posed one after the other as the window task does it:
the first from an essential matrix, every later one going on from the cameras the previous one gave the
overlap. For every frame, the points triangulated with those cameras are compared with the true depth at
their pixels: ``z-ratio`` is the median of (reconstructed depth / true depth). One scale for the video means
a flat z-ratio; its spread (the root mean square of its log about the median, within each unbroken chain of
windows: a window that cannot go on from the overlap's cameras restarts in a new scale, which the window task
fits to the previous window's overlap) is the odometry's drift, the quantity the anchoring would pass on to
the depth; ``last/first`` is the change of the z-ratio from the first 30 frames of the longest chain to its
last 30.

Trackers: ``lk`` and ``dis`` (the built-in ones, on the rendered 96x128 frames; ``dis:4`` on a 4-pixel
grid instead of 8, about four times the points; ``dis@4`` tracks the same walkthrough rendered at 4x the
resolution, 384x512, on a grid 4x as wide so with as many points, and maps the tracks back to 96x128 pixels:
what tracking at a video's source resolution instead of the model's would give; ``dis:4@4`` the same on a
16-pixel grid, four times the points), ``exact`` (the true
correspondences of points seeded on an 8-pixel grid every 10 frames, visible where not occluded) and
``exact+N`` (the same with Gaussian noise of N pixels): what the odometry does with perfect and with
slightly noisy tracks.

    python -m benchmarks.studies.odometry.odometry_drift [--seeds 9100001 9100002 9100003] [--frames 510] [--rooms 2]
        [--trackers lk,dis,exact,exact+0.2] [--out benchmarks/studies/odometry/results/odometry_drift.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from depthsync_tasks.tracking.exact import exact_tracks


def run(seed: int, frames: int, rooms: int, tracker: str, L: int = 90, overlap: int = 30) -> dict:
    from depthsync_tasks.geometry.odometry import track_odometry
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import triangulate_tracks
    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough
    from depthsync_tasks.method.anchoring import ODOMETRY_MEDIAN_DEPTH
    from depthsync_tasks.tracking.opencv import DISFlowTracker, LucasKanadeTracker

    sc = render_walkthrough(seed, num_frames=frames, height=96, width=128, rooms=rooms)
    name, _, up = tracker.partition("@")  # "dis@4": track at 4x the resolution, map back
    up = int(up) if up else 1
    hi = render_walkthrough(seed, num_frames=frames, height=96 * up, width=128 * up, rooms=rooms) if up > 1 else sc
    K = sc.intrinsics
    est = np.full((frames, 4, 4), np.nan)
    ratio = np.full(frames, np.nan)
    chain = np.full(frames, -1)  # which unbroken chain of windows posed the frame (a restart begins a new one)
    n_chain = -1
    windows = []
    t0 = time.perf_counter()
    for w, a in enumerate(range(0, frames - L + 1, L - overlap)):
        if tracker.startswith("exact"):
            pts, vis = exact_tracks(sc, a, L, float(tracker.split("+")[1]) if "+" in tracker else 0.0, seed=w)
        else:
            rgb = torch.from_numpy(hi.rgb[a : a + L]).permute(0, 3, 1, 2).float() / 255
            kind, _, grid = name.partition(":")  # "dis:4": DIS tracks on a 4-pixel grid
            kw = {"grid_spacing": int(grid or 8) * up, "border": 4 * up}
            tr = (DISFlowTracker(**kw) if kind == "dis" else LucasKanadeTracker(**kw)).track(rgb)
            # pixel centres: x_low + 0.5 = (x_high + 0.5) / up
            pts, vis = (np.asarray(tr.points, np.float64) + 0.5) / up - 0.5, np.asarray(tr.visible)
        known = None
        if w > 0 and np.isfinite(est[a : a + overlap]).all():
            known = np.full((L, 4, 4), np.nan)
            known[:overlap] = est[a : a + overlap]
        c2w, info = track_odometry(pts, vis, K, known_c2w=known, median_depth=ODOMETRY_MEDIAN_DEPTH)
        if info.get("start") != "known":
            n_chain += 1
        new = overlap if w > 0 else 0
        chain[a + new : a + L] = n_chain
        est[a + new : a + L] = c2w[new:]
        posed = np.isfinite(c2w).all(axis=(1, 2))
        w2c = invert_pose(np.where(posed[:, None, None], c2w, np.eye(4)))
        X, ok = triangulate_tracks(pts, vis & posed[None], K, w2c, min_parallax_deg=2.0)
        H, W = sc.depth.shape[1:]
        for t in range(new, L):
            sel = ok & vis[:, t]
            if not posed[t] or sel.sum() < 5:
                continue
            z = (X[sel] @ w2c[t, :3, :3].T + w2c[t, :3, 3])[:, 2]
            px = np.clip(np.round(pts[sel, t]).astype(int), 0, [W - 1, H - 1])
            ratio[a + t] = float(np.median(z / sc.depth[a + t][px[:, 1], px[:, 0]]))
        windows.append({"start": a, "from": "known" if info.get("start") == "known" else "restart",
                        "posed": info.get("posed"), "segments": info.get("segments"), "points": info.get("points"),
                        "why": info.get("why")})
    good = np.isfinite(ratio) & (ratio > 0)
    logs = np.log(ratio[good])
    # within each unbroken chain, about the chain's own median: a restart's new scale is not drift (the
    # window task fits it to the previous window's overlap)
    dev = np.concatenate([logs[chain[good] == c] - np.median(logs[chain[good] == c]) for c in np.unique(chain[good])]) \
        if logs.size else logs
    longest = max(np.unique(chain[good]), key=lambda c: int((chain[good] == c).sum())) if logs.size else None
    lc = logs[chain[good] == longest] if logs.size else logs
    res = {"seed": seed, "frames": frames, "rooms": rooms, "tracker": tracker,
           "log_spread": float(np.sqrt(np.mean(dev ** 2))) if logs.size else None,
           "first_to_last": float(np.exp(np.median(lc[-30:]) - np.median(lc[:30]))) if lc.size >= 60 else None,
           "longest_chain_frames": int(lc.size),
           "z_ratio": [None if not np.isfinite(v) else round(float(v), 4) for v in ratio], "chain": chain.tolist(),
           "frames_measured": int(good.sum()), "restarts": sum(x["from"] == "restart" for x in windows[1:]),
           "z_ratio_every_30": [None if not np.isfinite(v) else round(float(v), 3) for v in ratio[::30]],
           "windows": windows, "seconds": time.perf_counter() - t0}
    print(f"seed {seed} {tracker:10s} log-spread {res['log_spread']:.3f}  last/first {res['first_to_last']:.2f} "
          f"(chain of {res['longest_chain_frames']} frames)  "
          f"restarts {res['restarts']}  "
          f"z-ratio every 30: {' '.join('-' if v is None else f'{v:.2f}' for v in res['z_ratio_every_30'])}",
          flush=True)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[9_100_001, 9_100_002, 9_100_003])
    ap.add_argument("--frames", type=int, default=510)
    ap.add_argument("--rooms", type=int, default=2)
    ap.add_argument("--trackers", default="lk,dis,exact,exact+0.2")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = [run(s, args.frames, args.rooms, t) for s in args.seeds for t in args.trackers.split(",")]
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"command": "python -m benchmarks.studies.odometry.odometry_drift "
                                  + " ".join(argv if argv is not None else sys.argv[1:]),
                       "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
