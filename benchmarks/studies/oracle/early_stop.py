"""What scale guidance's early stop should mean outside the paper's latent space, measured with the
oracle base model (an instrument for testing the method, not a depth estimator; docs/oracle.md).

On a synthetic validation walk (or an input with ground truth, ``--source PATH``), the oracle at a few
``error`` levels runs ``baseline``, ``post-scale``
and ``scale`` under each early stop: the paper's absolute 5e-4 (``scale.early_stop_mode=absolute``),
no early stop (``scale.early_stop=0``) and the relative stop at several ratios
(``scale.early_stop_mode=relative``, ``scale.early_stop_ratio=R``). Figures: AbsRel after one
alignment per video, per-window AbsRel, the frame-scale spread (``evaluation.metrics.consistency``),
the iterations scale guidance ran per guided step.

    python -m benchmarks.studies.oracle.early_stop [--seed 9100005 | --source PATH] [--frames 270]
        [--errors 0.1,1] [--out benchmarks/studies/oracle/results/early_stop.json]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

RATIOS = (1e-1, 1e-2, 1e-3, 1e-4, 1e-6)


def variants() -> list[tuple[str, str, dict]]:
    """(label, preset, overrides) of every run."""
    out = [("baseline", "baseline", {}), ("post-scale", "post-scale", {}),
           ("scale, absolute 5e-4 (paper)", "scale", {}), ("scale, early_stop=0", "scale", {"scale.early_stop": 0.0})]
    out += [(f"scale, relative {r:g}", "scale", {"scale.early_stop_mode": "relative", "scale.early_stop_ratio": r})
            for r in RATIOS]
    return out


def run(seed: int, frames: int, height: int, width: int, window: int, overlap: int, errors: list[float],
        source: str | None = None) -> dict:
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.evaluation import metrics
    from depthsync_tasks.inputs.synthetic import render_walkthrough
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.video import run_windows

    if source:
        from depthsync_tasks.inputs import open_input

        vi = open_input(source, resolution=(height, width), max_frames=frames)
        rgb_u8, depth, K = np.asarray(vi.frames), np.asarray(vi.gt_depth, np.float32), vi.intrinsics
    else:
        sc = render_walkthrough(seed, num_frames=frames, height=height, width=width)
        rgb_u8, depth, K = sc.rgb, sc.depth, sc.intrinsics
    rgb = torch.from_numpy(rgb_u8).permute(0, 3, 1, 2).float().div(255.0)
    rows = []
    for error in errors:
        model = OracleDepthModel(frames=rgb_u8, gt_depth=depth, error=error)
        for label, preset, changes in variants():
            cfg = get_preset(preset).override({"window.size": window, "window.overlap": overlap, **changes})
            t0 = time.perf_counter()
            out = run_windows(model, rgb, cfg, intrinsics=K)
            d = out.values.numpy()
            ev = metrics.evaluate_depth(d, depth, windows=out.windows)
            cons = metrics.consistency(d, depth)
            iters = [int(s["scale"]["iters"]) for r in out.results for s in r.info["steps"] if "scale" in s]
            row = {"error": error, "variant": label, "abs_rel": ev["abs_rel"], "delta1": ev["delta1"],
                   "per_window_abs_rel": ev["per_window"]["abs_rel"],
                   "frame_scale_spread": cons["frame_scale_spread"], "iters": iters,
                   "seconds": time.perf_counter() - t0}
            rows.append(row)
            print(f"error {error:<5g} {label:32s} AbsRel {row['abs_rel']:.4f}"
                  f"  per-window {row['per_window_abs_rel']:.4f}"
                  f"  frame-scale spread {row['frame_scale_spread']:.4f}  iters {iters}", flush=True)
    return {"input": source or f"synthetic-walk seed {seed}", "frames": int(depth.shape[0]),
            "resolution": [height, width], "window": window, "overlap": overlap,
            "model": "oracle (an instrument for testing the method, not a depth estimator)", "rows": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=9100005, help="synthetic walk seed (a validation seed)")
    p.add_argument("--source", default=None, help="an input with ground-truth depth instead of a walk")
    p.add_argument("--frames", type=int, default=270)
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--window", type=int, default=90)
    p.add_argument("--overlap", type=int, default=30)
    p.add_argument("--errors", default="0.1,1", help="comma-separated oracle `error` levels")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    res = run(args.seed, args.frames, args.height, args.width, args.window, args.overlap,
              [float(e) for e in args.errors.split(",")], args.source)
    res["command"] = "python -m benchmarks.studies.oracle.early_stop " + " ".join(argv or __import__("sys").argv[1:])
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
