"""Merge the results of benchmark runs of the same dataset made in separate stores (run side by
side to share the machine's two cores) into one report.

    python benchmarks/report/long-synthetic/merge.py OUT RESULTS.json[:SUFFIX] ... [store=STORE:PRESET,...]

Each RESULTS.json is the ``results.json`` a ``depthsync benchmark --out DIR`` wrote. A
``store=STORE:PRESETS`` part reads the cells of a benchmark run that was stopped after those presets,
before it wrote its report: the evaluate task's stored metrics records (one per preset and length,
the very numbers the report would have shown) and the stored windows' timings; its wall time and
memory are not known (the cost table shows "–"). Presets are
taken in the order given; a ``:SUFFIX`` renames that file's presets ``PRESET-SUFFIX`` (for a run
with ``--set`` overrides, e.g. ``:symmetric``). A preset that appears twice keeps its first run.
Nothing is recomputed: the numbers are those of the runs, the commands of every run are listed.
Time slices and error maps need the stored arrays and are left to the single runs' reports.
"""
from __future__ import annotations

import json
import os
import sys


def from_store(store: str, presets: list[str], window: int = 90, overlap: int = 30) -> dict:
    """A results dict (``depthsync_flows.benchmark`` layout) from a store's metrics records."""
    from depthsync_flows.benchmark import cell_entry
    from depthsync_storage import DepthStore

    from depthsync_tasks.method.windows import plan_windows

    st = DepthStore.open(store, mode="r")
    out: dict = {"datasets": {}, "command": f"(cells read from the store {store}: presets {','.join(presets)})"}
    for vid in st.video_ids():
        v = st.video(vid)
        recs = [v.read_attrs(f"metrics/{k}") for k in v.children("metrics")]
        win = {}
        for s in v.children("windows"):
            ws = [v.record(f"windows/{s}/{w}") or {} for w in v.children(f"windows/{s}")]
            if ws:
                win[ws[0].get("config_hash")] = ws
        d = {"path": vid, "presets": {}}
        for p in presets:
            mine = [r for r in recs if r.get("preset") == p]
            if not mine:
                raise SystemExit(f"{store}: no metrics of preset {p!r}")
            entry = {"lengths": {}, "config_hash": mine[0].get("config_hash")}
            for r in mine:
                space = r["metrics"]["depth"].get("pred_space", "disparity")
                L = int(v.shape(f"{r['stitched']}/{space}")[0])  # prefixes share the run's max_frames
                n = len(plan_windows(L, window, overlap))
                entry["lengths"][str(L)] = cell_entry(r["metrics"], n)
            ws = win.get(mine[0].get("config_hash"), [])
            timing: dict = {}
            for w in ws:
                for k, val in (w.get("timing") or {}).items():
                    timing[k] = timing.get(k, 0.0) + float(val)
            T = max(int(k) for k in entry["lengths"])
            entry["cost"] = {"frames": T, "windows": len(ws), "wall_s": None, "windows_s": timing.get("total"),
                             "timing": timing, "peak_rss_mb": None, "cached": False,
                             "note": "read from the store: wall time and memory not recorded"}
            d["presets"][p] = entry
            d["lengths"] = sorted(int(k) for k in entry["lengths"])
        out["datasets"][vid] = d
    return out


def main(argv: list[str]) -> int:
    from depthsync_flows.benchmark import findings_for
    from depthsync_flows.report import write_report

    out, parts = argv[0], argv[1:]
    merged: dict = {"datasets": {}, "commands": []}
    # a store names a video after its folder, the benchmark a dataset: match a store's videos to the
    # datasets of the results files by folder name (results files first, so their names are known)
    parts = sorted(parts, key=lambda x: x.startswith("store="))
    for part in parts:
        if part.startswith("store="):
            store, _, presets = part[len("store="):].rpartition(":")
            res, suffix, path = from_store(store, presets.split(",")), "", store
        else:
            path, _, suffix = part.partition(":")

            res = json.load(open(path))
        merged["commands"].append(res.get("command", "") + (f"   (presets renamed *-{suffix})" if suffix else ""))
        merged.setdefault("meta", res.get("meta", {}))
        for ds, d in res["datasets"].items():
            ds = next((n for n, m in merged["datasets"].items() if os.path.basename(m["path"]) == ds), ds)
            m = merged["datasets"].setdefault(ds, {"path": d["path"], "lengths": d["lengths"], "presets": {}})
            if m["lengths"] != d["lengths"]:
                raise SystemExit(f"{path}: lengths {d['lengths']} differ from {m['lengths']}")
            for p, e in d["presets"].items():
                m["presets"].setdefault(f"{p}-{suffix}" if suffix else p, e)
    from depthsync_tasks.method.presets import presets as known

    order = list(known())
    for d in merged["datasets"].values():  # the presets in `depthsync presets` order, variants after
        rank = lambda p: (order.index(p.split("-")[0]) if p in order or p.split("-")[0] in order else len(order), p)  # noqa: E731
        rank2 = lambda p: (order.index(p), "") if p in order else rank(p)  # noqa: E731
        d["presets"] = {p: d["presets"][p] for p in sorted(d["presets"], key=rank2)}
    merged["command"] = (
        " ;  ".join(merged["commands"]) + " ;  python benchmarks/report/long-synthetic/merge.py " + " ".join(argv)
    )
    merged["meta"] = dict(merged["meta"], store="one per run (see the commands)")
    merged["findings"] = findings_for(merged)
    print(write_report(merged, out, {}))
    for f in merged["findings"]:
        print("-", f)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
