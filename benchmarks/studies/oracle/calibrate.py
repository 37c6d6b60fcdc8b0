"""Calibrate the oracle base model's error magnitudes to DepthCrafter, on ``baseline`` only and on
validation data only (issue 38, part 2). The oracle is **an instrument for testing the method, not a
depth estimator** (docs/oracle.md).

Data: the synthetic validation walks (seeds 9,100,001-9,100,004; rendered with 1000 frames, of which the
first 450 are used, so the camera moves as on the held-out walks) and the training sequences that hold a
90-frame window (``train/dttd_lab_scene002``, ``train/realsense_office``, ``train/redwood_livingroom1``).
Never 7-Scenes or TUM. Windows 90/30 at 96x128, ``baseline`` only.

Figures per oracle setting: per-window AbsRel (each window aligned on its own) and global AbsRel (one
alignment per video) of the walks at 150, 270 and 450 frames (prefixes: a ``baseline`` window depends only
on its frames and the previous window), their rise from 150 to 450 frames, and the training sequences'
per-window and global AbsRel at their full length. The targets (the paper's DepthCrafter): per-window AbsRel
0.10-0.14, global AbsRel up about 20 % from 150 to 450 frames (ScanNet 0.141 -> 0.171, Bonn 0.095 -> 0.143).

    python -m benchmarks.studies.oracle.calibrate [--grid default] \\
        [--out benchmarks/studies/oracle/results/calibrate.json]

The output is rewritten after every setting; a rerun skips the settings already in it (resume).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

WALKS = (9_100_001, 9_100_002, 9_100_003, 9_100_004)  # validation seeds (docs/oracle.md: 9,100,005 chose the stop)
TRAIN = ("dttd_lab_scene002", "realsense_office", "redwood_livingroom1")
LENGTHS = (150, 270, 450)
H, W = 96, 128
RENDER_FRAMES = 1000


def grid() -> list[dict]:
    """The settings tried. The scale walk is stationary (``walk_memory`` 30 frames, increments 0.02) and
    ``shared`` is 0.9, both chosen by what a video model does, not fitted (docs/oracle.md, "Calibration to
    DepthCrafter"); the per-window AbsRel is set by the field and the noise, the cross-window drift (the rise
    with length) by the prior's spread of the window's affine map."""
    base = {"scale_walk": 0.02, "walk_memory": 30, "shared": 0.9}
    out = [{**base, "field": f, "noise": n} for f in (0.05, 0.1, 0.15) for n in (0.02, 0.05)]
    out += [{**base, "field": f, "noise": 0.02, "prior_scale": p, "prior_shift": p}
            for p in (0.05, 0.03, 0.02) for f in (0.1, 0.15)]
    return out


def key(opts: dict) -> str:
    return json.dumps(opts, sort_keys=True)


def cache_dir() -> Path:
    d = Path(os.environ.get("DEPTHSYNC_ORACLE_CACHE", "/tmp/oracle_study_cache"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def walk(seed: int, frames: int = RENDER_FRAMES) -> dict:
    """A synthetic walk (``render_walkthrough(seed, frames, 96, 128)``), cached as npz."""
    path = cache_dir() / f"walk_{seed}_{frames}_{H}x{W}.npz"
    if not path.exists():
        from depthsync_tasks.inputs.synthetic import render_walkthrough

        sc = render_walkthrough(seed, num_frames=frames, height=H, width=W)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, rgb=sc.rgb, depth=sc.depth.astype(np.float32), K=sc.intrinsics, poses=sc.poses)
        os.replace(tmp, path)
    z = np.load(path)
    return {"rgb": z["rgb"], "depth": z["depth"], "K": z["K"], "poses": z["poses"]}


def training_sequence(name: str, root: Path) -> dict:
    if name == "redwood_livingroom1":
        from depthsync_tasks.training.readers import read_redwood

        seq = read_redwood(root / "train" / name, size=(H, W))
        rgb, depth = seq.rgb, seq.depth
        if rgb.shape[1:3] != (H, W):
            raise SystemExit(f"calibrate: {name} read at {rgb.shape[1:3]}, expected {(H, W)}")
        return {"rgb": rgb, "depth": depth.astype(np.float32), "K": seq.intrinsics, "poses": seq.poses}
    from depthsync_tasks.inputs import open_input

    vi = open_input(str(root / "train" / name), resolution=(H, W))
    return {"rgb": np.asarray(vi.frames), "depth": np.asarray(vi.gt_depth, np.float32), "K": vi.intrinsics,
            "poses": None}


def baseline_lengths(data: dict, opts: dict, lengths: tuple[int, ...]) -> dict[int, dict]:
    """``baseline`` with the oracle at ``opts`` on the first ``max(lengths)`` frames; global and
    per-window AbsRel / delta1 at each length (prefix windows)."""
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.evaluation import metrics
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.stitching import stitch_windows
    from depthsync_tasks.method.video import run_windows

    n = max(lengths)
    model = OracleDepthModel(frames=data["rgb"][:n], gt_depth=data["depth"][:n], **opts)
    rgb = torch.from_numpy(data["rgb"][:n]).permute(0, 3, 1, 2).float().div(255.0)
    cfg = get_preset("baseline").override({"window.size": 90, "window.overlap": 30})
    out = run_windows(model, rgb, cfg, intrinsics=data["K"])
    res = {}
    for L in lengths:
        k = sum(1 for s, e in out.windows if e <= L)
        wins = out.windows[:k]
        L = wins[-1][1]
        d = stitch_windows(model, out.results[:k], wins).numpy()
        ev = metrics.evaluate_depth(d, data["depth"][:L], windows=wins)
        res[L] = {"abs_rel": ev["abs_rel"], "delta1": ev["delta1"], "per_window_abs_rel": ev["per_window"]["abs_rel"]}
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="benchmarks/studies/oracle/results/calibrate.json")
    p.add_argument("--data-root", default=None)
    p.add_argument("--only", default=None, help="JSON list of settings instead of the grid")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from benchmarks.common import data_root

    root = data_root(args.data_root, "calibrate")
    settings = json.loads(args.only) if args.only else grid()
    out = Path(args.out)
    doc = json.loads(out.read_text()) if out.exists() else {
        "model": "oracle (an instrument for testing the method, not a depth estimator)",
        "preset": "baseline", "windows": [90, 30], "resolution": [H, W], "walks": list(WALKS),
        "train": list(TRAIN), "command": "python -m benchmarks.studies.oracle.calibrate " + " ".join(
            argv if argv is not None else sys.argv[1:]), "rows": []}
    done = {key(r["options"]) for r in doc["rows"]}
    walks = {s: walk(s) for s in WALKS}
    train = {n: training_sequence(n, root) for n in TRAIN}
    for opts in settings:
        if key(opts) in done:
            continue
        t0 = time.perf_counter()
        row = {"options": opts, "walks": {}, "train": {}}
        for s, data in walks.items():
            row["walks"][str(s)] = {str(L): v for L, v in baseline_lengths(data, opts, LENGTHS).items()}
        for n, data in train.items():
            T = int(data["rgb"].shape[0])
            L = 90 + 60 * ((T - 90) // 60)
            row["train"][n] = {str(k): v for k, v in baseline_lengths(data, opts, (L,)).items()}
        pw = [row["walks"][str(s)]["450"]["per_window_abs_rel"] for s in WALKS]
        g150 = [row["walks"][str(s)]["150"]["abs_rel"] for s in WALKS]
        g450 = [row["walks"][str(s)]["450"]["abs_rel"] for s in WALKS]
        tr_pw = [next(iter(v.values()))["per_window_abs_rel"] for v in row["train"].values()]
        row["summary"] = {"walk_per_window_450": float(np.mean(pw)), "walk_abs_rel_150": float(np.mean(g150)),
                          "walk_abs_rel_450": float(np.mean(g450)),
                          "walk_rise_150_450": float(np.mean(g450) / np.mean(g150) - 1),
                          "train_per_window": float(np.mean(tr_pw)), "seconds": time.perf_counter() - t0}
        doc["rows"].append(row)
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        os.replace(tmp, out)
        sm = row["summary"]
        print(f"{key(opts)}  walks: per-window {sm['walk_per_window_450']:.4f} global 150 {sm['walk_abs_rel_150']:.4f}"
              f" 450 {sm['walk_abs_rel_450']:.4f} rise {sm['walk_rise_150_450']:+.1%}  train per-window "
              f"{sm['train_per_window']:.4f}  ({sm['seconds']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
