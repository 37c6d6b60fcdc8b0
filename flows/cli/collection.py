"""``depthsync collection INPUTS...``: many videos (files, folders of them, glob patterns), each
isolated from the others' failures, and the summary table."""
from __future__ import annotations

import argparse
import sys
from typing import Any

from depthsync_flows.cli.common import EXIT_FAILED_VIDEOS, PROG, UsageError, add_run_options, build_settings, print_json


def add_parser(sub: Any) -> None:
    p = sub.add_parser("collection", help="many videos: files, folders of them, glob patterns")
    p.add_argument("inputs", nargs="+")
    add_run_options(p)


def report_collection(rows: list[dict[str, Any]], as_json: bool) -> int:
    from depthsync_flows.collection import format_summary

    if as_json:
        print_json(rows)
    else:
        print(format_summary(rows))
    failed = [r for r in rows if r["status"] != "completed"]
    if failed:
        from depthsync_flows.collection import _error_text

        print(f"{PROG}: error: {len(failed)} of {len(rows)} videos failed: " + "; ".join(_error_text(r) for r in failed),
              file=sys.stderr)
        return EXIT_FAILED_VIDEOS
    return 0


def command(args: argparse.Namespace) -> int:
    from depthsync_flows import collection

    settings = build_settings(args, "depthsync.zarr")
    try:
        sources = collection.expand_inputs(args.inputs)
    except collection.CollectionInputError as exc:
        raise UsageError(str(exc)) from None
    rows = collection.run(sources, settings.to_dict(), runner=args.runner)
    return report_collection(rows, args.json)
