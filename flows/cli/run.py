"""``depthsync run INPUT``: one video (file or sequence folder) into the store, and the report
of one video's result (also printed by ``depthsync demo``)."""
from __future__ import annotations

import argparse
import os
from typing import Any

from depthsync_flows.cli.collection import report_collection
from depthsync_flows.cli.common import add_run_options, build_settings, check_input, print_json, stderr_log


def add_parser(sub: Any) -> None:
    p = sub.add_parser("run", help="one video or sequence folder")
    p.add_argument("input")
    add_run_options(p)


def video_report(result: dict[str, Any]) -> str:
    lines = [
        f"video {result['video']}: {result['frames']} frames at {result['resolution'][0]}x{result['resolution'][1]}, "
        f"{result['windows']} windows, {result['seconds']:.1f}s",
        f"  tasks: {len(result['computed'])} computed, {len(result['cached'])} cached"
        + (" (recomputed nothing)" if not result["computed"] else ""),
        f"  stitched depth: {result['store']} :: {result['video']}/{result['stitched']}",
    ]
    m = result.get("metrics") or {}
    if m:
        lines.append("  " + metrics_line(m))
    return "\n".join(lines)


def metrics_line(m: dict[str, Any]) -> str:
    names = [("depth.abs_rel", "AbsRel"), ("depth.delta1", "d1"), ("depth.per_window.abs_rel", "AbsRel(per-window)"),
             ("depth.per_window.delta1", "d1(per-window)"), ("video.mfc.mfc", "MFC"), ("video.ate.ate", "ATE"),
             ("video.rpe.rpe_trans", "RPE-t"), ("video.rpe.rpe_rot_deg", "RPE-r(deg)")]
    return "metrics: " + ", ".join(f"{label} {m[k]:.4f}" for k, label in names if isinstance(m.get(k), float))


def command(args: argparse.Namespace) -> int:
    settings = build_settings(args, "depthsync.zarr")
    check_input(args.input, strict=args.strict)
    source = os.path.abspath(args.input)
    if args.runner != "local":
        from depthsync_flows import collection

        rows = collection.run([source], settings.to_dict(), runner=args.runner)
        return report_collection(rows, args.json)
    from depthsync_flows.video import input_name

    result = run_one(source, settings.to_dict(), input_name(source), args.always_flow)
    if args.json:
        print_json(result)
    else:
        print(video_report(result))
    return 0


def run_one(source: str, settings: dict[str, Any], name: str, always_flow: bool = False) -> dict[str, Any]:
    """The video flow, or, when the store already holds every result of it, the answer read
    from the store (each task's "cached: <task> <key>" logged) without starting Prefect."""
    from depthsync_flows.video import answer_from_store, video_flow

    if not always_flow:
        found = answer_from_store(source, settings)
        if found is not None:
            result, lines = found
            for line in lines:
                stderr_log(line)
            stderr_log(f"video {result['video']}: every result is in the store ({len(lines)} tasks cached, "
                       "recomputed nothing); no flow started (--always-flow starts one)")
            return result
    return video_flow(source, settings, name=name)
