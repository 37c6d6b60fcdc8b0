"""The camera checks of estimated cameras read on stored windows (issue 42): for each sequence that
``benchmarks/cameras_eval.py`` ran, each camera setting it estimated (and the input's poses) and each of the
``baseline`` run's windows, what the gates of ``geometry.camera_quality`` read with that setting's cameras on
the window's prediction and tracks:

* ``motion``: ``relative_motion_check`` with frames 10 apart (``post.anchor_motion_pool`` 0);
* ``pooled``: the same pooled over frames 10, 20, 40 and 80 apart (``post.anchor_motion_pool`` 80);
* ``size``: ``translation_size_check`` on the tracks triangulated as the anchoring does
  (``post.anchor_min_parallax_deg`` of ``known-cameras``);
* for the input's poses only, ``truth``: ``motion`` with the ground-truth depth in place of the prediction
  (what PnP's own error is where the depth is right).

Beside them, from ``cameras_eval``'s ``gate_study`` in its ``results.json`` (where it was run), each window's
AbsRel after its own fit when a run anchored it with those cameras, against ``baseline``'s: which windows the
anchoring made better or worse. Run from the checkout's root::

    python -m benchmarks.studies.camera_checks.readings --results benchmarks/report/cameras/results.json \\
        --work /tmp/camx/bench_work --sequence tum_fr1_rpy --sequence walk_9100004 --out readings.json
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

#: the resolution ``cameras_eval`` runs at
RESOLUTION = (96, 128)


def _clean(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def read_sequence(name: str, seq: dict[str, Any], work: Path) -> dict[str, Any]:
    """Per camera setting, per ``baseline`` window: the three readings (see the module docstring)."""
    import zarr

    from depthsync_tasks.geometry.alignment import depth_from_disparity
    from depthsync_tasks.geometry.camera_quality import relative_motion_check, translation_size_check
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.geometry.triangulation import triangulate_tracks
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.method.presets import get_preset

    min_par = get_preset("known-cameras").post.anchor_min_parallax_deg
    vi = open_input(seq["path"], resolution=RESOLUTION, max_frames=seq["frames"])
    K = np.asarray(vi.intrinsics, np.float64)
    gt_depth = np.asarray(vi.gt_depth, np.float64)
    store = work / f"{name}.zarr"
    if not store.is_dir():
        raise SystemExit(f"--sequence {name}: no store {store}; expected the --work folder of cameras_eval's run")
    root = zarr.open_group(str(store), mode="r")
    video = root[next(iter(root.group_keys()))]
    tracks = video["tracks"][next(iter(video["tracks"].group_keys()))]
    base = None
    for key in video["windows"].group_keys():
        wins = video["windows"][key]
        if json.loads(dict(wins["w000"].attrs)["config_json"]).get("preset") == "baseline":
            base = wins
    if base is None:
        raise SystemExit(f"--sequence {name}: {store} holds no baseline run")
    cams = {"input": np.asarray(vi.gt_poses, np.float64)}
    for setting, cam in seq["cameras"].items():
        txt = cam.get("poses_txt") or ""
        if setting != "input" and os.path.isfile(txt):
            cams[setting] = np.loadtxt(txt).reshape(-1, 4, 4)
    out: dict[str, Any] = {}
    for setting, c2w in cams.items():
        rows = []
        for w in sorted(base.group_keys()):
            r = dict(base[w].attrs)
            s, e = int(r["start"]), int(r["end"])
            c = c2w[s:e]
            posed = np.isfinite(c).all(axis=(1, 2))
            w2c = invert_pose(np.where(posed[:, None, None], c, np.eye(4)))
            vis = np.asarray(tracks[w]["visible"][:], bool) & posed[None, :]
            pts = np.asarray(tracks[w]["points"][:], np.float64)
            values = np.asarray(base[w]["values"][:], np.float64)
            depth = depth_from_disparity(values)
            X, ok = triangulate_tracks(pts, vis, K, w2c, min_parallax_deg=min_par)
            rows.append({"window": [s, e], "posed": int(posed.sum()),
                         "motion": _clean(relative_motion_check(depth, pts, vis, K, w2c, posed)),
                         "pooled": _clean(relative_motion_check(depth, pts, vis, K, w2c, posed, pool=80)),
                         "size": _clean(translation_size_check(values, pts, vis, w2c, X, ok))})
            if setting == "input":
                truth = np.where(gt_depth[s:e] > 0, gt_depth[s:e], np.nan)
                rows[-1]["truth"] = _clean(relative_motion_check(truth, pts, vis, K, w2c, posed))
        out[setting] = rows
        print(name, setting, "read", flush=True)
    return out


def outcomes(seq: dict[str, Any]) -> dict[str, list[Any]]:
    """Per camera setting, per window: ``[anchored AbsRel, baseline AbsRel]`` from ``gate_study`` where a run
    with those cameras anchored the window (the first such run), else None."""
    st = seq.get("gate_study") or {}
    runs = st.get("abs_rel_each") or {}
    if "baseline" not in runs:
        return {}
    base = runs["baseline"]["abs_rel_each"]
    out: dict[str, list[Any]] = {}
    for label, row in runs.items():
        setting = label.split(" ")[0]
        if label == "baseline" or "+" in setting:
            continue
        got = out.setdefault(setting, [None] * len(base))
        for i, (v, a) in enumerate(zip(row["abs_rel_each"], row["anchored"])):
            if a and v is not None and got[i] is None:
                got[i] = [v, base[i]]
    return out


def table(readings: dict[str, Any], results: dict[str, Any]) -> str:
    """Markdown: per sequence, setting and window, the readings and the anchoring's outcome."""
    lines = []
    for name, per in readings.items():
        lab = outcomes(results.get(name) or {})
        lines += [f"**{name}**", "", "| cameras | window | motion, 10 apart (rot° / par°) | motion, pooled 10–80 | "
                  "size spread (frames) | anchored AbsRel / baseline |", "|---|---|---|---|---|---|"]
        for setting, rows in per.items():
            for i, r in enumerate(rows):
                m, p, z = r["motion"], r["pooled"], r["size"]
                mot = "—" if m["ratio"] is None else \
                    f"{m['ratio']:.2f} ({m['rotation_deg']:.2f} / {m['parallax_deg']:.2f})"
                poo = "—" if p["ratio"] is None else f"{p['ratio']:.2f} ({p['pairs']} pairs)"
                siz = "—" if z["spread"] is None else f"×{z['spread']:.2f} ({z['frames']})"
                o = (lab.get(setting) or [None] * len(rows))[i] if i < len(lab.get(setting) or []) else None
                out = "—" if o is None else f"{o[0]:.3f} / {o[1]:.3f}" + (" worse" if o[0] > 1.01 * o[1] else "")
                t = r.get("truth")
                if t and t["ratio"] is not None:
                    mot += f"; true depth {t['ratio']:.2f}"
                lines.append(f"| `{setting}` | {r['window'][0]}-{r['window'][1]} | {mot} | {poo} | {siz} | {out} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", required=True, help="cameras_eval's results.json (the sequences, their cameras)")
    p.add_argument("--work", required=True, help="cameras_eval's --work folder (the stores)")
    p.add_argument("--sequence", action="append", required=True, help="a sequence name in --results")
    p.add_argument("--out", required=True, help="the readings (JSON); the table is printed")
    p.add_argument("--table", action="store_true", help="print the table of --out and stop")
    a = p.parse_args(argv)
    res_path = Path(a.results)
    if not res_path.is_file():
        raise SystemExit(f"--results {a.results}: no such file")
    results = json.loads(res_path.read_text())
    out_path = Path(a.out)
    readings = json.loads(out_path.read_text()) if out_path.is_file() else {}
    if not a.table:
        for name in a.sequence:
            if name not in results:
                raise SystemExit(f"--sequence {name}: not in {a.results} (it has {', '.join(results)})")
            readings[name] = read_sequence(name, results[name], Path(a.work))
            out_path.write_text(json.dumps(readings, indent=1))
    print(table({k: v for k, v in readings.items() if k in a.sequence}, results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
