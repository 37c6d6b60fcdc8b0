"""Accuracy and speed of the small normal estimator (``depthsync-small-normals``).

Reference normals: exact ones on held-out synthetic scenes; on real sequences, normals of the
ground-truth depth (``depthsync_tasks.training.normals.normals_from_gt_depth``: median-filtered
depth, edges and holes left out). Sequences: SUN3D's two fragments (the validation split of
training), 7-Scenes RedKitchen (evaluation only, never trained on) and TUM fr1_rpy (used in
training: a training-set figure). Reference prior: every normal facing the camera ``(0,0,-1)``.
Mean and median angle (degrees) and the fraction within 11.25 / 22.5 / 30 degrees, at 96x128 (the
depth model's processing resolution).

    python -m benchmarks.normals_eval --frames 300 --out runs/normals_eval.json
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import SEVEN_SCENES_K, data_root, write_json


def _sequences(root: Path, frames: int, hw: tuple[int, int]):
    from depthsync_tasks.training import read_frames_folder, read_training_sets, read_tum

    out = []
    for s in read_training_sets(root, size=hw):
        if s.name.startswith("sun3d_fragment"):
            out.append((s.name + " (validation)", s))
    out.append(("7scenes_redkitchen (evaluation only)",
                read_frames_folder(root / "7scenes_redkitchen", size=hw, max_frames=frames, intrinsics=SEVEN_SCENES_K)))
    out.append(("tum_fr1_rpy (used in training)", read_tum(root / "tum_fr1_rpy", size=hw, max_frames=frames)))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=300, help="frames of 7-Scenes and TUM (default 300)")
    p.add_argument("--weights", default=None, help="a .safetensors of the estimator (default: the shipped one)")
    p.add_argument("--data-root", default=None)
    p.add_argument("--synthetic", type=int, default=4, help="held-out synthetic scenes (seeds 9000000...)")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from depthsync_plugins.builtin.normals import SmallNormals

    from depthsync_tasks.models.small_normals import camera_facing, normal_metrics
    from depthsync_tasks.training.normals import normals_from_gt_depth, render_synthetic_normals

    est = SmallNormals(weights=args.weights)
    hw = (est.net.cfg.height, est.net.cfg.width)
    root = data_root(args.data_root, "normals_eval")
    rows: dict[str, dict] = {}

    def score(name, rgb_u8, gt, valid):
        rgb = torch.from_numpy(np.ascontiguousarray(rgb_u8)).permute(0, 3, 1, 2).float() / 255.0
        t0 = time.perf_counter()
        pred = est.estimate(rgb)
        ms = 1000 * (time.perf_counter() - t0) / len(rgb)
        facing = camera_facing(pred)
        g, v = torch.from_numpy(np.asarray(gt, np.float32)), torch.from_numpy(valid)
        rows[name] = {
            "frames": len(rgb),
            "learned": normal_metrics(pred, g, v),
            "facing_prior": normal_metrics(facing, g, v),
            "ms_per_frame": ms,
        }
        r = rows[name]
        print(f"{name:40s} {len(rgb):4d} frames  learned mean {r['learned']['mean_deg']:5.1f} "
              f"median {r['learned']['median_deg']:5.1f} "
              f"<22.5 {r['learned']['within_22.5']:.3f} | facing prior mean {r['facing_prior']['mean_deg']:5.1f} "
              f"<22.5 {r['facing_prior']['within_22.5']:.3f} | {ms:.1f} ms/frame", flush=True)

    for i in range(args.synthetic):
        s = render_synthetic_normals(9_000_000 + i, 8, *hw)
        score(f"synthetic_{9_000_000 + i} (held out)", s.rgb, s.normals, s.valid)
    for name, seq in _sequences(root, args.frames, hw):
        n, ok = normals_from_gt_depth(seq.depth, seq.intrinsics)
        score(name, seq.rgb, n, ok)
    if args.out:
        write_json(args.out, {"weights": est.version, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
