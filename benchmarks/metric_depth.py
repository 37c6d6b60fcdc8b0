"""The errors of ``known-cameras``' depth in its cameras' units (``depthsync_tasks.method.metric_units``)
for finished runs in stores: unaligned, one median scale per video, and the affine fit in disparity,
over the whole video, the anchored windows' frames and the others. The same computation as the
evaluate task's ``metric`` block (``flows.tasks.evaluate.metric_in_units``), for results whose
evaluation was recorded before that block existed.

    depthsync run SEQ --preset known-cameras --max-frames N --store S.zarr
    python -m benchmarks.metric_depth S.zarr [S2.zarr ...] --out benchmarks/results/metric_depth.json
"""
from __future__ import annotations

import argparse
from typing import Any

from benchmarks.common import write_json


def measure(store: str) -> list[dict[str, Any]]:
    """One row per video of ``store`` with a finished known-cameras result that has ground truth."""
    from depthsync_flows.export_request import ExportError, find_stitched
    from depthsync_flows.tasks.evaluate import metric_in_units
    from depthsync_flows.tasks.store import stitch_decoded_path
    from depthsync_storage import DepthStore, layout

    from depthsync_tasks.evaluation.streaming import evaluate_streaming

    rows = []
    st = DepthStore.open(store, mode="r")
    for vid in st.video_ids():
        v = st.video(vid)
        try:
            path = find_stitched(v, preset="known-cameras")
        except ExportError:
            continue
        attrs = v.read_attrs(path)
        gt_path = stitch_decoded_path(v, path, layout.GT_DEPTH)
        if v.node(gt_path) is None:
            continue
        space = attrs.get("space", "disparity")
        pred = f"{path}/{space}"
        T = int(v.shape(pred)[0])
        affine = evaluate_streaming(lambda a, b: v.read(pred, slice(a, b)), lambda a, b: v.read(gt_path, slice(a, b)),
                                    T, pred_space=space)
        frames_ref = {"path": attrs.get("decode")}
        m = metric_in_units(v, path, pred, frames_ref, T, space,
                            float((attrs.get("conversion") or {}).get("min_disparity", 0.01)), affine)
        if m is None:
            continue
        rows.append({"store": store, "video": vid, "frames": T, **m})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.metric_depth", description=__doc__.split("\n\n")[0])
    p.add_argument("stores", nargs="+", help="stores holding finished known-cameras runs of inputs with ground truth")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    rows = [r for s in args.stores for r in measure(s)]
    print("| video | frames | anchored windows | AbsRel unaligned | scale-only (scale) | affine | "
          "unaligned, anchored windows' frames | unaligned, other frames |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        def ab(block: str) -> str:
            b = r.get(block) or {}
            u = (b.get("unaligned") or {}).get("abs_rel")
            return f"{u:.4f} ({b['frames']} frames)" if isinstance(u, float) else "–"

        print(f"| {r['video']} | {r['frames']} | {r['anchored_windows']} of {r['windows']} | "
              f"{r['unaligned']['abs_rel']:.4f} | {r['scale_only']['abs_rel']:.4f} ({r['scale_only']['scale']:.3f}) | "
              f"{r['affine']['abs_rel']:.4f} | {ab('anchored_frames')} | {ab('other_frames')} |")
    if args.out:
        write_json(args.out, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
