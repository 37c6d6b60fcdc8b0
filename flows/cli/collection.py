"""``depthsync collection INPUTS...``: many videos (files, folders of them, glob patterns), each
isolated from the others' failures, and the summary table."""
from __future__ import annotations

import argparse
import sys
from typing import Any

from depthsync_flows.cli.common import (
    EXIT_FAILED_VIDEOS,
    PROG,
    UsageError,
    add_run_options,
    build_settings,
    check_input,
    memory_refusal,
    print_json,
    stderr_log,
)
from depthsync_storage.redact import redact_text


def add_parser(sub: Any) -> None:
    p = sub.add_parser("collection", help="many videos: files, folders of them, glob patterns")
    p.add_argument("inputs", nargs="+",
                   help="video files, folders of them or of frames (TUM, 7-Scenes, generic), glob patterns")
    p.add_argument("--batch", type=int, default=0, metavar="N",
                   help="N videos per Prefect task run, no flow/task runs per video (for many short clips)")
    add_run_options(p)
    d = sub.add_parser("deploy", help="the collection flow as a Prefect deployment on a process work pool")
    d.add_argument("inputs", nargs="*", help="default inputs of the deployment's runs (a run may name others)")
    d.add_argument("--name", default="default", help="deployment name: depthsync-collection/NAME (default default)")
    d.add_argument("--pool", default="depthsync", help="process work pool, created when absent (default depthsync)")
    d.add_argument("--run", action="store_true", help="also trigger one run and print its id (does not wait)")
    d.add_argument("--batch", type=int, default=0, metavar="N", help="N videos per Prefect task run (see collection)")
    add_run_options(d)


def report_collection(rows: list[dict[str, Any]], as_json: bool) -> int:
    """The rows as JSON or the summary table (whose last line, when videos were answered from
    the store, says how many and what each cost; with ``--json`` that line goes to stderr); the
    exit status."""
    from depthsync_flows.collection import format_summary, resume_line

    if as_json:
        print_json(rows)
        if resume_line(rows):
            stderr_log(resume_line(rows))
    else:
        print(redact_text(format_summary(rows)))
    failed = [r for r in rows if r["status"] != "completed"]
    if failed:
        from depthsync_flows.collection import error_text

        print(f"{PROG}: error: {len(failed)} of {len(rows)} videos failed: " + "; ".join(error_text(r) for r in failed),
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
    if args.batch < 0:
        raise UsageError(f"--batch {args.batch}: expected 0 (a flow run per video) or a positive number")
    refuse = None
    if args.strict:  # every input checked up front (headers, sizes, stated frame counts); the first bad one stops
        for source in sources:
            check_input(source, strict=True, settings=settings)
    else:  # every input with work left still gets the memory bound: one too large for it is a failed row
        window = settings.method().window.size

        def refuse(source: str) -> str | None:
            return memory_refusal(source, settings, window)

    rows = collection.run(sources, settings.to_dict(), runner=args.runner, batch=args.batch, refuse=refuse)
    return report_collection(rows, args.json)


def deploy_command(args: argparse.Namespace) -> int:
    """``depthsync deploy``: register the deployment (and with ``--run`` trigger a run); JSON of
    the deployment and the commands that start a worker and trigger runs."""
    from depthsync_flows import collection, deploy

    settings = build_settings(args, "depthsync.zarr")
    if args.inputs:  # checked here; a run expands them again on its worker
        try:
            collection.expand_inputs(args.inputs)
        except collection.CollectionInputError as exc:
            raise UsageError(str(exc)) from None
    dep_id = deploy.deploy(args.name, args.pool, settings.to_dict(), inputs=args.inputs, runner=args.runner,
                           batch=args.batch)
    out: dict[str, Any] = {
        "deployment": f"{deploy.FLOW_NAME}/{args.name}", "deployment_id": dep_id, "pool": args.pool,
        "worker": f"prefect worker start --pool {args.pool} --type process",
        "trigger": f"prefect deployment run '{deploy.FLOW_NAME}/{args.name}' --param inputs='[\"VIDEOS/\"]'",
    }
    if args.run:
        out["flow_run_id"] = str(deploy.run_deployment(args.name, inputs=args.inputs or None, timeout=0).id)
    print_json(out)
    return 0
