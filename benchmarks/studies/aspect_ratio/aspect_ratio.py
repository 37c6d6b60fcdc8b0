"""The processing resolution of inputs that are not 4:3: squeezed into the model's 96x128, or their own
aspect ratio kept (the default since December 24, 2026 for inputs wider than 4:3,
``depthsync_flows.resolution.resolve_resolution``).

The small model was trained on crops of its own 4:3 aspect ratio (jittered by e^+-0.1), so a 16:9 video
squeezed into 96x128 shows it every object a third narrower than it ever saw one. This measures what
that costs. The inputs are real RGB-D sequences cropped about their centre to other aspect ratios
(generic folder format, written once under ``--work``), and two training sequences that are 16:9 as
recorded; 7-Scenes is not used (evaluation only):

* 16:9 crops (360x640 of 480x640): SUN3D fragments 1 and 2 (the validation split), TUM fr1_rpy and TUM
  fr3 cabinet (training sequences); 180x320 of ``realsense_office``'s 240x320 (training);
* as recorded, 16:9: ``dttd_lab_scene002`` and ``replica_office0_keyframes`` (training);
* portrait crops (480x270): SUN3D fragments 1 and 2.

Each runs ``depthsync run --preset baseline --window 90 --overlap 30`` (``--max-frames`` frames) at the
resolutions named, with sampler seeds 0 and 1. Metrics: the run's own (one global alignment at the
processing resolution) and, so that every resolution is scored on the same pixels, the stitched
disparity upsampled bilinearly to the sequence's own size and aligned there the same way.

With ``--above``, instead: the two SUN3D fragments as recorded (4:3) at 96x128 and above the training
resolution (144x192, 192x256), the same runs and metrics.

    python -m benchmarks.studies.aspect_ratio.aspect_ratio \\
        --out benchmarks/studies/aspect_ratio/results/aspect_ratio.json
    python -m benchmarks.studies.aspect_ratio.aspect_ratio --above \\
        --out benchmarks/studies/aspect_ratio/results/aspect_ratio_above.json
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import data_root

WIDE = ["96x128", "default"]  # "default": no --resolution (96x176 for 16:9 since the rule)
TALL = ["96x128", "144x80", "128x80"]


def crop_folder(src: Path, dst: Path, hw: tuple[int, int], max_frames: int) -> None:
    """``src`` (any input the readers open, with depth and intrinsics) cropped about its centre to ``hw``,
    written to ``dst`` in the generic folder format (depth in millimetres)."""
    import cv2

    from depthsync_tasks.inputs import open_input

    if (dst / "meta.json").exists():
        return
    vi = open_input(str(src), max_frames=max_frames)
    fr, gt, K = np.asarray(vi.frames), np.asarray(vi.gt_depth), np.asarray(vi.intrinsics, np.float64)
    _, H, W, _ = fr.shape
    h, w = hw
    y0, x0 = (H - h) // 2, (W - w) // 2
    tmp = dst.with_name(dst.name + ".part")
    (tmp / "rgb").mkdir(parents=True, exist_ok=True)
    (tmp / "depth").mkdir(exist_ok=True)
    for t in range(len(fr)):
        cv2.imwrite(str(tmp / "rgb" / f"{t:06d}.png"), cv2.cvtColor(fr[t, y0:y0 + h, x0:x0 + w], cv2.COLOR_RGB2BGR))
        mm = np.clip(gt[t, y0:y0 + h, x0:x0 + w] * 1000, 0, 65535).astype(np.uint16)
        cv2.imwrite(str(tmp / "depth" / f"{t:06d}.png"), mm)
    (tmp / "intrinsics.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2] - x0} {K[1, 2] - y0}\n")
    (tmp / "meta.json").write_text(json.dumps({"depth_scale": 1000.0, "fps": 30.0}))
    os.replace(tmp, dst)


def native_metrics(store: str, video: str, stitched: str, source: str, max_frames: int) -> dict:
    """The stitched disparity upsampled bilinearly to the source's size, one global alignment there."""
    from depthsync_storage import DepthStore

    from depthsync_tasks.evaluation.metrics import evaluate_depth
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.outputs.upsample import upsample_bilinear

    disp = DepthStore.open(store, mode="r").video(video).read(f"{stitched}/disparity")
    gt = np.asarray(open_input(source, max_frames=max_frames).gt_depth, np.float32)
    m = evaluate_depth(upsample_bilinear(disp, gt.shape[1], gt.shape[2]), gt)
    return {"abs_rel": m["abs_rel"], "delta1": m["delta1"]}


def run(source: str, store: str, resolution: str, seed: int, max_frames: int) -> dict:
    cmd = [str(Path(sys.executable).with_name("depthsync")), "run", source, "--store", store, "--preset", "baseline",
           "--window", "90", "--overlap", "30", "--max-frames", str(max_frames), "--set", f"sampler.seed={seed}",
           "--json", "--quiet"]
    if resolution != "default":
        cmd += ["--resolution", resolution]
    p = subprocess.run(cmd, capture_output=True, text=True, stdin=subprocess.DEVNULL)
    if p.returncode != 0:
        raise SystemExit(f"aspect_ratio: {' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    r = json.loads(p.stdout)
    m = r["metrics"]
    return {"resolution": r["resolution"], "abs_rel": m["depth.abs_rel"], "delta1": m["depth.delta1"],
            "native": native_metrics(store, r["video"], r["stitched"], source, max_frames), "seconds": r["seconds"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", default=None)
    ap.add_argument("--work", default="/tmp/depthsync-aspect", help="where the crops and the store go")
    ap.add_argument("--max-frames", type=int, default=120)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--above", action="store_true", help="4:3 fragments above the training resolution instead")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    data, work = data_root(a.data_root, "aspect_ratio"), Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    sun = data / "train" / "sun3d_mit_76_studyroom"
    if a.above:
        jobs = [(f"sun3d{i} 4:3 (validation)", str(sun / f"fragment-{i}-rgbd-frames"), ["96x128", "144x192", "192x256"])
                for i in (1, 2)]
        return _measure(jobs, str(work / "store.zarr"), a, argv)
    crops = {
        "sun3d1 16:9 (validation)": (sun / "fragment-1-rgbd-frames", (360, 640), WIDE),
        "sun3d2 16:9 (validation)": (sun / "fragment-2-rgbd-frames", (360, 640), WIDE),
        "tum_fr1_rpy 16:9": (data / "tum_fr1_rpy", (360, 640), WIDE),
        "tum_fr3_cabinet 16:9": (data / "train" / "tum_fr3_cabinet_keyframes", (360, 640), WIDE),
        "realsense_office 16:9": (data / "train" / "realsense_office", (180, 320), WIDE),
        "sun3d1 portrait 9:16 (validation)": (sun / "fragment-1-rgbd-frames", (480, 270), TALL),
        "sun3d2 portrait 9:16 (validation)": (sun / "fragment-2-rgbd-frames", (480, 270), TALL),
    }
    jobs = []
    for name, (src, hw, resolutions) in crops.items():
        dst = work / name.split(" (")[0].replace(" ", "_").replace(":", "x")
        crop_folder(src, dst, hw, a.max_frames)
        jobs.append((name, str(dst), resolutions))
    for name in ("dttd_lab_scene002", "replica_office0_keyframes"):
        jobs.append((f"{name} 16:9 as recorded", str(data / "train" / name), WIDE))
    return _measure(jobs, str(work / "store.zarr"), a, argv)


def _measure(jobs: list, store: str, a: argparse.Namespace, argv) -> int:
    rows = []
    for name, source, resolutions in jobs:
        for res in resolutions:
            for seed in a.seeds:
                t0 = time.perf_counter()
                r = run(source, store, res, seed, a.max_frames)
                rows.append({"sequence": name, "request": res, "seed": seed, **r})
                print(f"{name:36s} {res:8s} -> {'x'.join(map(str, r['resolution'])):7s} seed {seed}: AbsRel "
                      f"{r['abs_rel']:.4f} d1 {r['delta1']:.4f} | native AbsRel {r['native']['abs_rel']:.4f} "
                      f"d1 {r['native']['delta1']:.4f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    summary = {}
    for name, _, resolutions in jobs:
        summary[name] = {}
        for res in resolutions:
            sel = [r for r in rows if r["sequence"] == name and r["request"] == res]
            summary[name][res] = {"resolution": sel[0]["resolution"],
                                  "abs_rel": float(np.mean([r["abs_rel"] for r in sel])),
                                  "delta1": float(np.mean([r["delta1"] for r in sel])),
                                  "native_abs_rel": float(np.mean([r["native"]["abs_rel"] for r in sel])),
                                  "native_delta1": float(np.mean([r["native"]["delta1"] for r in sel]))}
    print("\nmean over seeds: sequence | request -> resolution: AbsRel / d1 (processing) | AbsRel / d1 (native)")
    for name, per in summary.items():
        for res, s in per.items():
            print(f"{name:36s} {res:8s} -> {'x'.join(map(str, s['resolution'])):7s} {s['abs_rel']:.4f} / "
                  f"{s['delta1']:.3f} | {s['native_abs_rel']:.4f} / {s['native_delta1']:.3f}")
    if a.out:
        out = {"command": "python -m benchmarks.studies.aspect_ratio.aspect_ratio "
                          + " ".join(sys.argv[1:] if argv is None else argv),
               "max_frames": a.max_frames, "seeds": a.seeds, "rows": rows, "summary": summary}
        Path(a.out).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
