"""Replays ``tracked-cameras``' anchoring chain offline, window by window, on the windows and tracks a
benchmark store already holds, and says where the chain's scale goes wrong (docs/measurements.md, "Holding the chain").

The raw windows are a ``baseline`` run's (``--raw``: its store; the model's prediction before any
anchoring), the tracks a ``tracked-cameras`` run's (``--tracks``: its store, DIS at 4x, already in
processing pixels). Each window is anchored with ``depthsync_tasks.method.anchoring.anchor_window`` as the
preset does, but without the post geometry and without feeding the anchored window back into the next
window's denoising (the raw windows are fixed), so one pass over 1000 frames takes about a minute instead
of twenty. Printed per window: where its unit came from (the overlap's cameras, a link between odometry
segments, a restart), its segments, and the reference units against the ground truth every 8 frames
(``ref * z_gt``: 1.0 everywhere for a chain that holds its scale; it is the frame's disparity in the
video's reference units times the true depth, median over the frame). Then the windows blended linearly
over the overlaps and AbsRel / delta1 after one global alignment, AbsRel per window, and the spread of the
per-frame scale after the global alignment (std of its log).

    python -m benchmarks.studies.chain_replay.chain_replay --raw STORE --tracks STORE --input DIR [--frames N]
        [--set KEY=JSON ...] [--out FILE.json]

Develop on the validation walkthrough 9,100,004 (``synthetic-walk=9100004:1000@384x512``), never on the
held-out 910,001 or 7-Scenes.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import types

import numpy as np
import torch

from benchmarks.common import parse_sets, require_folders


def _window_dirs(store: str, group: str) -> list[str]:
    if os.path.isdir(os.path.join(store, "w000")):  # one run's key folder itself (a store holding several runs)
        return [os.path.join(store, "")]
    found = sorted(glob.glob(os.path.join(store, "*", group, "*", "")))
    if not found:
        raise SystemExit(f"{store}: no {group}/ of a video in this store (expected STORE/VIDEO/{group}/KEY/)")
    return found


def replay(raw_store: str, tracks_store: str, source: str, frames: int | None, overrides: dict, log=print) -> dict:
    import zarr

    from depthsync_tasks.evaluation.metrics import evaluate_depth
    from depthsync_tasks.geometry.alignment import umeyama
    from depthsync_tasks.inputs.readers import open_input
    from depthsync_tasks.method.anchoring import anchor_window
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.protocols import Tracks

    raw_dir = _window_dirs(raw_store, "windows")[0]
    trk_dir = _window_dirs(tracks_store, "tracks")[0]
    cfg = get_preset("tracked-cameras").override(overrides)
    wins, outs, prev, rows = [], [], None, []
    for w in sorted(glob.glob(os.path.join(raw_dir, "w*"))):
        attrs = json.load(open(os.path.join(w, "zarr.json")))["attributes"]
        s, e = int(attrs["start"]), int(attrs["end"])
        if frames is not None and e > frames:
            break
        raw = torch.from_numpy(np.asarray(zarr.open_array(os.path.join(w, "values"), mode="r"), np.float64))
        H, W = raw.shape[1:]
        if not wins:
            vi = open_input(source, resolution=(H, W), max_frames=frames)
            gt = np.asarray(vi.gt_depth, np.float64)
            K = np.asarray(vi.intrinsics, np.float64)
            true_c2w = None if vi.gt_poses is None else np.asarray(vi.gt_poses, np.float64)
        g = zarr.open_group(os.path.join(trk_dir, os.path.basename(w)), mode="r")
        tracks = Tracks(points=torch.from_numpy(np.asarray(g["points"], np.float64)),
                        visible=torch.from_numpy(np.asarray(g["visible"])))
        o = wins[-1][1] - s if wins else 0
        v, info = anchor_window(raw, "disparity", tracks, K, None, cfg.post, prev, refine=None, overlap=o)
        prev = types.SimpleNamespace(values=v, info={"post": {"anchor": info}})
        wins.append((s, e))
        outs.append(v.numpy())
        od = info.get("odometry") or {}
        ref = None
        if info.get("anchored") and info.get("map") is not None:
            m = info["map"]
            a = (v.numpy() - m[1]) / m[0]
            ref = [float(np.median(a[t][gt[s + t] > 0] * gt[s + t][gt[s + t] > 0])) for t in range(0, e - s, 8)]
        cam_scale = None  # the odometry's camera path against the true one (Umeyama), in the chain's units
        rows_c = info.get("cameras") or []
        have = [t for t, c in enumerate(rows_c) if c is not None]
        if true_c2w is not None and len(have) >= 3:
            est = np.array([np.asarray(rows_c[t], np.float64).reshape(4, 4)[:3, 3] for t in have])
            sc, _, _ = umeyama(true_c2w[s + np.array(have), :3, 3], est, with_scale=True)
            cam_scale = float(sc)
        row = {"window": len(wins) - 1, "frames": [s, e], "anchored": bool(info.get("anchored")),
               "unit": info.get("unit"), "unit_from": info.get("unit_from"), "start": od.get("start"),
               "segments": od.get("segments"), "segment_units": [x.get("unit") for x in info.get("segments", [])],
               "why": info.get("why"), "ref_times_true_depth": ref,
               "camera_scale": cam_scale}
        rows.append(row)
        seg = "".join("." if q < 0 else str(q) for q in od.get("segment", []))
        log(f"window {row['window']:2d} {s:5d}-{e:5d} {'anchored' if row['anchored'] else 'as predicted'}; unit from "
            f"{row['unit_from']}, start {row['start']}, segments {seg}")
        log("    ref*z_gt " + (" ".join(f"{x:.2f}" for x in ref) if ref else "-")
            + (f"   ({row['why']})" if row["why"] else "")
            + ("" if cam_scale is None else f"   cameras/truth {cam_scale:.3f}"))
    T = wins[-1][1]
    pred = blend(wins, outs)
    r = evaluate_depth(torch.from_numpy(pred).float(), torch.from_numpy(gt[:T]).float(), windows=wins)
    al = r["scale"] * pred + r["shift"]
    fs = [np.median(al[t][(gt[t] > 0) & (al[t] > 1e-6)] * gt[t][(gt[t] > 0) & (al[t] > 1e-6)]) for t in range(T)]
    spread = float(np.std(np.log(np.maximum(fs, 1e-6))))
    out = {"frames": T, "abs_rel": r["abs_rel"], "delta1": r["delta1"],
           "abs_rel_per_window": r["per_window"]["abs_rel"], "frame_scale_spread": spread,
           "overrides": overrides, "windows": rows}
    log(f"AbsRel {r['abs_rel']:.4f} (per window {r['per_window']['abs_rel']:.4f}), delta1 {r['delta1']:.3f}, "
        f"frame scale spread {spread:.3f}")
    return out


def blend(wins: list[tuple[int, int]], outs: list[np.ndarray]) -> np.ndarray:
    """The windows' values ``[T_k,H,W]`` blended linearly over the overlaps (the stitcher's weights, on values)."""
    from depthsync_tasks.method.windows import blend_weights

    pred = np.zeros((wins[-1][1],) + outs[0].shape[1:])
    for k, ((s, e), v) in enumerate(zip(wins, outs)):
        o = wins[k - 1][1] - s if k > 0 else 0
        if o > 0:
            wts = blend_weights(o).double().numpy()[:, None, None]
            pred[s:s + o] = v[:o] * wts + pred[s:s + o] * (1 - wts)
        pred[s + o:e] = v[o:]
    return pred


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--raw", required=True, help="a baseline run's store (its windows are the raw predictions)")
    p.add_argument("--tracks", required=True, help="a tracked-cameras run's store (its tracks)")
    p.add_argument("--input", required=True, help="the video's folder (ground truth, intrinsics)")
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="override tracked-cameras' config")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    overrides = parse_sets(p, a.set, "post.anchor_edge_frames=0")
    require_folders(p, [(a.raw, "--raw"), (a.tracks, "--tracks"), (a.input, "--input")])
    out = replay(a.raw, a.tracks, a.input, a.frames, overrides)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
