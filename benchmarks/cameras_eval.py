"""The camera estimators (``--cameras``) measured: their cameras against the ground-truth poses, their cost,
and ``known-cameras`` on them beside ``baseline`` and ``known-cameras`` on the true poses.

For each sequence (``--sequence NAME=PATH[:FRAMES]`` or ``NAME=synthetic-walk=SEED:FRAMES``) and each
estimator setting (``--settings``; see :data:`SETTINGS`):

1. the estimator alone, in a process of its own, on the frames at the processing resolution (what the
   run's camera task gives it) with the input's intrinsics unless the setting calibrates its own: seconds
   and peak resident memory per 100 frames, registered frames, ATE / RPE against the ground truth
   (``depthsync_tasks.evaluation.camera_accuracy``); its cameras are written as a ``poses.txt`` (NaN rows
   where not registered);
2. ``depthsync run --preset known-cameras --cameras file --cameras-option path=THAT`` (so the estimator's
   result is the one measured in 1, with the gates of estimated cameras, ``presets.ESTIMATED_CAMERA_GATES``),
   and ``baseline`` and ``known-cameras`` on the input's poses: AbsRel, delta1, drift (global minus
   per-window AbsRel), and how many windows were anchored, with why the others were not.

The cost (issue 42's 1000 frames at 640 px): ``--size 480x640`` hands the estimators the frames at that size
instead of the processing resolution, ``--depth ''`` skips the depth runs, ad-hoc settings
``colmap[-selfcal]@K=V@...`` try the ``colmap`` options (:func:`setting_of`), and ``--timing`` prints each
estimate's stages (PNG writes, extraction, matching, mapping), wall and CPU seconds per 100 frames, peak
memory and the load average::

    OMP_NUM_THREADS=1 nice -n 10 python -m benchmarks.cameras_eval --out benchmarks/report/cameras/speed \
        --size 480x640 --depth '' --sequence tum_fr1_rpy=../shared/data/tum_fr1_rpy:300 \
        --settings colmap-global-selfcal,colmap-selfcal@speed=fast

Every item is written to ``OUT/results.json`` as soon as it is done, and a rerun skips what is there
(``--redo`` to do it again), so a killed run goes on. Run it under ``nice`` on a shared machine::

    OMP_NUM_THREADS=1 nice -n 10 python -m benchmarks.cameras_eval --out benchmarks/report/cameras \\
        --sequence tum_fr1_rpy=../shared/data/tum_fr1_rpy:300 --sequence walk_9100004=synthetic-walk=9100004:300
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

#: estimator settings: name -> (estimator, options, whether it is handed the input's intrinsics)
SETTINGS: dict[str, tuple[str, dict[str, Any], bool]] = {
    "input": ("input", {}, True),
    "tracks": ("tracks", {}, True),
    "colmap-global": ("colmap", {"mapper": "global"}, True),
    "colmap-incremental": ("colmap", {"mapper": "incremental"}, True),
    # the new user's case: no intrinsics, one SIMPLE_RADIAL camera self-calibrated by the global mapper
    "colmap-global-selfcal": ("colmap", {"mapper": "global"}, False),
}
RESOLUTION = (96, 128)


def setting_of(setting: str) -> tuple[str, dict[str, Any], bool]:
    """A name of :data:`SETTINGS`, or an ad-hoc ``colmap`` setting: ``colmap@K=V@K=V`` (the input's camera
    handed to it) or ``colmap-selfcal@K=V...`` (self-calibrated), e.g. ``colmap-selfcal@speed=fast@overlap=5``.
    A suffix ``+growN`` (:func:`estimate_one`) estimates the first N frames first, then the whole sequence in a
    sibling folder: the grown video's case."""
    setting = setting.split("+grow", 1)[0]
    if setting in SETTINGS:
        return SETTINGS[setting]
    head, *pairs = setting.split("@")
    if head not in ("colmap", "colmap-selfcal") or not pairs or not all("=" in p for p in pairs):
        raise SystemExit(f"--settings: unknown {setting!r}; expected some of {', '.join(SETTINGS)} or "
                         "colmap[-selfcal]@K=V[@K=V...]")
    from depthsync_flows.cli.common import parse_value

    return "colmap", {k: parse_value(v) for k, v in (p.split("=", 1) for p in pairs)}, head == "colmap"


def _size(text: str | None) -> tuple[int, int]:
    """``--size HxW``: the frames' size handed to the estimators (default :data:`RESOLUTION`, the processing
    resolution; ``480x640`` the issue's 640-pixel case)."""
    if not text:
        return RESOLUTION
    h, _, w = text.lower().partition("x")
    if not (h.isdigit() and w.isdigit() and int(h) >= 8 and int(w) >= 8):
        raise SystemExit(f"--size {text!r}: expected HxW, e.g. 480x640")
    return int(h), int(w)


def _sequence(text: str, synthetic_root: str) -> tuple[str, str, int]:
    name, _, rest = text.partition("=")
    if not name or not rest:
        raise SystemExit(f"--sequence {text!r}: expected NAME=PATH[:FRAMES] or NAME=synthetic-walk=SEED:FRAMES")
    if rest.startswith("synthetic-walk="):
        from depthsync_flows.benchmark import parse_dataset

        ds = parse_dataset(rest, synthetic_root=synthetic_root)
        return name, ds.path, int(ds.max_frames)
    path, _, frames = rest.rpartition(":") if rest.rpartition(":")[2].isdigit() else (rest, "", "")
    if not os.path.exists(path):
        raise SystemExit(f"--sequence {text!r}: no such path {path!r}")
    return name, os.path.abspath(path), int(frames) if frames else 10 ** 9


def _frames(path: str, frames: int):
    from depthsync_tasks.inputs import open_input

    vi = open_input(path, resolution=_size(os.environ.get("CAMERAS_EVAL_SIZE")), max_frames=frames)
    return np.asarray(vi.frames), np.asarray(vi.intrinsics, np.float64), np.asarray(vi.gt_poses, np.float64)


def estimate_one(path: str, frames: int, setting: str, out_json: str, workdir: str) -> None:
    """Stage 1 for one sequence and setting (run in a process of its own: its peak memory is its own)."""
    from depthsync_flows import components
    from depthsync_flows.components import ComponentSpec
    from depthsync_tasks.evaluation.camera_accuracy import camera_accuracy

    import resource

    def cpu() -> float:  # the process's CPU seconds, its threads' included: less at the mercy of a shared machine
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return ru.ru_utime + ru.ru_stime

    t_read = time.perf_counter()
    rgb, K, gt = _frames(path, frames)
    read_s = time.perf_counter() - t_read
    name, options, with_k = setting_of(setting)
    cpu0 = cpu()
    t0 = time.perf_counter()
    if name == "input":
        poses, reg, info = gt, np.isfinite(gt).all(axis=(1, 2)), {}
    else:
        est = components.load(ComponentSpec.from_dict({"kind": "cameras", "name": name, "options": options}))
        os.makedirs(workdir, exist_ok=True)
        grow_from = int(setting.split("+grow", 1)[1]) if "+grow" in setting else 0
        if grow_from:  # the prefix first (timed apart), then the grown sequence in a sibling folder
            t_prefix = time.perf_counter()
            est.estimate(rgb[:grow_from], K if with_k else None, workdir=os.path.join(workdir, "prefix"))
            prefix_s = time.perf_counter() - t_prefix
            cpu0, t0 = cpu(), time.perf_counter()
            workdir = os.path.join(workdir, "grown")
        found = est.estimate(rgb, K if with_k else None, workdir=workdir)
        poses, reg, info = np.asarray(found.poses, np.float64), np.asarray(found.registered, bool), dict(found.info)
        K = np.asarray(found.intrinsics, np.float64)
    seconds = time.perf_counter() - t0
    poses = np.where(reg[:, None, None], poses, np.nan)
    txt = out_json[:-len(".json")] + ".poses.txt"
    np.savetxt(txt, poses.reshape(len(poses), 16), fmt="%.9g")
    acc = camera_accuracy(poses, reg, gt)
    res = {"setting": setting, "estimator": name, "options": options, "input_intrinsics": with_k,
           "frames": int(len(rgb)), "size": list(rgb.shape[1:3]), "seconds": seconds,
           "seconds_per_100": 100 * seconds / max(len(rgb), 1),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "accuracy": acc,
           "cpu_s": cpu() - cpu0, "cpu_s_per_100": 100 * (cpu() - cpu0) / max(len(rgb), 1),
           "K": K.tolist(), "poses_txt": txt, "why": info.get("why"), "read_s": read_s,
           "info": {k: v for k, v in info.items() if k in ("seconds", "points", "reprojection_error_px",
                                                           "camera_params", "models", "chunks", "settings",
                                                           "reused", "features", "cpu_seconds")}}
    if name != "input" and grow_from:
        res["prefix"] = {"frames": grow_from, "seconds": prefix_s}
    Path(out_json).write_text(json.dumps(res, indent=1, default=float))


def _run_depth(path: str, frames: int, store: str, args: list[str], log: str) -> dict[str, Any]:
    # a loaded machine starts Prefect's temporary server slowly: its default 20 s wait fails there
    env = {"PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "600", **os.environ,
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1"}
    cmd = [sys.executable, "-m", "depthsync_flows.cli", "run", path, "--store", store, "--max-frames", str(frames),
           "--json", *args]
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=fh, text=True, env=env)
    if p.returncode != 0:
        return {"error": f"exit {p.returncode}: see {log}", "command": " ".join(cmd[3:])}
    d = json.loads(p.stdout)
    d = d[0] if isinstance(d, list) else d
    m = d.get("metrics") or {}
    out = {"abs_rel": m.get("depth.abs_rel"), "delta1": m.get("depth.delta1"),
           "abs_rel_per_window": m.get("depth.per_window.abs_rel"), "seconds": time.perf_counter() - t0,
           "command": "depthsync " + " ".join(cmd[3:])}
    if out["abs_rel"] is not None and out["abs_rel_per_window"] is not None:
        out["drift"] = out["abs_rel"] - out["abs_rel_per_window"]
    out["windows"] = _windows(store, d)
    if d.get("cameras"):
        out["cameras"] = {k: d["cameras"].get(k) for k in ("estimator", "registered", "frames", "why")}
    return out


def _windows(store: str, run: dict[str, Any]) -> list[dict[str, Any]]:
    """Per window: anchored or not, why not, the gates' figures."""
    from depthsync_storage import DepthStore

    internals = run.get("internals") or {}
    v = DepthStore.open(store, mode="r").video(run["video"])
    out = []
    for i in range(len(internals.get("window_keys") or [])):
        rec = v.record(f"windows/{internals['windows_set']}/w{i:03d}") or {}
        a = ((rec.get("info") or {}).get("post") or {}).get("anchor") or {}
        out.append({k: a.get(k) for k in ("anchored", "why", "reprojection_px", "motion", "size", "parallax_ratio",
                                          "frames_without_pose", "triangulated")})
    return out


def gate_study(name: str, seq: dict[str, Any], store: str) -> dict[str, Any]:
    """The relative-motion gate's figures per window, from what the depth runs left in ``store``: for each
    estimator setting with cameras (and the input's poses), :func:`relative_motion_check` of its cameras on the
    ``baseline`` run's windows (the prediction the anchoring starts from) with the run's tracks; and each
    window's AbsRel after its own fit (``evaluation.metrics.fit_window``) for ``baseline`` and for every
    ``known-cameras`` run in the store, labelled by its cameras and whether it ran with the motion gate (its
    records hold ``motion``), so a window's ratio reads beside what anchoring it did."""
    import zarr

    from depthsync_tasks.evaluation.metrics import fit_window, valid_mask
    from depthsync_tasks.geometry.alignment import depth_from_disparity
    from depthsync_tasks.geometry.camera_quality import relative_motion_check
    from depthsync_tasks.geometry.poses import invert_pose
    from depthsync_tasks.inputs import open_input

    vi = open_input(seq["path"], resolution=RESOLUTION, max_frames=seq["frames"])
    gt, K = np.asarray(vi.gt_depth, np.float64), np.asarray(vi.intrinsics, np.float64)
    md = float(gt[gt > 0].max())
    root = zarr.open_group(store, mode="r")
    video = root[next(iter(root.group_keys()))]
    tracks = video["tracks"][next(iter(video["tracks"].group_keys()))]
    sets: dict[str, Any] = {}
    for key in video["windows"].group_keys():
        wins = video["windows"][key]
        first = dict(wins["w000"].attrs)
        cfg = json.loads(first["config_json"])
        if cfg.get("preset") not in ("baseline", "known-cameras"):
            continue
        path = (((first.get("plugins") or {}).get("cameras") or {}).get("options") or {}).get("path", "")
        setting = Path(path).name[len(name) + 1:-len(".poses.txt")] if path else "input"
        label = "baseline" if cfg["preset"] == "baseline" else setting
        recs = [dict(wins[w].attrs) for w in sorted(wins.group_keys())]
        anchors = [((r.get("info") or {}).get("post") or {}).get("anchor") or {} for r in recs]
        if cfg["preset"] != "baseline":
            extra = {k: v for k, v in cfg.get("post", {}).items() if k == "anchor_min_parallax_ratio" and v != 0.15}
            label += "".join(f"+parallax{v:g}" for v in extra.values())
            label += "+pnp" if (cfg.get("geometry") or {}).get("poses") == "pnp" else ""
            label += " (motion gate)" if any("motion" in a for a in anchors) else ("" if setting == "input" else
                                                                                   " (before the motion gate)")
        each = []
        for w, r in zip(sorted(wins.group_keys()), recs):
            s, e = int(r["start"]), int(r["end"])
            p = np.asarray(wins[w]["values"][:], np.float64)
            valid = valid_mask(gt[s:e], p, None, md)
            fitted = fit_window(p, gt[s:e], valid, "disparity", md)
            each.append(None if fitted is None else
                        float((np.abs(fitted[0][valid] - gt[s:e][valid]) / gt[s:e][valid]).mean()))
        sets[label] = {"windows": [[int(r["start"]), int(r["end"])] for r in recs], "abs_rel_each": each,
                       "anchored": [a.get("anchored") for a in anchors]}
        if label == "baseline":
            base = (recs, wins)
    motion: dict[str, Any] = {}
    for setting, cam in [("input", {"poses_txt": None}), *seq["cameras"].items()]:
        txt = cam.get("poses_txt")
        c2w = np.asarray(vi.gt_poses, np.float64) if setting == "input" else (
            np.loadtxt(txt).reshape(-1, 4, 4) if txt and os.path.isfile(txt) else None)
        if c2w is None:
            continue
        rows = []
        for w, r in zip(sorted(base[1].group_keys()), base[0]):
            s, e = int(r["start"]), int(r["end"])
            cams = c2w[s:e]
            posed = np.isfinite(cams).all(axis=(1, 2))
            w2c = invert_pose(np.where(posed[:, None, None], cams, np.eye(4)))
            vis = np.asarray(tracks[w]["visible"][:], bool) & posed[None, :]
            m = relative_motion_check(depth_from_disparity(np.asarray(base[1][w]["values"][:], np.float64)),
                                      tracks[w]["points"][:], vis, K, w2c, posed)
            rows.append({k: (v if not isinstance(v, float) or np.isfinite(v) else None) for k, v in m.items()})
        motion[setting] = rows
    return {"abs_rel_each": sets, "motion": motion}


def gate_table(results: dict[str, Any]) -> str:
    """Per sequence and window: the motion ratio of each setting's cameras, and each run's per-window AbsRel."""
    lines = []
    for name, seq in results.items():
        st = seq.get("gate_study")
        if not st:
            continue
        wins = st["abs_rel_each"]["baseline"]["windows"]
        lines += [f"**{name}**", "", "| run or cameras | " + " | ".join(f"w{i} {a}-{b}" for i, (a, b) in
                                                                       enumerate(wins)) + " |",
                  "|---|" + "---|" * len(wins)]
        for label, row in st["abs_rel_each"].items():
            cells = [("—" if v is None else f"{v:.3f}") + ("" if an is None else (" a" if an else " l"))
                     for v, an in zip(row["abs_rel_each"], row["anchored"])]
            lines.append(f"| AbsRel, {label} | " + " | ".join(cells) + " |")
        for setting, rows in st["motion"].items():
            cells = ["—" if r["ratio"] is None else f"{r['ratio']:.2f} ({r['rotation_deg']:.2f}° / "
                     f"{r['parallax_deg']:.2f}°; steps ×{r.get('size_spread') or float('nan'):.1f})" for r in rows]
            lines.append(f"| motion ratio, `{setting}` | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _f(x: Any, spec: str = ".4f") -> str:
    return "—" if x is None else format(x, spec)


#: the gate that left a window as predicted, from the start of its reason (``why``)
GATE_REASONS = (("registered", "frames have a camera"), ("reprojection", "the tracks reproject"),
                ("motion", "post.anchor_max_motion_error"), ("rotation", "the cameras mostly turn"),
                ("size", "post.anchor_max_size_spread"))


def left_by(wins: list[dict[str, Any]]) -> str:
    """How many windows each gate left as predicted: ``registered / reprojection / motion / rotation / size``, and
    ``+N other`` for windows left for another reason (too few points)."""
    counts = dict.fromkeys([g for g, _ in GATE_REASONS], 0)
    other = 0
    for w in wins:
        if w.get("anchored"):
            continue
        gate = next((g for g, text in GATE_REASONS if text in (w.get("why") or "")), None)
        if gate:
            counts[gate] += 1
        else:
            other += 1
    return " / ".join(str(v) for v in counts.values()) + (f" +{other} other" if other else "")


def table(results: dict[str, Any]) -> str:
    """The report's table (markdown) from ``results.json``: one row per sequence and camera setting."""
    head = ("| sequence | cameras | registered | ATE (cm) / path (m) | RPE per frame (cm) / GT step (cm) | CPU s / 100 "
            "frames | peak memory (MB) | AbsRel | δ1 | drift | windows anchored | left by reg / rep / motion / "
            "rotation / size |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]

    def anchored(d: dict[str, Any]) -> tuple[str, str]:
        wins = d.get("windows") or []
        if not wins:
            return "—", "—"
        return f"{sum(bool(w.get('anchored')) for w in wins)} / {len(wins)}", left_by(wins)

    for name, seq in results.items():
        base = seq["depth"].get("baseline") or {}
        lines.append(f"| {name} | `baseline` | — | — | — | — | — | {_f(base.get('abs_rel'))} | "
                     f"{_f(base.get('delta1'))} | {_f(base.get('drift'))} | — | — |")
        for s, cam in seq["cameras"].items():
            acc = cam.get("accuracy") or {}
            d = seq["depth"].get(s) or {}
            ate = "—" if acc.get("ate") is None else f"{100 * acc['ate']:.2f} / {acc['gt_path']:.2f}"
            rpe = "—" if acc.get("rpe_trans") is None else f"{100 * acc['rpe_trans']:.2f} / {100 * acc['gt_step']:.2f}"
            cpu = cam.get("cpu_s_per_100")
            reg = f"{acc.get('registered', '—')} / {acc.get('frames', '—')}"
            lines.append(f"| {name} | `{s}` | {reg} | {ate} | {rpe} | {_f(cpu, '.1f')} | "
                         f"{_f(cam.get('peak_rss_mb'), '.0f')} | {_f(d.get('abs_rel'))} | {_f(d.get('delta1'))} | "
                         f"{_f(d.get('drift'))} | {' | '.join(anchored(d))} |")
        for k, d in seq["depth"].items():
            if "+" in k or k.startswith("preset:"):
                lines.append(f"| {name} | `{k}` | — | — | — | — | — | {_f(d.get('abs_rel'))} | {_f(d.get('delta1'))} | "
                             f"{_f(d.get('drift'))} | {' | '.join(anchored(d))} |")
    return "\n".join(lines)


def timing_table(results: dict[str, Any]) -> str:
    """Per sequence and estimate (markdown): frames, size, the setting, each stage's wall seconds (the PNG
    writes, extraction, matching, mapping; the process's CPU seconds in brackets where recorded), registered
    frames, ATE / RPE, wall and CPU seconds (threads included) per 100 frames, peak memory, and the load average
    at its start and end (the machine is shared)."""
    head = ("| sequence | frames | size | setting | images s | extract s | match s | map s | total s | registered | "
            "ATE (cm) / path (m) | RPE (cm) / step (cm) | s / 100 frames | CPU s / 100 frames | peak memory (MB) | "
            "load avg |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, seq in results.items():
        for s, cam in seq.get("cameras", {}).items():
            secs = (cam.get("info") or {}).get("seconds")
            if not secs:
                continue
            acc = cam.get("accuracy") or {}
            ate = "—" if acc.get("ate") is None else f"{100 * acc['ate']:.2f} / {acc['gt_path']:.2f}"
            rpe = "—" if acc.get("rpe_trans") is None else f"{100 * acc['rpe_trans']:.2f} / {100 * acc['gt_step']:.2f}"
            size = "x".join(str(v) for v in cam.get("size") or [])
            load = f"{_f(cam.get('load_avg_start'), '.1f')}–{_f(cam.get('load_avg'), '.1f')}"
            cpu = (cam.get("info") or {}).get("cpu_seconds") or {}

            def st(k: str) -> str:  # wall seconds, and CPU seconds where recorded
                return _f(secs.get(k), ".1f") + (f" ({cpu[k]:.0f})" if k in cpu else "")

            lines.append(f"| {name} | {cam.get('frames')} | {size} | `{s}` | {st('images')} | {st('extract')} | "
                         f"{st('match')} | {st('map')} | {cam['seconds']:.1f} | {acc.get('registered', '—')} | "
                         f"{ate} | {rpe} | {cam['seconds_per_100']:.1f} | {_f(cam.get('cpu_s_per_100'), '.1f')} | "
                         f"{_f(cam.get('peak_rss_mb'), '.0f')} | "
                         f"{load} |")
    return "\n".join(lines)


def compare_cameras(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Two estimates of the same frames' c2w poses ``[T,4,4]`` (NaN rows where not registered), on the frames both
    registered: the RMS of ``a``'s camera centres after the similarity that best maps them onto ``b``'s, over
    the RMS spread of ``b``'s, and the median and largest disagreement (degrees) of consecutive frames' relative
    rotations (a grown video's estimate against one from scratch)."""
    both = np.isfinite(a).all(axis=(1, 2)) & np.isfinite(b).all(axis=(1, 2))
    A, B = a[both, :3, 3], b[both, :3, 3]
    A0, B0 = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(B0.T @ A0)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    res = B0 - (S * np.diag(D)).sum() / (A0 ** 2).sum() * A0 @ R.T
    ra, rb = a[both, :3, :3], b[both, :3, :3]
    rel_a = np.einsum("nji,njk->nik", ra[:-1], ra[1:])
    rel_b = np.einsum("nji,njk->nik", rb[:-1], rb[1:])
    cos = (np.einsum("nji,njk->nik", rel_a, rel_b).trace(axis1=1, axis2=2) - 1) / 2
    ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return {"frames": int(both.sum()), "centre_rms_over_spread": float(np.sqrt((res ** 2).sum(1).mean()) /
                                                                         np.sqrt((B0 ** 2).sum(1).mean())),
            "rel_rot_median_deg": float(np.median(ang)), "rel_rot_max_deg": float(ang.max())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="folder of results.json, the poses files and the logs")
    p.add_argument("--sequence", action="append", default=[], help="NAME=PATH[:FRAMES] or NAME=synthetic-walk=SEED:N")
    p.add_argument("--settings", default=",".join(SETTINGS), help=f"of {', '.join(SETTINGS)}")
    p.add_argument("--depth", default="baseline,input,tracks,colmap-global,colmap-incremental",
                   help="the depth runs: baseline, preset:NAME, and the settings whose cameras known-cameras runs "
                        "on ('input': on the input's poses; input+file: the same poses as a file, so the gates of "
                        "estimated cameras apply; SETTING+pnp: its post geometry on PnP cameras instead)")
    p.add_argument("--synthetic-root", default="synthetic", help="where walks are rendered (once)")
    p.add_argument("--work", default=None, help="the estimators' folders and the stores (default OUT/work)")
    p.add_argument("--redo", action="store_true")
    p.add_argument("--size", default=None, metavar="HxW", help="the frames' size handed to the estimators (default "
                   f"{RESOLUTION[0]}x{RESOLUTION[1]}, the processing resolution); the depth runs keep theirs")
    p.add_argument("--compare", nargs=3, metavar=("SEQUENCE", "SETTING", "OTHER"), help="print how two settings' "
                   "cameras of a sequence in OUT/results.json agree (compare_cameras) and stop")
    p.add_argument("--timing", action="store_true", help="print the timing table (stage seconds per estimate) of "
                   "OUT/results.json and stop")
    p.add_argument("--one", nargs=5, metavar=("PATH", "FRAMES", "SETTING", "JSON", "WORKDIR"), help=argparse.SUPPRESS)
    p.add_argument("--table", action="store_true", help="print the table of OUT/results.json and stop")
    p.add_argument("--merge", metavar="JSON", help="add the sequences' entries of another results.json (a run "
                   "with another --out, in parallel) to OUT/results.json and stop")
    p.add_argument("--gate-study", action="store_true", help="add each --sequence's per-window motion ratios and "
                   "AbsRel (from the stores under --work) to OUT/results.json, print their table and stop")
    a = p.parse_args(argv)
    if a.gate_study:
        res_file = Path(a.out) / "results.json"
        results = json.loads(res_file.read_text())
        work = Path(a.work or Path(a.out) / "work")
        for text in a.sequence:
            name = text.partition("=")[0]
            results[name]["gate_study"] = gate_study(name, results[name], str(work / f"{name}.zarr"))
        res_file.write_text(json.dumps(results, indent=1, default=float))
        print(gate_table(results))
        return 0
    if a.merge:
        mine, theirs = Path(a.out) / "results.json", json.loads(Path(a.merge).read_text())
        results = json.loads(mine.read_text()) if mine.is_file() else {}
        for name, seq in theirs.items():
            into = results.setdefault(name, {k: v for k, v in seq.items() if k not in ("cameras", "depth")})
            for part in ("cameras", "depth"):
                into.setdefault(part, {}).update(seq.get(part) or {})
        mine.write_text(json.dumps(results, indent=1, default=float))
        return 0
    if a.table:
        print(table(json.loads((Path(a.out) / "results.json").read_text())))
        return 0
    if a.compare:
        results = json.loads((Path(a.out) / "results.json").read_text())
        seq, x, y = a.compare
        txt = [results[seq]["cameras"][k]["poses_txt"] for k in (x, y)]
        print(json.dumps(compare_cameras(*(np.loadtxt(t).reshape(-1, 4, 4) for t in txt))))
        return 0
    if a.timing:
        print(timing_table(json.loads((Path(a.out) / "results.json").read_text())))
        return 0
    if a.size:
        os.environ["CAMERAS_EVAL_SIZE"] = "%dx%d" % _size(a.size)  # the estimate processes read it
    if a.one:
        estimate_one(a.one[0], int(a.one[1]), a.one[2], a.one[3], a.one[4])
        return 0
    settings = [s for s in a.settings.split(",") if s]
    for s in settings:
        setting_of(s)
    out = Path(a.out)
    work = Path(a.work or out / "work")
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    res_path = out / "results.json"
    results: dict[str, Any] = json.loads(res_path.read_text()) if res_path.is_file() else {}

    def save() -> None:
        tmp = res_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(results, indent=1, default=float))
        os.replace(tmp, res_path)

    for text in a.sequence:
        name, path, frames = _sequence(text, a.synthetic_root)
        seq = results.setdefault(name, {"path": path, "frames": frames, "cameras": {}, "depth": {}})
        for s in settings:
            if s in seq["cameras"] and not a.redo:
                continue
            j = str(work / f"{name}.{s}.json")
            if os.path.isfile(j) and not a.redo:  # an estimate a killed run finished after it was killed
                seq["cameras"][s] = json.loads(Path(j).read_text())
                save()
                continue
            t0, load0 = time.time(), os.getloadavg()[0]
            proc = subprocess.Popen([sys.executable, "-m", "benchmarks.cameras_eval", "--out", a.out, "--one", path,
                                     str(frames), s, j, str(work / f"{name}.{s}.colmap")])
            _, status, ru = os.wait4(proc.pid, 0)
            if status != 0 or not os.path.isfile(j):
                seq["cameras"][s] = {"error": f"exit status {status}"}
            else:
                seq["cameras"][s] = {**json.loads(Path(j).read_text()), "child_peak_rss_mb": ru.ru_maxrss / 1024,
                                     "wall_s": time.time() - t0, "child_cpu_s": ru.ru_utime + ru.ru_stime,
                                     "load_avg": os.getloadavg()[0], "load_avg_start": load0}
            save()
            print(name, s, json.dumps(seq["cameras"][s].get("accuracy")), flush=True)
        for d in [x for x in a.depth.split(",") if x]:
            if d in seq["depth"] and not seq["depth"][d].get("error") and not a.redo:
                continue
            store = str(work / f"{name}.zarr")
            log = str(work / f"{name}.depth.{d}.log")
            setting, _, variant = d.partition("+")
            if d == "baseline" or d.startswith("preset:"):
                args = ["--preset", d.split(":", 1)[-1]]
            elif setting == "input" and variant != "file":
                args = ["--preset", "known-cameras"]
            else:
                cam = seq["cameras"].get(setting) or {}
                if not cam.get("poses_txt"):
                    seq["depth"][d] = {"error": f"no cameras for {setting}"}
                    save()
                    continue
                args = ["--preset", "known-cameras", "--cameras", "file", "--cameras-option",
                        f"path={cam['poses_txt']}", "--cameras-option", "format=poses"]
            if variant == "file":  # input+file: the input's poses handed as an estimator's, so the gates apply
                pass
            elif variant == "pnp":  # the post geometry's cameras by PnP on the anchored depth, not the estimator's
                args += ["--set", "geometry.poses=pnp"]
            elif variant.startswith("parallax"):  # another rotation check: +parallax0.3
                args += ["--set", f"post.anchor_min_parallax_ratio={float(variant[len('parallax'):])}"]
            elif variant.startswith("motion"):  # another relative-motion gate: +motion1e6 is the gate off
                args += ["--set", f"post.anchor_max_motion_error={float(variant[len('motion'):])}"]
            elif variant == "bridge":  # a window left as predicted fitted to the previous one on the overlap
                args += ["--set", "post.anchor_bridge=true"]
            elif variant:
                raise SystemExit(f"--depth {d!r}: the variants are +pnp, +parallaxRATIO, +motionRATIO, +bridge and "
                                 "input+file")
            seq["depth"][d] = _run_depth(path, frames, store, args, log)
            save()
            print(name, d, {k: seq["depth"][d].get(k) for k in ("abs_rel", "delta1", "drift", "error")}, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
