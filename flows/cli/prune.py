"""``depthsync prune STORE [--video ID] [--keep incomplete|latest] [--apply] [--json]``: reclaim a store's
space (``depthsync_flows.prune``). Without ``--apply`` it only lists what it would remove and the bytes."""
from __future__ import annotations

import argparse
import sys
from typing import Any

from depthsync_flows.cli.common import UsageError, print_json, print_table


def add_parser(sub: Any) -> None:
    p = sub.add_parser("prune", help="reclaim a store's space: half-written results, or all but the latest result")
    p.add_argument("store", help="the Zarr store runs wrote (a folder or an fsspec URL)")
    p.add_argument("--video", action="append", default=None, metavar="ID",
                   help="only this video (repeatable; default: every video in the store)")
    p.add_argument("--keep", default="incomplete", choices=["incomplete", "latest"],
                   help="incomplete (default): remove only results without a completion record (leftovers of "
                        "stopped runs); latest: also every finished result but each video's latest stitched "
                        "result and what it is made of")
    p.add_argument("--apply", action="store_true", help="remove them (default: only list what would go)")
    p.add_argument("--json", action="store_true", help="print the plan or what was removed as JSON")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


def _size(n: float) -> str:
    if n < 1024:
        return f"{n:.0f} B"
    for unit in ("KB", "MB"):
        n /= 1024
        if n < 1024:
            return f"{n:.1f} {unit}"
    return f"{n / 1024:.1f} GB"


def command(args: argparse.Namespace) -> int:
    from depthsync_flows.prune import prune
    from depthsync_storage import StoreError

    try:
        out = prune(args.store, args.keep, args.video, args.apply,
                    log=(lambda line: None) if args.json else (lambda line: print(line, file=sys.stderr)))
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        print_json(out)
        return 0
    rows = out["removed" if args.apply else "would_remove"]
    for vid, why in out["skipped"].items():
        print(f"depthsync: note: skipped video {vid!r}: {why}", file=sys.stderr)
    if rows:
        print_table([["video", "path", "why", "size"]] +
                    [[r["video"], r["path"], r["why"], "?" if r["bytes"] is None else _size(r["bytes"])] for r in rows])
    verb = "removed" if args.apply else "would remove"
    print(f"{verb} {len(rows)} nodes, {_size(out['bytes'])}" +
          ("" if args.apply or not rows else "; run again with --apply to remove them"))
    return 0
