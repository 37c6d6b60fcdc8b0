"""Does in-loop geometry guidance move each frame's scale, and is that what makes ``fast``-``auto`` drift at
1000 frames? One experiment with the oracle (**an instrument for testing the method, not a depth
estimator**, docs/oracle.md), the held-out walk at the frozen setting, ``fast``-``auto``, 1000 frames,
exactly as ``benchmarks.studies.oracle.competence`` runs it, with geometry guidance wrapped:

- ``--mode measure``: the wrapper only records, for every geometry step of every window, each frame's scale
  change ``log(mean(after_f) / mean(before_f))`` of the model-space disparity (the run itself is unchanged:
  its figures must equal ``competence/walk_fast-auto_e1_n1000.json``'s);
- ``--mode held``: the same, and then each frame of the optimised disparity is divided by its scale change,
  so that geometry guidance keeps its within-frame corrections but cannot move a frame's scale (the
  denoiser and scale guidance still set it).

    python -m benchmarks.studies.oracle.geometry_scale --mode measure|held \\
        [--out benchmarks/studies/oracle/results/geometry_scale_MODE.json]

Per geometry call the JSON keeps the frames' log scale changes; the summary gives their spread within a
window (std over the window's frames), the overlap offset the chained fit carries on (mean over the window's
last ``overlap`` frames minus the mean over its first ``overlap``), and the run's figures per length.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

OVERLAP = 30


def _summary(calls: list[dict]) -> dict:
    out = {}
    for step in sorted({c["step"] for c in calls}):
        logs = [np.asarray(c["log_scale_change"]) for c in calls if c["step"] == step]
        spread = [float(x.std()) for x in logs]
        offset = [float(x[-OVERLAP:].mean() - x[:OVERLAP].mean()) for x in logs]
        out[str(step)] = {"windows": len(logs), "mean_within_window_spread": float(np.mean(spread)),
                          "mean_abs_overlap_offset": float(np.mean(np.abs(offset))),
                          "overlap_offset_sum": float(np.sum(offset)),
                          "mean_abs_window_change": float(np.mean([abs(x.mean()) for x in logs]))}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mode", choices=("measure", "held"), required=True)
    p.add_argument("--length", type=int, default=1000)
    p.add_argument("--variant", default="fast-auto")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    out = Path(args.out or f"benchmarks/studies/oracle/results/geometry_scale_{args.mode}.json")
    import torch

    from benchmarks.studies.oracle import competence
    from depthsync_tasks.method import guidance

    torch.set_num_threads(1)
    original = guidance.geometry_guidance
    calls: list[dict] = []

    def wrapped(model, x0_hat, *a, **k):
        before = model.decode(x0_hat)  # [T,H,W] model-space disparity
        x, info = original(model, x0_hat, *a, **k)
        after = model.decode(x)
        dims = tuple(range(1, after.ndim))
        s = (after.mean(dim=dims) / before.mean(dim=dims).clamp_min(1e-8)).clamp_min(1e-8)  # [T]
        calls.append({"log_scale_change": [round(float(v), 6) for v in torch.log(s)]})
        if args.mode == "held":
            x = model.encode(after / s.view(-1, *([1] * (after.ndim - 1)))).to(x0_hat)
        return x, info

    guidance.geometry_guidance = wrapped
    data = competence.load_input("walk", None)
    t0 = time.perf_counter()
    row = competence.run_job("walk", args.variant, 1.0, args.length, data, {})
    guidance.geometry_guidance = original
    n_windows = row["lengths"][max(row["lengths"], key=int)]["windows"]
    per_window = len(calls) // n_windows  # the windows run in order, each with the same geometry steps
    if per_window * n_windows != len(calls):
        raise SystemExit(f"geometry_scale: {len(calls)} geometry calls for {n_windows} windows: expected a multiple")
    for i, c in enumerate(calls):
        c["window"], c["step"] = i // per_window, i % per_window
    row.update({"study": "geometry_scale", "mode": args.mode, "geometry_calls": calls,
                "geometry_scale_summary": _summary(calls), "wall_seconds": time.perf_counter() - t0,
                "command": "python -m benchmarks.studies.oracle.geometry_scale " + " ".join(
                    argv if argv is not None else sys.argv[1:])})
    out.write_text(json.dumps(row, indent=1) + "\n")
    last = row["lengths"][max(row["lengths"], key=int)]
    print(f"{args.mode}: {row['seconds']:.0f} s  AbsRel {last['abs_rel']:.4f} drift {last['drift']:.4f} "
          f"frame-scale spread {last['frame_scale_spread']:.3f}  {json.dumps(row['geometry_scale_summary'])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
