"""``stitch.scale_fusion`` offline: a ``tracked-cameras`` run's stored windows fused with the model's own
per-window scale at several stiffnesses, blended as the stitch blends them, and scored after one global
alignment (docs/measurements.md, "Fusing the chain with the model's scale").

    python -m benchmarks.studies.chain_replay.scale_fusion --windows TRACKED_KEY_DIR --input DIR
        [--raw BASELINE_KEY_DIR] [--stiffness 0,3,10,30,100] [--order 1|2] [--out FILE.json]

``--windows``: the run's key folder (``STORE/VIDEO/windows/KEY/``, the one holding ``w000``...). Each
window's model scale is read from its record (``info.post.anchor.model_scale``); for windows made
before records carried it, ``--raw`` names a ``baseline`` run's key folder of the same video and windows,
whose values are the same prediction before anchoring (``tracked-cameras`` runs no guidance in the
loop), and the scale is computed from them as the anchoring computes it. Stiffness 0 in the list means
"off" (the windows as stored), as in the configuration.

Develop on the validation walks (``synthetic-walk=9100004:1000@384x512``, ``9100005``), never on the
held-out 910,001 or 7-Scenes.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np
import torch

from benchmarks.common import require_folders
from benchmarks.studies.chain_replay.chain_replay import blend  # the stitcher's blend, on values


def _windows(folder: str) -> list[tuple[int, int, np.ndarray, dict]]:
    import zarr

    out = []
    for w in sorted(glob.glob(os.path.join(folder, "w[0-9]*"))):
        attrs = json.load(open(os.path.join(w, "zarr.json")))["attributes"]
        values = np.asarray(zarr.open_array(os.path.join(w, "values"), mode="r"), np.float64)
        out.append((int(attrs["start"]), int(attrs["end"]), values, attrs.get("info") or {}))
    if not out:
        raise SystemExit(f"{folder}: no windows (expected the key folder holding w000, w001, ...)")
    return out


def fuse(windows_dir: str, raw_dir: str | None, source: str, stiffnesses: list[float], order: int = 2,
         log=print) -> dict:
    from depthsync_tasks.evaluation.metrics import evaluate_depth
    from depthsync_tasks.inputs.readers import open_input
    from depthsync_tasks.method.fusion import model_scale, rescale, window_corrections

    trk = _windows(windows_dir)
    raw = _windows(raw_dir) if raw_dir else None
    if raw is not None and [(s, e) for s, e, *_ in raw] != [(s, e) for s, e, *_ in trk]:
        raise SystemExit(f"--raw {raw_dir}: its windows are not those of --windows {windows_dir}")
    wins = [(s, e) for s, e, *_ in trk]
    records = [((i.get("post") or {}).get("anchor") or {}) for *_, i in trk]
    maps = [r.get("map") for r in records]
    first = next((m for m in maps if m is not None), None)
    for w, r in enumerate(records):
        if "model_scale" not in r:
            if raw is None:
                raise SystemExit(f"window {w} has no model_scale in its record: give --raw (a baseline run's windows)")
            # as the anchoring records it: 1 before the first map (the window is the prediction), else the fit
            r["model_scale"] = 1.0 if r.get("map") is None else model_scale(trk[w][2], raw[w][2], first[1])
    vi = open_input(source, resolution=trk[0][2].shape[1:])
    gt = np.asarray(vi.gt_depth, np.float64)[: wins[-1][1]]
    rows = []
    for lam in stiffnesses:
        if lam > 0:
            f = window_corrections(records, lam, order)
            outs = [rescale(v, c, f["shift"]) for c, (_, _, v, _) in zip(f["factors"], trk)]
        else:
            f = {"factors": [1.0] * len(trk)}
            outs = [v for _, _, v, _ in trk]
        pred = blend(wins, outs)
        r = evaluate_depth(torch.from_numpy(pred).float(), torch.from_numpy(gt).float(), windows=wins)
        row = {"stiffness": lam, "order": order, "abs_rel": r["abs_rel"], "delta1": r["delta1"],
               "abs_rel_per_window": r["per_window"]["abs_rel"], "factors": f["factors"]}
        rows.append(row)
        log(f"stiffness {lam:g}, order {order}: AbsRel {row['abs_rel']:.4f} "
            f"(per window {row['abs_rel_per_window']:.4f}), "
            f"delta1 {row['delta1']:.3f}; factors " + " ".join(f"{x:.2f}" for x in row["factors"]))
    return {"windows": windows_dir, "raw": raw_dir, "input": source, "frames": wins[-1][1],
            "model_scales": [r["model_scale"] for r in records], "rows": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--windows", required=True, help="a tracked-cameras run's key folder (STORE/VIDEO/windows/KEY/)")
    p.add_argument("--raw", default=None, help="a baseline run's key folder of the same windows (for old records)")
    p.add_argument("--input", required=True, help="the video's folder (ground truth)")
    p.add_argument("--stiffness", default="0,3,10,30,100", help="comma-separated stiffnesses (0: off)")
    p.add_argument("--order", type=int, choices=(1, 2), default=2,
                   help="the smoother's difference order (1: random walk)")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    try:
        lams = [float(x) for x in a.stiffness.split(",") if x.strip()]
    except ValueError:
        p.error(f"--stiffness {a.stiffness!r}: expected comma-separated numbers, e.g. 0,3,10")
    if not lams or any(x < 0 for x in lams):
        p.error(f"--stiffness {a.stiffness!r}: expected numbers >= 0")
    require_folders(p, [(a.windows, "--windows"), (a.raw, "--raw"), (a.input, "--input")])
    out = fuse(a.windows, a.raw, a.input, lams, a.order)
    out["command"] = ("python -m benchmarks.studies.chain_replay.scale_fusion "
                      + " ".join(sys.argv[1:] if argv is None else argv))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
