"""Scale guidance's gain over ``baseline`` as a function of the base model's competence, measured with
the oracle base model (an instrument for testing the method, not a depth estimator; docs/oracle.md).

For each oracle ``error`` level and video length: ``baseline``, ``post-scale``, and ``scale`` under the
paper's absolute early stop and under ``scale.early_stop_mode=auto`` (relative here); AbsRel after one
alignment per video, the frame-scale spread and the per-window AbsRel of ``baseline``. Scale guidance
only (no geometry guidance: on these CPUs it costs minutes per window). The error magnitudes are the
oracle's defaults, not calibrated to DepthCrafter (issue 38, part 2).

    python -m benchmarks.studies.oracle.scale_gain [--source PATH | --seed 9100005] [--lengths 150,270,450]
        [--errors 0,0.1,0.3,1,2] [--oracle JSON] [--set KEY=VALUE ...]
        [--out benchmarks/studies/oracle/results/scale_gain_7scenes.json]

``--oracle`` gives the oracle's other options (e.g. ``'{"field": 0, "noise": 0}'``: the scale walk alone);
``--set`` changes the method's configuration in every variant (e.g. ``scale.fit=symmetric``).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

VARIANTS = (("baseline", "baseline", {}), ("post-scale", "post-scale", {}), ("scale (paper's stop)", "scale", {}),
            ("scale (auto stop)", "scale", {"scale.early_stop_mode": "auto"}))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--source", default=None, help="an input with ground-truth depth (default: a synthetic walk)")
    p.add_argument("--seed", type=int, default=9100005, help="synthetic walk seed without --source")
    p.add_argument("--lengths", default="150,270,450")
    p.add_argument("--errors", default="0,0.1,0.3,1,2")
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--window", type=int, default=90)
    p.add_argument("--overlap", type=int, default=30)
    p.add_argument("--oracle", default="{}", help="the oracle's other options, as JSON")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="configuration for every variant")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.evaluation import metrics
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.video import run_windows

    lengths = [int(v) for v in args.lengths.split(",")]
    oracle_options = json.loads(args.oracle)
    common = {}
    for pair in args.set:
        k, _, v = pair.partition("=")
        try:
            common[k] = json.loads(v)
        except json.JSONDecodeError:
            common[k] = v
    if args.source:
        from depthsync_tasks.inputs import open_input

        vi = open_input(args.source, resolution=(args.height, args.width), max_frames=max(lengths))
        rgb_u8, depth, K = np.asarray(vi.frames), np.asarray(vi.gt_depth, np.float32), vi.intrinsics
    else:
        from depthsync_tasks.inputs.synthetic import render_walkthrough

        sc = render_walkthrough(args.seed, num_frames=max(lengths), height=args.height, width=args.width)
        rgb_u8, depth, K = sc.rgb, sc.depth, sc.intrinsics
    rows = []
    for error in [float(e) for e in args.errors.split(",")]:
        model = OracleDepthModel(frames=rgb_u8, gt_depth=depth, error=error, **oracle_options)
        for n in lengths:
            rgb = torch.from_numpy(rgb_u8[:n]).permute(0, 3, 1, 2).float().div(255.0)
            for label, preset, changes in VARIANTS:
                cfg = get_preset(preset).override({"window.size": args.window, "window.overlap": args.overlap,
                                                   **common, **changes})
                out = run_windows(model, rgb, cfg, intrinsics=K)
                d = out.values.numpy()
                ev = metrics.evaluate_depth(d, depth[:n], windows=out.windows)
                cons = metrics.consistency(d, depth[:n])
                rows.append({"error": error, "frames": n, "variant": label, "abs_rel": ev["abs_rel"],
                             "delta1": ev["delta1"], "per_window_abs_rel": ev["per_window"]["abs_rel"],
                             "frame_scale_spread": cons["frame_scale_spread"]})
                print(f"error {error:<4g} {n:5d} frames {label:22s} AbsRel {ev['abs_rel']:.4f} "
                      f"per-window {ev['per_window']['abs_rel']:.4f} spread {cons['frame_scale_spread']:.4f}",
                      flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"input": args.source or f"synthetic-walk seed {args.seed}",
                       "model": "oracle (an instrument for testing the method, not a depth estimator)",
                       "oracle_options": oracle_options, "set": common,
                       "command": "python -m benchmarks.studies.oracle.scale_gain " + " ".join(argv or sys.argv[1:]),
                       "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
