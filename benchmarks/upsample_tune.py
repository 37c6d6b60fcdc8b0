"""Choosing the upsampler's parameters on training sequences only (never on the evaluation ones).

Sequences (``../shared/data/train``, all 640x480): Redwood livingroom1 (rendered), TUM fr3 cabinet
key frames and SUN3D seq-01 (real). For each, two low-resolution inputs at the default model's
96x128 are upsampled back to 480x640 and compared with the ground truth:

* ``oracle``: the ground-truth disparity area-averaged to 96x128 (what a perfect model would give);
* ``model``: the default model's ``baseline`` prediction (one window of the first ``--frames``).

Methods: bilinear, the colour guided filter (``upsample_guided`` at its defaults) and joint
bilateral upsampling over a small grid of (sigma_spatial, sigma_range). Metrics as in
``benchmarks/upsample_eval.py`` (one global scale+shift in disparity, AbsRel over all valid pixels
and within 2 px of GT depth edges). The chosen defaults (``JBU_DEFAULTS``): among the settings that
do not degrade the oracle (mean AbsRel within +0.0005 of bilinear, edge AbsRel lower) and do not
raise the model's mean AbsRel, the one with the lowest mean edge AbsRel on the model's predictions.

    python benchmarks/upsample_tune.py --frames 24 --out benchmarks/results/upsample_tune.json
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from upsample_eval import _data_root, edge_band, metrics, predict  # noqa: E402


def oracle_disparity(depth: np.ndarray, h: int, w: int) -> np.ndarray:
    """GT disparity ``[T,H,W]`` area-averaged to ``h x w`` over valid pixels (holes in-filled by
    the valid pixels' mean of the same low-resolution cell, or the frame mean)."""
    valid = depth > 0
    disp = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0).astype(np.float32)
    d = F.adaptive_avg_pool2d(torch.from_numpy(disp)[:, None], (h, w))[:, 0]
    c = F.adaptive_avg_pool2d(torch.from_numpy(valid.astype(np.float32))[:, None], (h, w))[:, 0]
    out = d / c.clamp_min(1e-6)
    frame_mean = (d.sum((1, 2)) / c.sum((1, 2)).clamp_min(1e-6))[:, None, None]
    return torch.where(c > 0, out, frame_mean).numpy()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--data-root", default=None)
    p.add_argument("--out", default="benchmarks/results/upsample_tune.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    root = _data_root(args.data_root) / "train"

    from depthsync_plugins.builtin.small import SmallDepthModel

    from depthsync_tasks.outputs.upsample import upsample_bilinear, upsample_guided, upsample_joint_bilateral
    from depthsync_tasks.training import read_frames_folder, read_redwood, read_tum

    seqs = {
        "redwood_livingroom1": read_redwood(root / "redwood_livingroom1", max_frames=args.frames),
        "tum_fr3_cabinet_keyframes": read_tum(root / "tum_fr3_cabinet_keyframes", max_frames=args.frames),
        "sun3d_seq01": read_frames_folder(root / "sun3d_mit_76_studyroom" / "seq-01", max_frames=args.frames),
    }
    model = SmallDepthModel()
    h, w = model.default_resolution
    grid = list(itertools.product([0.5, 1.0, 1.5], [0.04, 0.08, 0.15]))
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
            for ss, sr in grid:
                row[f"jbu s{ss} r{sr}"] = metrics(upsample_joint_bilateral(low, seq.rgb, ss, sr), gt, band)
            table[f"{name}/{kind}"] = row
            b = row["bilinear"]
            for m, r in row.items():
                print(f"{name:26s} {kind:6s} {m:16s} AbsRel {r['abs_rel']:.4f} ({r['abs_rel'] - b['abs_rel']:+.4f})  "
                      f"edge {r['edge_abs_rel']:.4f} ({r['edge_abs_rel'] - b['edge_abs_rel']:+.4f})", flush=True)

    def score(method: str, kind: str) -> tuple[float, float]:
        rows = [table[f"{n}/{kind}"] for n in seqs]
        d_edge = float(np.mean([r[method]["edge_abs_rel"] - r["bilinear"]["edge_abs_rel"] for r in rows]))
        d_all = float(np.mean([r[method]["abs_rel"] - r["bilinear"]["abs_rel"] for r in rows]))
        return d_edge, d_all

    # admissible: no worse than bilinear on the oracle (a good model's prediction must not be
    # degraded: mean AbsRel within +0.0005, edges better); among those, the largest edge gain on
    # the model's own predictions without raising their mean AbsRel
    jbu = [m for m in table[next(iter(table))] if m.startswith("jbu")]
    ok = [m for m in jbu if score(m, "oracle")[1] <= 5e-4 and score(m, "oracle")[0] < 0 and score(m, "model")[1] <= 0]
    best = min(ok or jbu, key=lambda m: score(m, "model")[0])
    summary = {m: {"model": score(m, "model"), "oracle": score(m, "oracle")} for m in table[next(iter(table))]}
    print("chosen:", best, "mean change vs bilinear (edge, all) on model predictions:", summary[best]["model"],
          "on the oracle:", summary[best]["oracle"])
    report = {"command": "python benchmarks/upsample_tune.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "frames": args.frames, "sequences": list(seqs), "results": table,
              "mean_change_vs_bilinear": {m: {"model": {"edge_abs_rel": v["model"][0], "abs_rel": v["model"][1]},
                                              "oracle": {"edge_abs_rel": v["oracle"][0], "abs_rel": v["oracle"][1]}}
                                          for m, v in summary.items()},
              "chosen": best}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
        print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
