"""``depthsync plugins [--json]``: the registered base models, trackers and normal estimators."""
from __future__ import annotations

import argparse
from typing import Any

from depthsync_flows.cli.common import print_json


def add_parser(sub: Any) -> None:
    p = sub.add_parser("plugins", help="registered base models, trackers and normal estimators")
    p.add_argument("--json", action="store_true")
    p.add_argument("--debug", action="store_true")


def command(args: argparse.Namespace) -> int:
    from depthsync_flows import components

    entries = [e.as_dict() for e in components.registry().all()]
    if args.json:
        print_json(entries)
        return 0
    header = ["kind", "name", "version", "package", "description"]
    table = [header] + [[e[h] for h in header] for e in entries]
    widths = [max(len(str(row[i])) for row in table) for i in range(len(header) - 1)]
    for row in table:
        print(("  ".join(str(c).ljust(w) for c, w in zip(row[:-1], widths)) + "  " + str(row[-1])).rstrip())
    return 0
