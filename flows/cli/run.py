"""``depthsync run INPUT``: one video (file or sequence folder) into the store, and the report
of one video's result (also printed by ``depthsync demo``)."""
from __future__ import annotations

import argparse
import os
from typing import Any

from depthsync_flows.cli.collection import report_collection
from depthsync_flows.cli.common import UsageError, add_run_options, build_settings, check_input, print_json, stderr_log
from depthsync_storage.redact import redact_text


def add_parser(sub: Any) -> None:
    p = sub.add_parser("run", help="one video or sequence folder")
    p.add_argument("input", help="a video file (mp4, mov, avi, mkv) or a folder: TUM RGB-D, 7-Scenes, the generic "
                                 "rgb/ depth/ layout or plain images")
    add_run_options(p)
    f = p.add_argument_group("a folder or video file still being written (docs/usage.md#inputs-that-grow)")
    f.add_argument("--follow", action="store_true",
                   help="process each window as soon as its frames are in the folder (or fragmented mp4, mkv or "
                        "webm file), until it stops growing")
    f.add_argument("--follow-idle", type=float, default=10.0, metavar="S",
                   help="with --follow: end after S seconds without a new frame (default 10)")
    f.add_argument("--follow-marker", default=None, metavar="FILE",
                   help="with --follow: end once FILE exists (a path inside the folder unless absolute)")
    f.add_argument("--copy-to", default=None, metavar="FILE",
                   help="with --follow on a named pipe: copy it into FILE (.mkv, .webm or a fragmented .mp4, as the "
                        "pipe carries) and follow the copy; ends when the pipe's writer closes it")
    e = p.add_argument_group("exports after the run (as `depthsync export`)")
    e.add_argument("--export", action="append", default=[], metavar="F",
                   help="write the result as F: mp4, npz, png16, exr, ply or cameras (repeatable)")
    e.add_argument("--export-dir", default=None, metavar="DIR",
                   help="folder for the exports (default <store without .zarr>-exports next to the store)")
    e.add_argument("--output-resolution", default=None, metavar="native|processing|HxW",
                   help="resolution of the exports (default native: the input's, by joint bilateral upsampling); "
                        "without --export, the upsampled depth is only computed into the store")
    e.add_argument("--align-to-gt", action="store_true",
                   help="evaluation only: exports hold metric depth aligned to the input's ground truth")
    e.add_argument("--anchors", default=None, metavar="FILE|gt|poses",
                   help="exports hold metric depth fitted to sparse anchors: 'frame x y depth_m' lines, gt for "
                        "the input's depth/, or poses for known-cameras' depth in its cameras' units (no fit)")


def default_export_dir(store: str) -> str:
    """``<store without .zarr>-exports`` beside a local store (``./<name>-exports`` for a URL)."""
    base = store.rstrip("/")
    if "://" in base:
        base = base.rsplit("/", 1)[-1] or "store"
    if base.endswith(".zarr"):
        base = base[: -len(".zarr")]
    return f"{base}-exports"


def plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def values_line(store: str, video: str, stitched: str) -> str:
    """What the stored depth is: relative (1/disparity units) or metric, read from its attributes."""
    from depthsync_storage import DepthStore

    try:
        v = DepthStore.open(store, mode="r").video(video)
        attrs = v.read_attrs(stitched)
    except Exception:  # the line is a label; a store that cannot say gets the generic one
        attrs = {}
    space, inv = attrs.get("space"), attrs.get("invariance")
    if inv == "metric":
        return f"stored depth is metric (metres; model output space {space})"
    if space == "disparity":
        return ("stored depth is relative (1/disparity units: depth up to an unknown scale, from affine-invariant "
                "disparity; not metres)")
    return f"stored depth is relative ({inv or 'unknown'}-invariant model depth units, not metres)"


def video_report(result: dict[str, Any]) -> str:
    lines = [
        f"video {result['video']}: {result['frames']} frames at {result['resolution'][0]}x{result['resolution'][1]}, "
        f"{plural(result['windows'], 'window')}, {result['seconds']:.1f}s; "
        + values_line(result["store"], result["video"], result["stitched"]),
        f"  tasks: {len(result['computed'])} computed, {len(result['cached'])} cached"
        + (" (recomputed nothing)" if not result["computed"] else ""),
        f"  stitched depth: {result['store']} :: {result['video']}/{result['stitched']}",
    ]
    if result.get("windows_reused"):  # a grown input: which windows of before were kept (tasks.incremental)
        from depthsync_flows.tasks.incremental import summary_line

        lines.insert(2, "  " + summary_line(result["windows_reused"]))
    if result.get("cameras"):
        from depthsync_flows.tasks.cameras import cameras_summary

        lines.append("  " + cameras_summary(result["cameras"]))
    m = result.get("metrics") or {}
    if m:
        lines.append("  " + metrics_line(m))
    line = units_line(result["store"], result["video"], result["stitched"], m)
    if line:
        lines.append("  " + line)
    for r in result.get("exports") or []:
        h, w = r["resolution"]
        lines.append(f"  exports: {r['values']} depth at {h}x{w} ({r['meaning']}):")
        lines.extend(f"    {fmt}: {path}" for fmt, path in r["files"].items())
    up = result.get("upsampled")
    if up:
        lines.append(f"  upsampled depth: {result['store']} :: {result['video']}/{up['path']} at "
                     f"{up['resolution'][0]}x{up['resolution'][1]} "
                     "(relative disparity; `depthsync export` writes files)")
    return "\n".join(lines)


def units_line(store: str, video: str, stitched: str, m: dict[str, Any]) -> str | None:
    """A ``known-cameras`` result's line about its depth in the cameras' units (``metric_units``): the
    units, its errors unaligned and scale-only beside the affine fit's when there is ground truth, and
    how to export it; None for a result not anchored to cameras."""
    from depthsync_flows.metric_units import pose_metric
    from depthsync_storage import DepthStore

    try:
        pm = pose_metric(DepthStore.open(store, mode="r").video(video), stitched)
    except Exception:  # the line is a note; a store that cannot say gets none
        return None
    if pm is None:
        return None
    what = "metric depth" if pm["metric"] else "depth in the cameras' units"
    line = f"{what}: {pm['said']}, {pm['anchored_windows']} of {pm['windows']} windows anchored"
    if isinstance(m.get("metric.unaligned.abs_rel"), float):
        line += (f"; AbsRel {m['metric.unaligned.abs_rel']:.4f} unaligned, "
                 f"{m['metric.scale_only.abs_rel']:.4f} scale-only (affine {m.get('depth.abs_rel', float('nan')):.4f})")
        if isinstance(m.get("metric.anchored_frames.unaligned.abs_rel"), float) and pm["left_as_predicted"]:
            line += (f"; {m['metric.anchored_frames.unaligned.abs_rel']:.4f} unaligned over the "
                     f"{int(m['metric.anchored_frames.frames'])} frames of anchored windows")
    return line + "; export it with --anchors poses"


def metrics_line(m: dict[str, Any]) -> str:
    names = [("depth.abs_rel", "AbsRel"), ("depth.delta1", "d1"), ("depth.per_window.abs_rel", "AbsRel(per-window)"),
             ("depth.per_window.delta1", "d1(per-window)"), ("video.mfc.mfc", "MFC"), ("video.ate.ate", "ATE"),
             ("video.rpe.rpe_trans", "RPE-t"), ("video.rpe.rpe_rot_deg", "RPE-r(deg)")]
    return "metrics: " + ", ".join(f"{label} {m[k]:.4f}" for k, label in names if isinstance(m.get(k), float))


def check_export_request(args: argparse.Namespace, store: str) -> dict[str, Any] | None:
    """The run's export options checked before anything runs (one line, exit 2, when wrong);
    None when the run exports nothing."""
    from depthsync_flows import export_request as R

    wants = bool(args.export) or args.output_resolution is not None
    if not wants:
        extra = [f for f, on in (("--align-to-gt", args.align_to_gt), ("--anchors", args.anchors is not None),
                                 ("--export-dir", args.export_dir is not None)) if on]
        if extra:
            raise UsageError(f"{', '.join(extra)}: only with --export F")
        return None
    if args.runner != "local":
        raise UsageError("--export and --output-resolution: only with --runner local (use `depthsync export` after "
                         "a collection)")
    try:
        bad = [f for f in args.export if f not in R.FORMATS]
        if bad:
            raise R.ExportError(f"--export {', '.join(repr(b) for b in bad)}: expected one of {', '.join(R.FORMATS)}")
        res = R.parse_output_resolution(args.output_resolution)
        if args.anchors not in (None, "gt", "poses"):
            if not os.path.isfile(args.anchors):
                raise R.ExportError(f"--anchors {args.anchors!r}: no such file; expected lines "
                                    "'frame x y depth_m' or gt")
            R.read_anchors(args.anchors)
        out = os.path.abspath(args.export_dir or default_export_dir(store))
        if args.export:
            R.check_out(out)
    except R.ExportError as exc:
        raise UsageError(str(exc)) from None
    return {"formats": list(args.export), "out": out, "resolution": res}


def run_exports(result: dict[str, Any], request: dict[str, Any], args: argparse.Namespace) -> None:
    """The run's exports (``depthsync_flows.export``), or, without --export, the upsampled depth
    computed into the store; recorded in ``result``."""
    from depthsync_flows import export as E
    from depthsync_flows.export_request import ExportError

    try:
        if request["formats"]:
            stderr_log(f"export: {', '.join(request['formats'])} -> {request['out']}")
            result["exports"] = E.export(result["store"], request["formats"], request["out"], result["video"],
                                         stitched=result["stitched"], output_resolution=request["resolution"],
                                         align_to_gt=args.align_to_gt, anchors=args.anchors)
        else:
            result["upsampled"] = E.upsample_to(result["store"], result["video"], result["stitched"],
                                                request["resolution"])
    except ExportError as exc:
        raise UsageError(f"{exc} (the run's results are in the store; `depthsync export` retries the export)") from None


def command(args: argparse.Namespace) -> int:
    from depthsync_flows import progress

    with progress.heartbeat():
        progress.set_phase("checking the input and loading the model")
        settings = build_settings(args, "depthsync.zarr")
        if args.follow:  # a folder that may hold no frame yet
            from depthsync_flows.follow import check_folder

            if not args.follow_idle > 0:
                raise UsageError(f"--follow-idle {args.follow_idle!r}: expected a number of seconds > 0")
            if args.copy_to is not None:  # a named pipe, copied into a file that is followed
                from depthsync_flows.follow import check_pipe_copy, partial_name

                if args.follow_marker is not None:
                    raise UsageError("--follow-marker with --copy-to: a pipe's copy ends when the pipe's writer "
                                     "closes it; expected one of them")
                if not os.path.exists(partial_name(os.path.abspath(args.copy_to))):  # else: a stopped run's copy
                    check_pipe_copy(os.path.abspath(args.input), os.path.abspath(args.copy_to))
            else:
                check_folder(os.path.abspath(args.input))
        elif args.copy_to is not None:
            raise UsageError(f"--copy-to {args.copy_to}: expected with --follow PIPE (it copies a named pipe that is "
                             "followed)")
        else:
            check_input(args.input, strict=args.strict, settings=settings)
        request = check_export_request(args, settings.store)
        if args.anchors == "poses" and not settings.method().post.anchor:
            raise UsageError(f"--anchors poses: preset {settings.method().preset!r} does not anchor its depth to "
                             "cameras; expected --preset known-cameras (or --set post.anchor=true)")
        source = os.path.abspath(args.input)
        if args.runner != "local":
            from depthsync_flows import collection

            rows = collection.run([source], settings.to_dict(), runner=args.runner)
            return report_collection(rows, args.json)
        from depthsync_flows.video import input_name

        if args.follow:  # no Prefect: each run's tasks are called in this process (tasks.fn)
            from depthsync_flows.follow import run_following
            from depthsync_flows.follow_export import live_for

            live = live_for(request, args.align_to_gt, args.anchors)  # files appended as frames are final
            result = run_following(source, settings.to_dict(), args.follow_idle, args.follow_marker, live,
                                   copy_to=args.copy_to)
        else:
            progress.set_phase("starting Prefect (a temporary local server unless PREFECT_API_URL is set)")
            result = run_one(source, settings.to_dict(), input_name(source), args.always_flow)
        failed: BaseException | None = None
        if request is not None:
            progress.set_phase("exports")
            try:
                run_exports(result, request, args)
                if args.follow and live is not None:  # the finished exports are there: the live files go
                    live.remove(result["video"])
            except Exception as exc:  # the run worked: its summary is printed before the export's error
                failed = exc
    if args.json:
        print_json(result)
    else:
        print(redact_text(video_report(result)))
    if failed is not None:
        raise failed
    return 0


def run_one(source: str, settings: dict[str, Any], name: str, always_flow: bool = False) -> dict[str, Any]:
    """The video flow, or, when the store already holds every result of it, the answer read
    from the store (each task's "cached: <task> <key>" logged) without starting Prefect."""
    from depthsync_flows.video import answer_from_store

    if not always_flow:
        found = answer_from_store(source, settings)
        if found is not None:
            result, lines = found
            for line in lines:
                stderr_log(line)
            stderr_log(f"video {result['video']}: every result is in the store ({len(lines)} tasks cached, "
                       "recomputed nothing); no flow started (--always-flow starts one)")
            return result
    from depthsync_flows.video import video_flow  # the flow (and Prefect) only for a video with work left

    return video_flow(source, settings, name=name)
