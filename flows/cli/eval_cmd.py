"""``depthsync eval STORE [--video ID] [--json]``: the metrics held in a store, as a table."""
from __future__ import annotations

import argparse
from typing import Any

from depthsync_flows.cli.common import UsageError, add_store_reader, print_json, print_table


def add_parser(sub: Any) -> None:
    add_store_reader(sub, "eval", "the metrics held in a store")


LEGEND = ("AbsRel: mean |d - gt| / gt; d1: share of pixels with max(d/gt, gt/d) < 1.25; both after one scale and "
          "shift fitted over the whole video in disparity, /w: fitted per window instead; MFC: multi-frame "
          "consistency, mean |d_j - d_(i->j)| / d_j of each frame's aligned depth warped into the next frames with the "
          "ground-truth poses (lower is better); ATE: absolute trajectory error of the poses estimated from the depth, "
          "RPE-t / RPE-r: relative pose error, translation and rotation (degrees); cam-reg, cam-ATE, cam-RPE-t: the "
          "frames an estimator (--cameras) registered and its cameras' ATE and per-frame RPE against the ground "
          "truth, in metres after a similarity fit; windows: windows of the run")


def command(args: argparse.Namespace) -> int:
    from depthsync_storage import DepthStore, StoreError

    try:
        store = DepthStore.open(args.store, mode="r")
        ids = [args.video] if args.video else store.video_ids()
        rows = []
        sizes = {}
        for vid in ids:
            v = store.video(vid)
            for key in v.children("metrics"):
                rec = v.record(f"metrics/{key}")
                if rec is None:
                    continue
                stitched = str(rec.get("stitched") or "")
                if v.node(f"{stitched}/depth") is not None:  # the resolution the metrics were computed at
                    sizes[(vid, key)] = "x".join(str(n) for n in v.shape(f"{stitched}/depth")[1:3])
                rows.append({"video": vid, "key": key, "preset": rec.get("preset"), "model": rec.get("model"),
                             "tracker": rec.get("tracker"), "frames": rec.get("frames"),
                             "windows": len(rec.get("windows") or []), "completed_at": rec.get("completed_at"),
                             "metrics": rec.get("summary") or {}})
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print_json(rows)
        return 0
    if not rows:
        print(f"no metrics in {args.store}" + (f" for video {args.video!r}" if args.video else ""))
        return 0
    cols = [("depth.abs_rel", "AbsRel"), ("depth.delta1", "d1"), ("depth.per_window.abs_rel", "AbsRel/w"),
            ("depth.per_window.delta1", "d1/w"), ("video.mfc.mfc", "MFC"), ("video.ate.ate", "ATE"),
            ("video.rpe.rpe_trans", "RPE-t"), ("video.rpe.rpe_rot_deg", "RPE-r"),
            ("cameras.registered", "cam-reg"), ("cameras.ate", "cam-ATE"), ("cameras.rpe_trans", "cam-RPE-t")]
    header = ["video", "preset", "model", "tracker", "frames", "windows"] + [c[1] for c in cols]
    table = [header]
    for r in rows:
        m = r["metrics"]
        table.append([str(r["video"]), str(r["preset"]), str(r["model"]), str(r["tracker"]), str(r["frames"]),
                      str(r["windows"])] + [(f"{m[k]:.0f}" if k == "cameras.registered" else f"{m[k]:.4f}")
                                            if isinstance(m.get(k), float) else "" for k, _ in cols])
    print_table(table)
    at = sorted({sizes[(r["video"], r["key"])] for r in rows if (r["video"], r["key"]) in sizes})
    print(f"{LEGEND}. Computed at the processing resolution: {', '.join(at) or 'unknown'} (HxW).")
    return 0
