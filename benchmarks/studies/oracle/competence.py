"""DepthSync measured across a base model of known competence: the oracle (**an instrument for testing the
method, not a depth estimator**, docs/oracle.md) at its frozen DepthCrafter calibration
(``setting=depthcrafter``) and along its ``error`` dial (issue 38, part 2).

Every job is one (input, preset variant, oracle ``error``, run length): the video's first ``length`` frames
run through ``run_windows`` (windows 90/30 at 96x128, Lucas-Kanade tracks per window as the ``video`` flow's
default tracker gives them, no normals), then every shorter prefix length of the form ``90 + 60 k`` in
``LENGTHS`` is evaluated from the first windows of the same run (a window depends only on its frames, the
previous window and its seed). Per length: AbsRel and delta1 after one alignment per video, per-window AbsRel,
drift (global minus per-window AbsRel), the window scale spread (std / mean of the per-window fitted scales),
MFC (aligned depth warped to the next frame with the true poses), the frame-scale spread and the disparity
correlation (``metrics.consistency``: measures a flat or self-consistent-but-wrong prediction cannot win).

Inputs: a held-out synthetic walk (seed 9,400,001, 1000 frames, never used for a choice) and 7-Scenes
RedKitchen (600 frames, evaluation only). Each job writes one JSON file under ``--out`` (resume: a job whose
file exists is skipped; two workers can share a queue, a job is claimed by creating ``NAME.lock``).

    python -m benchmarks.studies.oracle.competence [--plan all|table|gain|property|cut|uncut] \\
        [--out benchmarks/studies/oracle/results/competence]
    python -m benchmarks.studies.oracle.competence --list      # the jobs and whether each is done
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import torch

HELD_OUT_WALK = 9_400_001
LENGTHS = (150, 270, 450, 1000)
H, W = 96, 128

#: the ``fast`` preset's geometry guidance (presets.py), for the cheaper stand-ins of the geometry presets
FAST_GEOMETRY = {"geometry.resolution_factor": 2, "geometry.iters": 20, "geometry.lr": {"-2": 0.04, "-1": 0.08},
                 "geometry.refine_iters": 5, "geometry.refine_lr_factor": 0.25}

#: label -> (preset, configuration changes)
VARIANTS = {
    "baseline": ("baseline", {}),
    "scale": ("scale", {}),
    "scale-auto": ("scale", {"scale.early_stop_mode": "auto"}),
    "lite": ("lite", {}),
    "lite-auto": ("lite", {"scale.early_stop_mode": "auto"}),
    "geometry": ("geometry", {}),
    "paper": ("paper", {}),
    "paper-auto": ("paper", {"scale.early_stop_mode": "auto"}),
    "fast": ("fast", {}),
    "fast-auto": ("fast", {"scale.early_stop_mode": "auto"}),
    "post-scale": ("post-scale", {}),
    "post-geometry": ("post-geometry", {}),
    "post-both": ("post-both", {}),
    # fast's geometry in the other geometry presets: 6x cheaper on this CPU, so that the campaign fits
    "geometry-fast": ("geometry", FAST_GEOMETRY),
    "post-geometry-fast": ("post-geometry", {**FAST_GEOMETRY, "post.geometry_iters": 20}),
    "post-both-fast": ("post-both", {**FAST_GEOMETRY, "post.geometry_iters": 20}),
}


GAIN_ERRORS = (0.0, 0.25, 0.5, 2.0, 3.0, 4.0)  # with 1 (the calibration itself) from the table


def plan(name: str) -> list[tuple[str, str, float, int]]:
    """(input, variant, error, run length) of a plan, in the order they run: ``table`` (the frozen setting,
    both inputs), ``gain`` (the walk along the ``error`` dial), ``all`` (both, most informative first, so that
    what a time limit cuts is the least needed)."""
    w, s = "walk", "7scenes"
    cheap = ["baseline", "post-scale", "scale", "scale-auto", "lite", "lite-auto"]
    t1 = [(w, v, 1.0, 1000) for v in cheap] + [(s, v, 1.0, 600) for v in cheap]
    t2 = [(w, "paper-auto", 1.0, 450), (s, "paper-auto", 1.0, 450), (w, "fast-auto", 1.0, 1000),
          (s, "fast-auto", 1.0, 600), (w, "paper", 1.0, 450), (s, "paper", 1.0, 450)]
    t3 = [(w, "geometry", 1.0, 450), (w, "post-both", 1.0, 450), (w, "fast", 1.0, 450), (s, "geometry", 1.0, 450),
          (s, "post-both", 1.0, 450), (s, "fast", 1.0, 450)]
    t4 = [(w, "post-geometry", 1.0, 450), (s, "post-geometry", 1.0, 450), (w, "paper-auto", 1.0, 1000)]
    g1 = [(w, v, e, 1000) for e in GAIN_ERRORS for v in ("baseline", "scale-auto", "post-scale")]
    g2 = [(w, "fast-auto", e, 450) for e in GAIN_ERRORS]
    g3 = [(w, "paper-auto", e, 450) for e in (0.25, 2.0, 4.0)]
    g4 = [(w, "paper-auto", e, 450) for e in (0.0, 0.5, 3.0)] + [(w, "fast-auto", e, 1000) for e in GAIN_ERRORS]
    g4 += [(w, "paper", e, 450) for e in GAIN_ERRORS]
    cut = [(s, "fast-auto", 1.0, 600), (w, "geometry-fast", 1.0, 450), (w, "post-both-fast", 1.0, 450)]
    cut += [(w, "fast-auto", e, 450) for e in (2.0, 0.5, 4.0, 0.25, 3.0, 0.0)]
    cut += [(w, "post-geometry-fast", 1.0, 450), (s, "geometry-fast", 1.0, 450), (s, "post-both-fast", 1.0, 450),
            (w, "fast", 1.0, 450), (s, "fast", 1.0, 450)]
    cut += [(w, "fast-auto", 3.0, 1000), (s, "post-geometry-fast", 1.0, 450), (w, "fast-auto", 2.0, 1000)]
    if name == "cut":  # what fits the shared CPU's time (docs/oracle.md says what was cut)
        return cut
    if name == "uncut":  # what "cut" stood in for, run later on an idle machine, most needed first
        return [(w, "paper-auto", 1.0, 1000), (s, "paper-auto", 1.0, 600), (w, "paper", 1.0, 1000),
                (s, "paper", 1.0, 600), (w, "geometry", 1.0, 450), (w, "post-both", 1.0, 450),
                (w, "post-geometry", 1.0, 450), (w, "fast", 1.0, 1000)] + [
                (w, v, e, 1000) for v in ("fast", "paper") for e in (3.0, 2.0, 0.5, 4.0, 0.25, 0.0)]  # the gain curve
    if name == "table":
        return t1 + t2 + t3 + t4
    if name == "gain":
        return g1 + g2 + g3 + g4
    if name == "all":
        return t1 + g1 + t2 + g2 + t3 + g3 + t4 + g4
    raise SystemExit(f"competence: --plan {name!r}: expected table, gain, all, cut or uncut")


#: the property study: the frozen setting with one or two of its choices undone (label -> oracle options)
PROPERTY = {"shared0.5": {"shared": 0.5}, "shared0.5-walk-as-was": {"shared": 0.5, "walk_memory": 0.0},
            "walk-as-was": {"walk_memory": 0.0}}


def property_plan() -> list[tuple[str, str, float, int, str]]:
    return [("walk", v, 1.0, 1000, k) for k in PROPERTY for v in ("baseline", "scale-auto")]


def job_name(inp: str, variant: str, error: float, length: int, changed: str | None = None) -> str:
    return f"{inp}_{variant}_e{error:g}_n{length}" + (f"_{changed}" if changed else "")


def load_input(inp: str, data_root: Path | None) -> dict:
    if inp == "walk":
        from benchmarks.studies.oracle.calibrate import walk

        return {**walk(HELD_OUT_WALK, 1000), "label": f"synthetic walk {HELD_OUT_WALK} (held out), 96x128"}
    if inp == "7scenes":
        from depthsync_tasks.inputs import open_input

        path = data_root / "7scenes_redkitchen"
        vi = open_input(str(path), resolution=(H, W), max_frames=600)
        return {"rgb": np.asarray(vi.frames), "depth": np.asarray(vi.gt_depth, np.float32), "K": vi.intrinsics,
                "poses": np.asarray(vi.gt_poses), "label": "7-Scenes RedKitchen (evaluation only), 96x128"}
    raise ValueError(f"unknown input {inp!r}")


def evaluate(d: np.ndarray, data: dict, wins: list[tuple[int, int]]) -> dict:
    """The figures of one prediction ``d`` ``[L,H,W]`` (disparity) on the first ``L`` frames."""
    from depthsync_tasks.evaluation import metrics
    from depthsync_tasks.evaluation.alignment import align_disparity_global

    L = d.shape[0]
    g = data["depth"][:L]
    ev = metrics.evaluate_depth(d, g, windows=wins)
    cons = metrics.consistency(d, g)
    scales = np.array([s for s in ev["per_window"]["scales"] if s is not None], float)
    aligned, _ = align_disparity_global(d, g)
    mf = metrics.mfc(aligned, data["poses"][:L], data["K"], max_gap=1, mask=g > 0)
    pw = ev["per_window"]["abs_rel"]
    return {"abs_rel": ev["abs_rel"], "delta1": ev["delta1"], "per_window_abs_rel": pw,
            "drift": ev["abs_rel"] - pw, "window_scale_spread": float(scales.std() / abs(scales.mean())),
            "mfc": mf["mfc"], "frame_scale_spread": cons["frame_scale_spread"],
            "disparity_corr": cons["disparity_corr"], "windows": len(wins)}


def run_job(inp: str, variant: str, error: float, length: int, data: dict, tracks_cache: dict,
            changed: str | None = None) -> dict:
    from depthsync_plugins.builtin.oracle import OracleDepthModel
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.stitching import stitch_windows
    from depthsync_tasks.method.video import run_windows
    from depthsync_tasks.tracking import LucasKanadeTracker

    n = min(length, data["rgb"].shape[0])
    if changed is None:
        oracle = {"setting": "depthcrafter", "error": error}
    else:  # the frozen setting written out, with the property study's change
        from depthsync_tasks.models.oracle import SETTINGS

        oracle = {**SETTINGS["depthcrafter"], **PROPERTY[changed], "error": error}
    model = OracleDepthModel(frames=data["rgb"][:n], gt_depth=data["depth"][:n], **oracle)
    rgb = torch.from_numpy(data["rgb"][:n]).permute(0, 3, 1, 2).float().div(255.0)
    preset, changes = VARIANTS[variant]
    cfg = get_preset(preset).override({"window.size": 90, "window.overlap": 30, **changes})

    def tracks(s: int, e: int):
        # called once per window as it starts: its time in the log lets a long run be timed as it goes
        print(f"  {variant} {inp} n{n}: window {s}-{e} at {time.perf_counter() - t0:.0f} s", flush=True)
        if (s, e) not in tracks_cache:
            tracks_cache[(s, e)] = LucasKanadeTracker().track(rgb[s:e])
        return tracks_cache[(s, e)]

    t0 = time.perf_counter()
    out = run_windows(model, rgb, cfg, intrinsics=data["K"], tracks=tracks)
    seconds = time.perf_counter() - t0
    res = {}
    for L in sorted({x for x in LENGTHS if x < n} | {n}):
        k = sum(1 for s, e in out.windows if e <= L)
        if L != n and out.windows[k - 1][1] != L:
            continue  # not a prefix of this run's windows
        wins = out.windows[:k]
        d = stitch_windows(model, out.results[:k], wins).numpy()
        res[str(wins[-1][1])] = evaluate(d, data, wins)
    iters = [int(s["scale"]["iters"]) for r in out.results for s in r.info["steps"] if "scale" in s]
    return {"input": data["label"], "variant": variant, "preset": preset, "changes": changes, "error": error,
            "run_frames": n, "oracle": oracle, "changed": changed,
            "model": "oracle (an instrument for testing the method, not a depth estimator)",
            "seconds": seconds, "scale_iters": iters, "lengths": res, "host": socket.gethostname()}


def _alive(lock: Path) -> bool:
    """Whether the worker whose pid ``lock`` holds still runs (on this machine)."""
    try:
        pid = int(lock.read_text().strip() or 0)
        if pid <= 0:
            return True  # being written: the claim's pid follows at once
        os.kill(pid, 0)
    except (ValueError, OSError):
        return False
    return True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--plan", default="all")
    p.add_argument("--out", default="benchmarks/studies/oracle/results/competence")
    p.add_argument("--data-root", default=None)
    p.add_argument("--list", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = property_plan() if args.plan == "property" else [(*j, None) for j in plan(args.plan)]
    if args.list:
        for j in jobs:
            name = job_name(*j)
            state = "done" if (out / f"{name}.json").exists() else ("running" if (out / f"{name}.lock").exists()
                                                                     else "todo")
            print(f"{state:8s} {name}")
        return 0
    from benchmarks.common import data_root

    root = data_root(args.data_root, "competence")
    inputs: dict[str, dict] = {}
    tracks: dict[str, dict] = {}
    for inp, variant, error, length, changed in jobs:
        name = job_name(inp, variant, error, length, changed)
        path, lock = out / f"{name}.json", out / f"{name}.lock"
        if path.exists():
            continue
        if lock.exists() and not _alive(lock):
            lock.unlink(missing_ok=True)  # left by a worker that was stopped
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            continue  # another worker has it
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        if path.exists():  # finished by another worker between the check above and the claim
            lock.unlink(missing_ok=True)
            continue
        try:
            if inp not in inputs:
                inputs[inp], tracks[inp] = load_input(inp, root), {}
            row = run_job(inp, variant, error, length, inputs[inp], tracks[inp], changed)
            row["command"] = "python -m benchmarks.studies.oracle.competence " + " ".join(
                argv if argv is not None else sys.argv[1:])
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(row, indent=1) + "\n")
            os.replace(tmp, path)
            last = row["lengths"][max(row["lengths"], key=int)]
            print(f"{name}: {row['seconds']:.0f} s  AbsRel {last['abs_rel']:.4f} drift {last['drift']:.4f} "
                  f"MFC {last['mfc']:.4f}", flush=True)
        finally:
            lock.unlink(missing_ok=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
