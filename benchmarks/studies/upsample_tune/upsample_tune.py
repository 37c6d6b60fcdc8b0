"""Choosing the upsampler's parameters on training sequences only (never on the evaluation ones).

Sequences (``../shared/data/train``, all 640x480): Redwood livingroom1 (rendered), TUM fr3 cabinet
key frames, SUN3D seq-01 and SUN3D fragment-1 (real). For each, two low-resolution inputs at the default model's
96x128 are upsampled back to 480x640 and compared with the ground truth:

* ``oracle``: the ground-truth disparity area-averaged to 96x128 (what a perfect model would give);
* ``model``: the default model's ``baseline`` prediction (one window of the first ``--frames``).

Methods: bilinear, the colour guided filter (``upsample_guided`` at its defaults), plain joint
bilateral upsampling over a grid of (sigma_spatial, sigma_range), and the gated joint bilateral
(``gate_tau``: bilinear on smooth surfaces, joint bilateral at the values' discontinuities) over a
grid of (gate_tau, sigma_range). Metrics as in ``benchmarks.upsample_eval`` (one global
scale+shift in disparity, AbsRel over all valid pixels and within 2 px of GT depth edges). Changes
are relative to bilinear on the same input, in %. The chosen defaults (``JBU_DEFAULTS``): among
the settings that do not degrade the oracle (AbsRel no worse than bilinear on at least 3 of the 4
sequences, mean edge AbsRel lower) and do not raise the model's mean AbsRel or mean edge AbsRel,
the one with the largest mean edge gain on the model's predictions. (Redwood is rendered, colour
and depth exactly registered; on it any joint bilateral wins by 20-30 %, which would swamp a
mean over the real sequences: hence the count.)

    python -m benchmarks.studies.upsample_tune.upsample_tune --frames 16
"""
from __future__ import annotations

import argparse
import itertools
import sys

import numpy as np
import torch

from benchmarks.common import data_root, write_json
from benchmarks.upsample_eval import edge_band, metrics, oracle_disparity, predict


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--data-root", default=None)
    p.add_argument("--out", default="benchmarks/studies/upsample_tune/results/upsample_tune.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    root = data_root(args.data_root, "upsample_tune") / "train"

    from depthsync_plugins.builtin.small import SmallDepthModel

    from depthsync_tasks.outputs.upsample import upsample_bilinear, upsample_guided, upsample_joint_bilateral
    from depthsync_tasks.training import read_frames_folder, read_redwood, read_tum

    seqs = {
        "redwood_livingroom1": read_redwood(root / "redwood_livingroom1", max_frames=args.frames),
        "tum_fr3_cabinet_keyframes": read_tum(root / "tum_fr3_cabinet_keyframes", max_frames=args.frames),
        "sun3d_seq01": read_frames_folder(root / "sun3d_mit_76_studyroom" / "seq-01", max_frames=args.frames),
        "sun3d_fragment1": read_frames_folder(root / "sun3d_mit_76_studyroom" / "fragment-1-rgbd-frames",
                                              max_frames=args.frames),
    }
    model = SmallDepthModel()
    h, w = model.default_resolution
    grid = [(ss, sr, None) for ss, sr in itertools.product([0.5, 1.0], [0.02, 0.04, 0.08])]
    grid += [(0.5, sr, tau) for tau, sr in itertools.product([0.03, 0.06, 0.12], [0.04, 0.08])]
    table: dict[str, dict] = {}
    for name, seq in seqs.items():
        gt = seq.depth.astype(np.float32)
        H, W = gt.shape[1:]
        band = edge_band(gt)
        inputs = {"oracle": oracle_disparity(gt, h, w),
                  "model": predict(model, seq.rgb, window=min(90, len(seq)), overlap=0)[0]}
        for kind, low in inputs.items():
            row = {"bilinear": metrics(upsample_bilinear(low, H, W), gt, band),
                   "guided": metrics(upsample_guided(low, seq.rgb), gt, band)}
            for ss, sr, tau in grid:
                label = f"jbu s{ss} r{sr}" + (f" gate{tau}" if tau else "")
                row[label] = metrics(upsample_joint_bilateral(low, seq.rgb, ss, sr, gate_tau=tau), gt, band)
            table[f"{name}/{kind}"] = row
            b = row["bilinear"]
            for m, r in row.items():
                print(f"{name:26s} {kind:6s} {m:16s} AbsRel {r['abs_rel']:.4f} ({r['abs_rel'] - b['abs_rel']:+.4f})  "
                      f"edge {r['edge_abs_rel']:.4f} ({r['edge_abs_rel'] - b['edge_abs_rel']:+.4f})", flush=True)

    def rel(method: str, kind: str, metric: str) -> list[float]:
        rows = [table[f"{n}/{kind}"] for n in seqs]
        return [100 * (r[method][metric] / r["bilinear"][metric] - 1) for r in rows]

    def score(method: str, kind: str) -> tuple[float, float]:
        return float(np.mean(rel(method, kind, "edge_abs_rel"))), float(np.mean(rel(method, kind, "abs_rel")))

    # admissible: no worse than bilinear on the oracle (a good model's prediction must not be
    # degraded: AbsRel no worse on at least 3 of the 4 sequences, mean edge better), not worse on
    # the model's predictions (mean AbsRel and edge); among those the largest mean edge gain there
    jbu = [m for m in table[next(iter(table))] if m.startswith("jbu")]
    ok = [m for m in jbu if sum(x <= 0 for x in rel(m, "oracle", "abs_rel")) >= len(seqs) - 1
          and score(m, "oracle")[0] < 0 and score(m, "model")[0] <= 0 and score(m, "model")[1] <= 0]
    best = min(ok or jbu, key=lambda m: score(m, "model")[0])
    summary = {m: {"model": score(m, "model"), "oracle": score(m, "oracle")} for m in table[next(iter(table))]}
    for m in jbu:
        print(f"{m:24s} {'ok' if m in ok else '  '} model (edge, all) %: "
              f"{summary[m]['model'][0]:+.3f} {summary[m]['model'][1]:+.3f}"
              f"  oracle: {summary[m]['oracle'][0]:+.2f} {summary[m]['oracle'][1]:+.2f}"
              f"  oracle AbsRel per seq: {' '.join(f'{x:+.2f}' for x in rel(m, 'oracle', 'abs_rel'))}")
    print("chosen:", best, "mean % change vs bilinear (edge, all) on model predictions:", summary[best]["model"],
          "on the oracle:", summary[best]["oracle"])
    report = {"command": "python -m benchmarks.studies.upsample_tune.upsample_tune "
                         + " ".join(sys.argv[1:] if argv is None else argv),
              "frames": args.frames, "sequences": list(seqs), "results": table,
              "rule": "oracle AbsRel no worse than bilinear on >= n-1 sequences, mean oracle edge lower, model mean "
                      "AbsRel and edge no worse; then the largest mean edge gain on the model (changes in %)",
              "admissible": ok,
              "mean_pct_change_vs_bilinear": {m: {"model": {"edge_abs_rel": v["model"][0], "abs_rel": v["model"][1]},
                                              "oracle": {"edge_abs_rel": v["oracle"][0], "abs_rel": v["oracle"][1]}}
                                          for m, v in summary.items()},
              "chosen": best}
    if args.out:
        write_json(args.out, report, indent=2)
        print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
