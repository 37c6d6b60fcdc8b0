"""``depthsync presets [--json]``: the named method presets."""
from __future__ import annotations

import argparse
from typing import Any

from depthsync_flows.cli.common import print_json


def add_parser(sub: Any) -> None:
    p = sub.add_parser("presets", help="the method presets")
    p.add_argument("--json", action="store_true")
    p.add_argument("--debug", action="store_true")


def command(args: argparse.Namespace) -> int:
    from depthsync_tasks.method.presets import PRESET_DESCRIPTIONS, preset_run_settings, presets

    all_p = presets()
    if args.json:
        print_json({name: {"description": PRESET_DESCRIPTIONS.get(name, ""), "summary": cfg.summary(),
                           "config": cfg.to_dict(), "run_settings": preset_run_settings(name)}
                    for name, cfg in all_p.items()})
        return 0
    width = max(len(n) for n in all_p)
    for name, cfg in all_p.items():
        print(f"{name.ljust(width)}  {PRESET_DESCRIPTIONS.get(name, '')}")
        print(f"{' ' * width}  {cfg.summary()}")
        brought = preset_run_settings(name)
        if brought:
            tr = brought.get("tracker") or {}
            opts = ",".join(f"{k}={v}" for k, v in sorted((tr.get("options") or {}).items()))
            print(f"{' ' * width}  runs with --tracker {tr.get('name')}"
                  + (f" ({opts})" if opts else "")
                  + (f" --track-resolution {brought['track_resolution']}" if "track_resolution" in brought else "")
                  + " unless the command line names them")
    return 0
