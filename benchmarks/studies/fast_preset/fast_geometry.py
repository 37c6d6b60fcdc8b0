"""``fast`` against ``paper`` (and ``baseline``, ``lite``) in one run: guidance seconds and metrics.

    python -m benchmarks.studies.fast_preset.fast_geometry --synthetic 9101 9102 --frames 150            # selection
    python -m benchmarks.studies.fast_preset.fast_geometry --dataset 7scenes=../shared/data/7scenes_redkitchen:600 \\
        --lengths 600 --store /tmp/fast_geometry.zarr \\
        --out benchmarks/studies/fast_preset/results/fast_geometry_7scenes.json

Every preset runs through the ``benchmark`` flow (``depthsync_flows.benchmark.run_benchmark``: the
``video`` flow, every task cached in ``--store``), windows 90 / overlap 30 as ``depthsync
benchmark``, the embedded default model, the ``lk`` tracker, no normals. ``--synthetic SEED ...``
renders ``synthetic.render_scene(SEED, num_frames=--frames)`` at the model's 96x128, writes it as
a generic folder beside the store (``STORE.inputs/``, once, so a rerun on the same store is
cached) and adds it as a dataset (the scenes ``fast``'s settings were chosen on: 9101,
9102, 9103). ``--preset-set "NAME=KEY=JSON;KEY=JSON"`` adds a variant (the ``paper`` preset with those
``--set`` values) for selection runs.

Printed and written (``--out``, JSON): per dataset and preset the guidance seconds (geometry,
scale, their sum; total and per window; from the windows' own timing, so they are the seconds
this run measured unless the windows were cached, which the JSON says), the wall time, and the
metrics of the longest length (AbsRel, δ1, MFC, the frame scale spread and the disparity
correlation of ``evaluation.metrics.consistency``), plus for each preset other than ``paper``
its relative AbsRel / MFC difference to ``paper`` and its geometry-guidance speed-up. Timings
depend on the machine's load: compare presets of one run only.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")


def _configs(presets: list[str], variants: list[str], window: int, overlap: int) -> dict[str, dict]:
    from depthsync_tasks.method.presets import get_preset

    out = {}
    for p in presets:
        out[p] = get_preset(p).override({"window.size": window, "window.overlap": overlap}).to_dict()
    for v in variants:
        name, _, sets = v.partition("=")
        values = {}
        for item in sets.split(";"):
            k, _, val = item.partition("=")
            values[k.strip()] = json.loads(val)
        cfg = get_preset("paper").override({"window.size": window, "window.overlap": overlap, **values})
        cfg.preset = name
        out[name] = cfg.to_dict()
    return out


def summarise(results: dict, reference: str = "paper") -> dict:
    """Per dataset and preset: guidance seconds and the metrics of the longest length; relative
    differences and speed-ups against ``reference``."""
    out = {}
    for ds, d in results["datasets"].items():
        L = str(max(d["lengths"]))
        rows = {}
        for p, e in d["presets"].items():
            c = e["cost"]
            t = c.get("timing", {})
            m = e["lengths"][L]
            n = m["windows"]
            geo, sca = float(t.get("geometry_guidance", 0.0)), float(t.get("scale_guidance", 0.0))
            rows[p] = {
                "windows": n, "cached": c.get("cached"), "wall_s": c.get("wall_s"), "windows_s": c.get("windows_s"),
                "denoiser_s": t.get("denoiser"),
                "geometry_guidance_s": geo, "scale_guidance_s": sca, "guidance_s": geo + sca,
                "geometry_guidance_s_per_window": geo / n, "guidance_s_per_window": (geo + sca) / n,
                **{k: m.get(k) for k in ("abs_rel", "delta1", "abs_rel_pw", "mfc", "frame_scale_spread",
                                         "disparity_corr", "ate", "rpe_trans")},
            }
        ref = rows.get(reference)
        if ref:
            for p, r in rows.items():
                if p == reference:
                    continue
                for k in ("abs_rel", "mfc"):
                    if r.get(k) is not None and ref.get(k):
                        r[f"{k}_vs_{reference}"] = (r[k] - ref[k]) / ref[k]
                if r["guidance_s"] > 0 and ref["guidance_s"] > 0:
                    r[f"guidance_speedup_vs_{reference}"] = ref["guidance_s"] / r["guidance_s"]
                if r["geometry_guidance_s"] > 0 and ref["geometry_guidance_s"] > 0:
                    r[f"geometry_speedup_vs_{reference}"] = ref["geometry_guidance_s"] / r["geometry_guidance_s"]
        out[ds] = {"length": int(L), "presets": rows}
    return out


def _table(summary: dict) -> str:
    cols = [("windows", "win", "d"), ("geometry_guidance_s", "geom s", ".1f"),
            ("geometry_guidance_s_per_window", "geom s/win", ".2f"), ("scale_guidance_s", "scale s", ".2f"),
            ("wall_s", "wall s", ".0f"), ("abs_rel", "AbsRel", ".4f"), ("delta1", "d1", ".3f"), ("mfc", "MFC", ".5f"),
            ("frame_scale_spread", "fss", ".4f"), ("disparity_corr", "corr", ".3f"),
            ("abs_rel_vs_paper", "dAbsRel", "+.2%"), ("mfc_vs_paper", "dMFC", "+.2%"),
            ("geometry_speedup_vs_paper", "geom x", ".1f")]
    lines = []
    for ds, s in summary.items():
        lines.append(f"## {ds}, {s['length']} frames")
        lines.append("preset".ljust(14) + " ".join(h.rjust(10) for _, h, _ in cols))
        for p, r in s["presets"].items():
            cells = []
            for k, _, f in cols:
                v = r.get(k)
                cells.append(("–" if v is None else format(v, f)).rjust(10))
            lines.append(p.ljust(14) + " ".join(cells))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", action="append", default=[], metavar="NAME=PATH[:MAX_FRAMES]")
    ap.add_argument("--synthetic", type=int, nargs="*", default=[], metavar="SEED")
    ap.add_argument("--frames", type=int, default=150, help="frames of each synthetic scene")
    ap.add_argument("--presets", default="baseline,lite,paper,fast")
    ap.add_argument("--preset-set", action="append", default=[], metavar="NAME=KEY=JSON;KEY=JSON")
    ap.add_argument("--lengths", default="", help="comma-separated lengths (default: each dataset's full length)")
    ap.add_argument("--window", type=int, default=90)
    ap.add_argument("--overlap", type=int, default=30)
    ap.add_argument("--store", default=None, help="Zarr store (default: a new temporary folder)")
    ap.add_argument("--out", default=None, help="JSON file to write")
    ap.add_argument("--report", default=None, help="also write the benchmark report (markdown, PNGs) here")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from depthsync_flows import benchmark as B
    from depthsync_flows.settings import RunSettings

    store = args.store or os.path.join(tempfile.mkdtemp(prefix="fast_geometry_"), "store.zarr")
    datasets = [B.parse_dataset(d) for d in args.dataset]
    if args.synthetic:
        from depthsync_tasks.inputs.synthetic import render_scene

        for seed in args.synthetic:
            # beside the store and written once, so a rerun on the same store finds its input unchanged
            path = os.path.join(f"{store.rstrip('/')}.inputs", f"synthetic_{seed}_{args.frames}")
            if not os.path.isdir(path):
                render_scene(seed, num_frames=args.frames, height=96, width=128).write_folder(path)
            datasets.append(B.Dataset(f"synthetic_{seed}", path, args.frames))
    if not datasets:
        ap.error("give --dataset and/or --synthetic")
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    configs = _configs(presets, args.preset_set, args.window, args.overlap)
    lengths = [int(x) for x in args.lengths.split(",") if x.strip()] or [min(d.max_frames, 10**6) for d in datasets]
    comp = lambda kind, name: {"kind": kind, "name": name, "options": {}}  # noqa: E731
    settings = RunSettings(store=store,
                           config=configs[presets[0] if presets else next(iter(configs))],
                           model=comp("model", "depthsync-small"), tracker=comp("tracker", "lk"),
                           normals=comp("normals", "none"))
    t0 = time.perf_counter()
    results, visuals = B.benchmark_flow([vars(d) for d in datasets], configs, lengths, settings.to_dict())
    results["command"] = ("python -m benchmarks.studies.fast_preset.fast_geometry "
                          + " ".join(sys.argv[1:] if argv is None else argv))
    summary = summarise(results)
    if args.report:
        from depthsync_flows.report import write_report

        results["findings"] = B.findings_for(results)
        print("report:", write_report(results, args.report, visuals))
    print(_table(summary))
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        doc = {"command": results["command"],
               "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch threads {torch.get_num_threads()}",
               "wall_s": time.perf_counter() - t0, "presets": {p: configs[p]["geometry"] for p in configs},
               "summary": summary, "results": results}
        with open(args.out, "w") as fh:
            json.dump(doc, fh, indent=1, sort_keys=True, default=float)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
