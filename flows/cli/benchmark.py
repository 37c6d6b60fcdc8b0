"""``depthsync benchmark``: presets x video lengths x datasets as one cached flow, and its report
(markdown and PNGs)."""
from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from depthsync_flows.cli.common import (
    UsageError,
    add_run_options,
    build_config,
    build_settings,
    check_component,
    check_input,
    print_json,
    run_defaults,
)
from depthsync_storage.redact import redact_url

#: the benchmark's defaults: the paper's comparison, its Table 1 lengths, 90-frame windows with overlap 30
BENCH_PRESETS = ["baseline", "lite", "scale", "geometry", "paper", "post-both"]
BENCH_LENGTHS = [150, 210, 270, 330, 390, 450]


def add_parser(sub: Any) -> None:
    p = sub.add_parser("benchmark", help="presets x video lengths x datasets, a cached flow and a report")
    add_run_options(p)
    p.add_argument("--dataset", action="append", default=[], metavar="NAME=PATH[:MAX_FRAMES]",
                   help="a sequence with ground truth (default: 7-Scenes RedKitchen up to 600 frames and TUM "
                        "fr1_rpy up to 300, from ../shared/data beside the checkout), or "
                        "synthetic-walk=SEED:FRAMES[:ROOMS]: a walk through connected synthetic rooms rendered "
                        "once into synthetic/ beside the store (rooms default: one per 250 frames)")
    p.add_argument("--presets", default=",".join(BENCH_PRESETS), help="comma-separated presets")
    p.add_argument("--lengths", default=",".join(str(x) for x in BENCH_LENGTHS),
                   help="comma-separated video lengths (window + k*stride; each dataset's full length is added)")
    p.add_argument("--out", default="benchmarks/report", help="report folder (markdown and PNGs)")


def _version(kind: str, name: str, options: dict | None = None) -> str:
    """The component's version with these options (a ``weights`` option changes it), and the
    options themselves when there are any: what the report names as the model that ran."""
    from depthsync_flows import components

    version = components.ComponentSpec(kind, name, dict(options or {})).version()
    extra = ", ".join(f"{k}={v}" for k, v in sorted((options or {}).items()))
    return f"{version} ({extra})" if extra else version


def command(args: argparse.Namespace) -> int:
    from depthsync_flows import benchmark as B

    from depthsync_tasks.method.presets import preset_run_settings
    from depthsync_flows.report import write_report

    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    if not presets:
        raise UsageError(f"--presets {args.presets!r}: expected a comma-separated list of presets")
    try:
        lengths = [int(x) for x in args.lengths.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--lengths {args.lengths!r}: expected comma-separated frame counts") from None
    if args.window is None:
        args.window = "90"
    if args.overlap is None:
        args.overlap = "30"
    configs = {}
    for p in presets:
        args.preset = p
        configs[p] = build_config(args).to_dict()
    args.preset = presets[0]
    settings = build_settings(args, "benchmark.zarr")
    # a preset that brings its own tracker or track resolution (tracked-cameras) runs with them, unless the
    # command line names them
    preset_settings: dict[str, dict[str, Any]] = {}
    for p in presets:
        if not preset_run_settings(p):
            continue
        name, opts, track_resolution = run_defaults(args, p)
        tracker = check_component("tracker", name, opts, "--tracker", build=True)
        own = {k: v for k, v in (("tracker", tracker), ("track_resolution", track_resolution))
               if v != getattr(settings, k)}
        if own:
            preset_settings[p] = own
    # synthetic walkthroughs are rendered once into a folder beside the store
    root = os.path.join(os.path.dirname(settings.store), "synthetic") if "://" not in settings.store else None
    size, overlap = int(args.window), int(args.overlap)
    try:  # every argument is checked before a synthetic walkthrough is rendered (minutes for long ones)
        specs = [B.parse_dataset(d, root, render=False) for d in args.dataset] if args.dataset else B.default_datasets()
        for ds in specs:
            B.prefix_lengths(lengths, min(ds.max_frames, max(lengths + [size])), size, overlap)
        datasets = [B.parse_dataset(d, root) for d in args.dataset] if args.dataset else specs
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for ds in datasets:
        check_input(ds.path, settings=settings)
    results, visuals = B.benchmark_flow([vars(d) for d in datasets], configs, lengths, settings.to_dict(),
                                        preset_settings or None)
    import platform

    import torch

    def named(kind: str, spec: dict) -> str:
        """``name version`` of a component spec."""
        return f"{spec['name']} {_version(kind, spec['name'], spec.get('options'))}"

    results["command"] = "depthsync " + " ".join(sys.argv[1:] if args.argv is None else args.argv)
    results["meta"] = {
        "model": named("model", settings.model),
        "tracker": named("tracker", settings.tracker)
                   + "".join(f"; {p}: {named('tracker', o['tracker'])}" for p, o in preset_settings.items()
                             if "tracker" in o),
        "track resolution": ("processing" if settings.track_resolution is None else str(settings.track_resolution))
                            + "".join(f"; {p}: {o['track_resolution']}" for p, o in preset_settings.items()
                                      if "track_resolution" in o),
        "normals": settings.normals["name"],
        "resolution": ("model default" if settings.resolution is None
                       else "x".join(str(v) for v in settings.resolution))
                      + "".join(f"; {name}: {'x'.join(str(v) for v in ds['resolution'])}"
                                for name, ds in results["datasets"].items() if ds.get("resolution")),
        "window / overlap": f"{size} / {overlap}", "torch threads": torch.get_num_threads(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores", "store": redact_url(settings.store),
    }
    results["findings"] = B.findings_for(results)
    path = write_report(results, args.out, visuals)
    if args.json:
        print_json(results)
    else:
        from depthsync_flows.report import length_table

        for ds in results["datasets"]:
            print(f"## {ds}")
            print(length_table(results, ds))
        for f in results["findings"]:
            print("-", f)
        print(f"report: {path}")
    return 0
