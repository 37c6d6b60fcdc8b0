"""``depthsync plugins [--json] [--check]``: the registered base models, trackers, normal
estimators and camera estimators, each with its status (``ok``, a name clash, or a broken plugin); ``--check`` builds
every component with its default options, checks its protocol and reports (exit 3 if any fails)."""
from __future__ import annotations

import argparse
from typing import Any

from depthsync_flows.cli.common import print_json


def add_parser(sub: Any) -> None:
    p = sub.add_parser("plugins", help="registered base models, trackers, normal and camera estimators")
    p.add_argument("--json", action="store_true")
    p.add_argument("--check", action="store_true", help="build every component with default options and check it")
    p.add_argument("--debug", action="store_true")


def command(args: argparse.Namespace) -> int:
    from depthsync_flows import components

    if args.check:
        rows = components.registry().check_all()
        if args.json:
            print_json(rows)
        else:
            _table(rows, ["kind", "name", "version", "package", "result", "message"])
        return 3 if any(r["result"] in ("failed", "broken", "clash") for r in rows) else 0
    entries = components.registry().rows()
    if args.json:
        print_json(entries)
        return 0
    _table(entries, ["kind", "name", "version", "package", "status", "description"])
    return 0


def _table(entries: list[dict[str, Any]], header: list[str]) -> None:
    table = [header] + [[e[h] for h in header] for e in entries]
    widths = [max(len(str(row[i])) for row in table) for i in range(len(header) - 1)]
    for row in table:
        print(("  ".join(str(c).ljust(w) for c, w in zip(row[:-1], widths)) + "  " + str(row[-1])).rstrip())
