"""How much the camera moves against how much it turns, per window: the measure behind
``post.anchor_min_parallax_ratio`` (docs/measurements.md, "The rotating camera").

For each sequence, every window (90 frames, a new one every 60; a shorter sequence is one window) is
tracked with DIS at 4x the processing resolution on a 16-pixel grid (what ``tracked-cameras`` runs), the
tracks mapped to the 96x128 processing pixels, and anchored twice with the check off: once with the
sequence's own poses (``known-cameras``), once with the odometry's cameras (``tracked-cameras``). Printed
per window: the ratio each camera source gives (the cameras' path over the median depth of their
triangulated points, over their total rotation; ``depthsync_tasks.geometry.triangulation.parallax_ratio``).

The sequences: TUM fr1_rpy (trained on; the rotating camera on which the anchoring failed), SUN3D's two
fragments (validation), Replica office0's keyframes (trained on), and the validation walkthroughs
9,100,001-2 (510 frames, 2 rooms, rendered at 384x512 into ``--walks``, once). 7-Scenes is not read.

    python -m benchmarks.studies.parallax_ratio.parallax_ratio [--walks DIR] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os

import numpy as np
import torch

from benchmarks.common import data_root


def sequences(walks: str) -> list[tuple[str, str, int]]:
    from depthsync_flows.benchmark import parse_dataset

    data = str(data_root(None, "parallax_ratio"))
    seqs = [("tum_fr1_rpy", os.path.join(data, "tum_fr1_rpy"), 300)]
    for frag in ("fragment-1-rgbd-frames", "fragment-2-rgbd-frames"):
        seqs.append((f"sun3d_{frag[:10]}", os.path.join(data, "train", "sun3d_mit_76_studyroom", frag), 50))
    seqs.append(("replica_office0_keyframes", os.path.join(data, "train", "replica_office0_keyframes"), 81))
    for seed in (9_100_001, 9_100_002):
        ds = parse_dataset(f"synthetic-walk={seed}:510:2@384x512", walks)
        seqs.append((f"walk_{seed}", ds.path, 510))
    return seqs


def window_ratios(path: str, frames: int, size: int = 90, step: int = 60) -> list[dict]:
    from depthsync_flows.tasks.tracks import to_processing_pixels

    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.method.anchoring import anchor_window
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.protocols import Tracks
    from depthsync_tasks.tracking.opencv import DISFlowTracker

    lo = open_input(path, resolution=(96, 128), max_frames=frames)
    hi = open_input(path, resolution=(384, 512), max_frames=frames, lazy=True)
    K = np.asarray(lo.intrinsics, dtype=np.float64)
    poses = np.asarray(lo.gt_poses, dtype=np.float64)
    tracker = DISFlowTracker(grid_spacing=16, border=16)
    posts = {name: dataclasses.replace(get_preset(name).post, anchor_min_parallax_ratio=0.0)
             for name in ("known-cameras", "tracked-cameras")}
    out = []
    T0 = lo.num_frames
    for s in range(0, max(T0 - size, 0) + 1, step):
        T = min(size, T0 - s)
        rgb = torch.from_numpy(np.asarray(hi.frames[s:s + T])).permute(0, 3, 1, 2).float() / 255
        tr = tracker.track(rgb)
        pts = to_processing_pixels(np.asarray(tr.points), (384, 512), (96, 128))
        tracks = Tracks(torch.from_numpy(pts), torch.as_tensor(np.asarray(tr.visible)))
        # the ratio does not read the values; a disparity that falls with the image row keeps the fits finite
        values = torch.linspace(1.0, 0.5, 96, dtype=torch.float64)[None, :, None].expand(T, 96, 128).clone()
        row = {"start": s, "frames": T}
        for name, post in posts.items():
            cams = torch.from_numpy(poses[s:s + T]) if name == "known-cameras" else None
            _, info = anchor_window(values, "disparity", tracks, K, cams, post, None)
            r = info.get("parallax_ratio")
            row[name] = r if r is not None else info.get("why", "no ratio")
        out.append(row)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--walks", default=os.path.join(os.getcwd(), "synthetic"),
                    help="folder the validation walkthroughs are rendered into (once)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("DEPTHSYNC_THREADS", "1")))
    results = {"command": "python -m benchmarks.studies.parallax_ratio.parallax_ratio"
                          + (f" --out {a.out}" if a.out else ""),
               "sequences": {}}
    for name, path, frames in sequences(a.walks):
        rows = window_ratios(path, frames)
        results["sequences"][name] = rows

        def fmt(v):
            return f"{v:.2f}" if isinstance(v, float) else str(v)[:20]
        print(f"{name:28s} input poses: {' '.join(fmt(r['known-cameras']) for r in rows)}", flush=True)
        print(f"{'':28s} odometry:    {' '.join(fmt(r['tracked-cameras']) for r in rows)}", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
