"""``depthsync export STORE [--video NAME] --format F [--format F ...] --out DIR``: the stitched
result as files (mp4, npz, png16, exr, ply, cameras; ``depthsync_flows.export``)."""
from __future__ import annotations

import argparse
from typing import Any

from depthsync_flows.cli.common import UsageError, note, print_json


def add_parser(sub: Any) -> None:
    p = sub.add_parser("export", help="the stitched depth as files: mp4, npz, png16, exr, ply, cameras")
    p.add_argument("store", help="the Zarr store a run wrote (a folder or an fsspec URL)")
    p.add_argument("--video", default=None, help="the video's name in the store (default: every video)")
    p.add_argument("--format", action="append", default=[], metavar="F", required=True,
                   help="mp4, npz, png16, exr, ply or cameras (repeatable)")
    p.add_argument("--out", required=True, help="folder for the files (created when absent)")
    p.add_argument("--stitched", default=None, help="the stitched result's key (default: the latest finished one)")
    p.add_argument("--preset", default=None, metavar="P",
                   help="the latest finished result of preset P (as depthsync presets names them)")
    p.add_argument("--output-resolution", default="native",
                   help="native (the input's, joint bilateral upsampling; default), processing, or HxW")
    p.add_argument("--align-to-gt", action="store_true",
                   help="evaluation only: metric depth aligned to the input's ground truth")
    p.add_argument("--anchors", default=None, metavar="FILE|gt|poses",
                   help="metric depth from sparse anchors: a file of 'frame x y depth_m' lines, gt for the "
                        "input's depth/, or poses for a known-cameras result's depth in its cameras' units "
                        "(metric when they are in metres; no fit)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


def command(args: argparse.Namespace) -> int:
    from depthsync_flows.export import export
    from depthsync_flows.export_request import ExportError, parse_output_resolution

    try:
        res = parse_output_resolution(args.output_resolution)
        records = export(args.store, args.format, args.out, args.video, stitched=args.stitched,
                         output_resolution=res, align_to_gt=args.align_to_gt, anchors=args.anchors,
                         preset=args.preset)
    except ExportError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print_json(records)
        return 0
    for r in records:
        if "skipped" in r:
            note(f"video {r['video']} not exported: {r['skipped']}")
            continue
        print(f"video {r['video']}: {r['values']} depth at {r['resolution'][0]}x{r['resolution'][1]} ({r['meaning']})")
        for fmt, path in r["files"].items():
            print(f"  {fmt}: {path}")
    return 0
