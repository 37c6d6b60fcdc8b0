"""Accuracy and speed of the built-in point trackers on synthetic scenes with exact correspondences.

    python -m benchmarks.trackers [--seeds 0 1 2] [--frames 48] [--height 192] [--width 256] [--moving 0]

For each tracker and scene: median and 90th-percentile end-point error (pixels) over visible points
between adjacent frames and between frames 10 apart (tracks chained through the 10 frames), against
``synthetic.true_correspondences`` (exact, with occlusion); the share of tracks visible in frame i that
are still visible in frame i+10; mean live points per frame; and tracking time per frame. Prints a table;
times depend on the machine and its load.
"""
from __future__ import annotations

import argparse
import functools
import time

import numpy as np
import torch

from depthsync_tasks.inputs.synthetic import render_scene, true_correspondences
from depthsync_tasks.tracking import DISFlowTracker, LucasKanadeTracker, endpoint_errors


def evaluate(tracker, scene) -> dict:
    rgb = scene.rgb_float()
    t0 = time.perf_counter()
    tracks = tracker.track(rgb)
    dt = time.perf_counter() - t0
    tc = functools.partial(true_correspondences, scene)
    e1 = endpoint_errors(tracks, tc, 1)
    e10 = endpoint_errors(tracks, tc, 10)
    vis = tracks.visible
    T = vis.shape[1]
    alive = [vis[:, i].sum() for i in range(T - 10)]
    survive = [(vis[:, i] & vis[:, i + 10]).sum() for i in range(T - 10)]
    return {
        "epe1_med": float(np.median(e1)), "epe1_p90": float(np.percentile(e1, 90)),
        "epe10_med": float(np.median(e10)), "epe10_p90": float(np.percentile(e10, 90)),
        "survive10": float(np.sum(survive) / max(np.sum(alive), 1)),
        "live": float(vis.sum(0).mean()), "tracks": int(vis.shape[0]), "ms_per_frame": 1000 * dt / T,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--moving", type=int, default=0, help="moving objects per scene")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    trackers = [LucasKanadeTracker(), DISFlowTracker()]
    rows = {tr.name: [] for tr in trackers}
    for seed in args.seeds:
        scene = render_scene(seed, num_frames=args.frames, height=args.height, width=args.width,
                             moving_objects=args.moving)
        for tr in trackers:
            rows[tr.name].append(evaluate(tr, scene))
    print(f"{len(args.seeds)} synthetic scenes, {args.frames} frames at {args.height}x{args.width}, "
          f"{args.moving} moving objects; EPE in pixels (median / p90), mean over scenes")
    hdr = (f"{'tracker':<8}{'EPE adj med':>12}{'adj p90':>9}{'EPE 10 med':>12}{'10 p90':>9}{'kept 10':>9}"
           f"{'live/frame':>11}{'tracks':>8}{'ms/frame':>10}")
    print(hdr)
    print("-" * len(hdr))
    for tr in trackers:
        r = {k: np.mean([row[k] for row in rows[tr.name]]) for k in rows[tr.name][0]}
        print(f"{tr.name:<8}{r['epe1_med']:>12.3f}{r['epe1_p90']:>9.3f}{r['epe10_med']:>12.3f}{r['epe10_p90']:>9.3f}"
              f"{r['survive10']:>9.2f}{r['live']:>11.0f}{r['tracks']:>8.0f}{r['ms_per_frame']:>10.1f}")


if __name__ == "__main__":
    main()
