"""The ``depthsync`` command line.

    depthsync run INPUT [options]              one video (file or sequence folder) into the store
    depthsync collection INPUTS... [options]   many videos (files, folders, globs), a summary table
    depthsync demo [options]                   synthetic video -> depth video + metrics
    depthsync eval STORE [--video ID] [--json] the stored metrics as a table
    depthsync benchmark [options]              presets x lengths x datasets, cached, with a report
    depthsync plugins [--json]                 registered models, trackers, normal estimators
    depthsync presets [--json]                 the named method presets
    depthsync train ...                        training (``depthsync_flows.train``)
    depthsync train-normals ...                normal estimator training (``depthsync_flows.train_normals``)

Bad input (a missing or unreadable input, an unknown plugin or preset, a bad option value) is
checked before any flow starts and ends in one line ``depthsync: error: ...`` and exit status 2;
an unexpected error prints one line and "run with --debug for the traceback" (exit status 1).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from typing import Any

PROG = "depthsync"
EXIT_INPUT = 2
EXIT_INTERNAL = 1
EXIT_FAILED_VIDEOS = 3

#: the demo's defaults; they differ from the paper preset's 90-frame windows so that the demo's
#: short synthetic video spans several windows on a CPU in well under 3 minutes
#: the benchmark's defaults: the paper's comparison, its Table 1 lengths, 90-frame windows with overlap 30
BENCH_PRESETS = ["baseline", "lite", "scale", "geometry", "paper", "post-both"]
BENCH_LENGTHS = [150, 210, 270, 330, 390, 450]
DEMO_DEFAULTS = {"frames": 64, "resolution": "96x128", "window": 16, "overlap": 4, "seed": 3}


class UsageError(Exception):
    """Bad input from the user; the message names it and what was expected."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UsageError(message)


# ---------------------------------------------------------------------- argument parsing
def _common(p: argparse.ArgumentParser, demo: bool = False) -> None:
    from depthsync_plugins.builtin import DEFAULT_MODEL

    p.add_argument("--store", default=None, help="Zarr store: a folder or an fsspec URL (default depthsync.zarr)")
    p.add_argument("--preset", default=None, help="method preset (default paper; see `depthsync presets`)")
    p.add_argument("--model", default=DEFAULT_MODEL, help=f"base model (default {DEFAULT_MODEL})")
    p.add_argument("--model-option", action="append", default=[], metavar="K=V", help="option of the base model")
    p.add_argument("--tracker", default="lk", help="point tracker (default lk)")
    p.add_argument("--tracker-option", action="append", default=[], metavar="K=V")
    p.add_argument("--normals", default="none", help="normal estimator (default none: normal loss off)")
    p.add_argument("--normals-option", action="append", default=[], metavar="K=V")
    p.add_argument("--window", type=str, default=None, help="window size in frames (config window.size)")
    p.add_argument("--overlap", type=str, default=None, help="window overlap in frames (config window.overlap)")
    p.add_argument("--resolution", default=None, help="processing resolution HxW or a width W (default: the model's)")
    p.add_argument("--stride", type=str, default=None, help="use every n-th frame (default 1)")
    p.add_argument("--max-frames", type=str, default=None, help="use at most this many frames")
    p.add_argument("--config", default=None, metavar="FILE", help="configuration overrides, JSON or TOML")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one configuration value")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--runner", default="local", help="local (default), dask (local cluster) or dask://HOST:PORT")
    p.add_argument("--always-flow", action="store_true",
                   help="start the Prefect flow even when the store already holds every result of the run "
                        "(by default such a run is answered from the store, without starting Prefect)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Scale- and geometry-consistent video depth (DepthSync) as resumable flows")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    p = sub.add_parser("run", help="one video or sequence folder")
    p.add_argument("input")
    _common(p)
    p = sub.add_parser("collection", help="many videos: files, folders of them, glob patterns")
    p.add_argument("inputs", nargs="+")
    _common(p)
    p = sub.add_parser("demo", help="render a synthetic video, run it, write a depth video and print metrics")
    _common(p, demo=True)
    p.add_argument("--out", default="depthsync-demo", help="folder for the rendered input and the depth video")
    p.add_argument("--frames", type=str, default=str(DEMO_DEFAULTS["frames"]), help="frames of the synthetic video")
    p.add_argument("--seed", type=str, default=str(DEMO_DEFAULTS["seed"]), help="synthetic scene seed")
    p = sub.add_parser("benchmark", help="presets x video lengths x datasets, a cached flow and a report")
    _common(p)
    p.add_argument("--dataset", action="append", default=[], metavar="NAME=PATH[:MAX_FRAMES]",
                   help="a sequence with ground truth (default: 7-Scenes RedKitchen up to 600 frames and TUM "
                        "fr1_rpy up to 300, from ../shared/data beside the checkout)")
    p.add_argument("--presets", default=",".join(BENCH_PRESETS), help="comma-separated presets")
    p.add_argument("--lengths", default=",".join(str(x) for x in BENCH_LENGTHS),
                   help="comma-separated video lengths (window + k*stride; each dataset's full length is added)")
    p.add_argument("--out", default="benchmarks/report", help="report folder (markdown and PNGs)")
    p = sub.add_parser("eval", help="the metrics held in a store")
    p.add_argument("store")
    p.add_argument("--video", default=None)
    p.add_argument("--json", action="store_true")
    p.add_argument("--debug", action="store_true")
    p = sub.add_parser("plugins", help="registered base models, trackers and normal estimators")
    p.add_argument("--json", action="store_true")
    p.add_argument("--debug", action="store_true")
    p = sub.add_parser("presets", help="the method presets")
    p.add_argument("--json", action="store_true")
    p.add_argument("--debug", action="store_true")
    p = sub.add_parser("train", help="train a base model (depthsync_flows.train)", add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER)
    p = sub.add_parser("train-normals", help="train the small normal estimator (depthsync_flows.train_normals)", add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER)
    return parser


def parse_value(text: str) -> Any:
    """``--model-option``/``--set`` values: JSON when they parse as JSON, else the string."""
    try:
        return json.loads(text)
    except (json.JSONDecodeError, ValueError):
        return text


def parse_pairs(items: list[str], flag: str) -> dict[str, Any]:
    out = {}
    for item in items:
        if "=" not in item or not item.split("=", 1)[0].strip():
            raise UsageError(f"{flag} {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        out[k.strip()] = parse_value(v.strip())
    return out


def parse_int(text: str | None, flag: str, minimum: int = 1) -> int | None:
    if text is None:
        return None
    try:
        value = int(text)
    except ValueError:
        raise UsageError(f"{flag} {text!r}: expected an integer >= {minimum}") from None
    if value < minimum:
        raise UsageError(f"{flag} {text!r}: expected an integer >= {minimum}")
    return value


def parse_resolution(text: str | None) -> list[int | None] | None:
    """``"448x640"`` -> ``[448, 640]``; ``"640"`` -> ``[None, 640]`` (height from the aspect ratio)."""
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if m and int(m.group(1)) > 0 and int(m.group(2)) > 0:
        return [int(m.group(1)), int(m.group(2))]
    m = re.fullmatch(r"\s*(\d+)\s*", text)
    if m and int(m.group(1)) > 0:
        return [None, int(m.group(1))]
    raise UsageError(f"--resolution {text!r}: expected HxW (e.g. 448x640) or a width (e.g. 640)")


def load_config_file(path: str) -> dict[str, Any]:
    if not os.path.isfile(path):
        raise UsageError(f"--config {path!r}: no such file; expected a JSON or TOML file")
    try:
        with open(path, "rb") as f:
            raw = f.read()
        if path.lower().endswith(".toml"):
            import tomllib

            data = tomllib.loads(raw.decode())
        else:
            data = json.loads(raw.decode())
    except Exception as exc:
        kind = "TOML" if path.lower().endswith(".toml") else "JSON"
        raise UsageError(f"--config {path!r}: not valid {kind} ({' '.join(str(exc).split())})") from None
    if not isinstance(data, dict):
        raise UsageError(f"--config {path!r}: expected a mapping of configuration sections, got {type(data).__name__}")
    return data


def build_config(args: argparse.Namespace, extra: dict[str, Any] | None = None):
    """Preset, then the config file, then ``--window``/``--overlap``, then ``--set``; checked."""
    from depthsync_tasks.method.config import get_preset

    file_data = load_config_file(args.config) if args.config else {}
    preset = args.preset or file_data.pop("preset", None) or "paper"
    file_data.pop("preset", None)
    try:
        cfg = get_preset(preset)
    except KeyError as exc:
        raise UsageError(f"--preset: {exc.args[0]}") from None
    try:
        cfg = cfg.override(file_data)
    except (KeyError, TypeError) as exc:
        raise UsageError(f"--config {args.config!r}: {exc.args[0]}") from None
    values: dict[str, Any] = dict(extra or {})
    if args.window is not None:
        values["window.size"] = parse_int(args.window, "--window")
    if args.overlap is not None:
        values["window.overlap"] = parse_int(args.overlap, "--overlap", minimum=0)
    try:
        cfg = cfg.override(values)
    except (KeyError, TypeError) as exc:
        raise UsageError(str(exc.args[0])) from None
    for item in args.set:
        pair = parse_pairs([item], "--set")
        try:
            cfg = cfg.override(pair)
        except (KeyError, TypeError) as exc:
            raise UsageError(f"--set {item!r}: {exc.args[0]}") from None
    if cfg.window.overlap >= cfg.window.size:
        raise UsageError(
            f"--overlap {cfg.window.overlap}: expected fewer frames than the window size {cfg.window.size}"
        )
    from depthsync_tasks.geometry.alignment import FITS

    if cfg.scale.fit not in FITS:
        raise UsageError(f"scale.fit {cfg.scale.fit!r}: expected one of {', '.join(FITS)}")
    if cfg.scale.lr_mode not in ("paper", "contraction"):
        raise UsageError(f"scale.lr_mode {cfg.scale.lr_mode!r}: expected paper or contraction")
    if cfg.sampler.num_steps < 1:
        raise UsageError(f"sampler.num_steps {cfg.sampler.num_steps}: expected >= 1")
    return cfg


def check_component(kind: str, name: str, options: dict[str, Any], flag: str, build: bool) -> dict[str, Any]:
    """The plugin exists (and, when ``build``, accepts its options); its spec as a dict."""
    from depthsync_flows import components
    from depthsync_plugins import PluginError

    reg = components.registry()
    try:
        reg.get(kind, name)
    except KeyError as exc:
        raise UsageError(f"{flag} {name!r}: {exc.args[0]}") from None
    spec = components.ComponentSpec(kind, name, options)
    if build:
        try:
            components.load(spec)
        except PluginError as exc:
            raise UsageError(f"{flag} {name!r}: {exc}") from None
        except (TypeError, ValueError, KeyError) as exc:
            raise UsageError(
                f"{flag}-option {json.dumps(options)}: {components.KIND_LABEL[kind]} {name!r} rejected its options "
                f"({' '.join(str(exc).split())})"
            ) from None
    return spec.to_dict()


def check_input(path: str) -> None:
    """The input exists and the reader opens it (one frame read)."""
    from depthsync_tasks.inputs import InputError, open_input

    if not os.path.exists(path):
        raise UsageError(f"input {path!r} does not exist; expected a video file or a folder of frames")
    try:
        open_input(path, max_frames=1)
    except InputError as exc:
        raise UsageError(str(exc)) from None
    except Exception as exc:
        raise UsageError(f"input {path!r} cannot be read ({' '.join(str(exc).split())}); expected a video file or "
                         "a folder of frames") from None


def build_settings(args: argparse.Namespace, store_default: str, config_extra: dict[str, Any] | None = None):
    from depthsync_flows.settings import RunSettings
    from depthsync_storage import DepthStore, StoreError

    cfg = build_config(args, config_extra)
    model_opts = parse_pairs(args.model_option, "--model-option")
    model = check_component("model", args.model, model_opts, "--model", build=bool(model_opts))
    tracker = check_component("tracker", args.tracker, parse_pairs(args.tracker_option, "--tracker-option"),
                              "--tracker", build=True)
    normals = check_component("normals", args.normals, parse_pairs(args.normals_option, "--normals-option"),
                              "--normals", build=True)
    store = args.store or store_default
    try:
        DepthStore.open(store)
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    if args.runner not in ("local", "dask") and not re.fullmatch(r"dask://[^:/\s]+:\d+", args.runner):
        raise UsageError(f"--runner {args.runner!r}: expected local, dask or dask://HOST:PORT")
    from depthsync_storage import normalise_url

    return RunSettings(
        store=normalise_url(store),
        config=cfg.to_dict(),
        model=model,
        tracker=tracker,
        normals=normals,
        resolution=parse_resolution(args.resolution),
        stride=parse_int(args.stride, "--stride") or 1,
        max_frames=parse_int(args.max_frames, "--max-frames"),
    )


# ---------------------------------------------------------------------- commands
def _print_json(obj: Any) -> None:
    from depthsync_storage import json_safe

    print(json.dumps(json_safe(obj), indent=2, sort_keys=True))


def _video_report(result: dict[str, Any]) -> str:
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


def cmd_run(args: argparse.Namespace) -> int:
    settings = build_settings(args, "depthsync.zarr")
    check_input(args.input)
    source = os.path.abspath(args.input)
    if args.runner != "local":
        from depthsync_flows import collection

        rows = collection.run([source], settings.to_dict(), runner=args.runner)
        return _report_collection(rows, args.json)
    from depthsync_flows.video import input_name

    result = run_one(source, settings.to_dict(), input_name(source), args.always_flow)
    if args.json:
        _print_json(result)
    else:
        print(_video_report(result))
    return 0


def _stderr_log(msg: str) -> None:
    now = time.time()
    stamp = time.strftime("%H:%M:%S", time.localtime(now)) + f".{int(now % 1 * 1000):03d}"
    print(f"{stamp} | INFO    | depthsync - {msg}", file=sys.stderr, flush=True)


def run_one(source: str, settings: dict[str, Any], name: str, always_flow: bool = False) -> dict[str, Any]:
    """The video flow, or, when the store already holds every result of it, the answer read
    from the store (each task's "cached: <task> <key>" logged) without starting Prefect."""
    from depthsync_flows.video import answer_from_store, video_flow

    if not always_flow:
        found = answer_from_store(source, settings)
        if found is not None:
            result, lines = found
            for line in lines:
                _stderr_log(line)
            _stderr_log(f"video {result['video']}: every result is in the store ({len(lines)} tasks cached, "
                        "recomputed nothing); no flow started (--always-flow starts one)")
            return result
    return video_flow(source, settings, name=name)


def _report_collection(rows: list[dict[str, Any]], as_json: bool) -> int:
    from depthsync_flows.collection import format_summary

    if as_json:
        _print_json(rows)
    else:
        print(format_summary(rows))
    failed = [r for r in rows if r["status"] != "completed"]
    if failed:
        from depthsync_flows.collection import _error_text

        print(f"{PROG}: error: {len(failed)} of {len(rows)} videos failed: " + "; ".join(_error_text(r) for r in failed),
              file=sys.stderr)
        return EXIT_FAILED_VIDEOS
    return 0


def cmd_collection(args: argparse.Namespace) -> int:
    from depthsync_flows import collection

    settings = build_settings(args, "depthsync.zarr")
    try:
        sources = collection.expand_inputs(args.inputs)
    except collection.CollectionInputError as exc:
        raise UsageError(str(exc)) from None
    rows = collection.run(sources, settings.to_dict(), runner=args.runner)
    return _report_collection(rows, args.json)


def render_demo_input(out: str, frames: int, seed: int, log) -> str:
    """The synthetic demo video as a folder with ground truth, rendered once (a marker written last)."""
    from depthsync_tasks.inputs.synthetic import render_scene

    folder = os.path.join(out, f"input-seed{seed}-{frames}f")
    marker = os.path.join(folder, ".complete")
    if os.path.exists(marker):
        log(f"render: cached {folder}")
        return folder
    t0 = time.perf_counter()
    scene = render_scene(seed=seed, num_frames=frames, height=96, width=128)
    scene.write_folder(folder)
    with open(marker, "w") as f:
        f.write("ok\n")
    log(f"render: {frames} frames of synthetic scene {seed} in {time.perf_counter() - t0:.1f}s -> {folder}")
    return folder


def cmd_demo(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    if args.resolution is None:
        args.resolution = DEMO_DEFAULTS["resolution"]
    if args.window is None:
        args.window = str(DEMO_DEFAULTS["window"])
    if args.overlap is None:
        args.overlap = str(DEMO_DEFAULTS["overlap"])
    frames = parse_int(args.frames, "--frames", minimum=2)
    seed = parse_int(args.seed, "--seed", minimum=0)
    # at the demo's small windows the paper's learning rates (tied to its 90x4x56x80 latents)
    # diverge: keep the paper's per-iteration contraction instead
    settings = build_settings(args, os.path.join(out, "store.zarr"), {"scale.lr_mode": "contraction"})
    log = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
    cfg = settings.method()
    log(f"demo: window {cfg.window.size}, overlap {cfg.window.overlap} at {args.resolution} (the paper preset uses "
        f"90/25 at full resolution; the demo's short video needs shorter windows to span several), "
        f"scale.lr_mode={cfg.scale.lr_mode}")
    source = render_demo_input(out, frames, seed, log)
    result = run_one(source, settings.to_dict(), "demo", args.always_flow)
    video_path = write_depth_video(settings.store, result, os.path.join(out, "depth.mp4"))
    result["depth_video"] = video_path
    result["total_seconds"] = round(time.perf_counter() - t0, 3)
    if args.json:
        _print_json(result)
    else:
        print(_video_report(result))
        print(f"  depth video: {video_path}")
        print(f"demo finished in {result['total_seconds']:.1f}s")
    return 0


def write_depth_video(store_url: str, result: dict[str, Any], path: str) -> str:
    """RGB and colour-mapped stitched disparity side by side as an mp4."""
    from depthsync_storage import DepthStore

    from depthsync_tasks.outputs import visualize

    v = DepthStore.open(store_url, mode="r").video(result["video"])
    rgb = v.read("frames")
    names = v.children(result["stitched"])
    values = v.read(f"{result['stitched']}/{'disparity' if 'disparity' in names else 'depth'}")
    colour = visualize.colorize(values, invert="disparity" not in names)
    fps = float(v.read_attrs("frames").get("ref", {}).get("fps") or 10.0) or 10.0
    return str(visualize.write_video(visualize.side_by_side(rgb, colour), path, fps=fps))


def _version(kind: str, name: str) -> str:
    from depthsync_flows import components

    return components.registry().get(kind, name).version


def cmd_benchmark(args: argparse.Namespace) -> int:
    from depthsync_flows import benchmark as B
    from depthsync_flows.report import write_report

    try:
        datasets = [B.parse_dataset(d) for d in args.dataset] if args.dataset else B.default_datasets()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for ds in datasets:
        check_input(ds.path)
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
    size, overlap = int(args.window), int(args.overlap)
    for ds in datasets:
        try:
            B.prefix_lengths(lengths, min(ds.max_frames, max(lengths + [size])), size, overlap)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    results, visuals = B.benchmark_flow([vars(d) for d in datasets], configs, lengths, settings.to_dict())
    import platform

    import torch

    results["command"] = "depthsync " + " ".join(sys.argv[1:] if args.argv is None else args.argv)
    results["meta"] = {
        "model": f"{settings.model['name']} {_version('model', settings.model['name'])}",
        "tracker": f"{settings.tracker['name']} {_version('tracker', settings.tracker['name'])}",
        "normals": settings.normals["name"],
        "resolution": "model default" if settings.resolution is None else "x".join(str(v) for v in settings.resolution),
        "window / overlap": f"{size} / {overlap}", "torch threads": torch.get_num_threads(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores", "store": settings.store,
    }
    results["findings"] = B.findings_for(results)
    path = write_report(results, args.out, visuals)
    if args.json:
        _print_json(results)
    else:
        from depthsync_flows.report import length_table

        for ds in results["datasets"]:
            print(f"## {ds}")
            print(length_table(results, ds))
        for f in results["findings"]:
            print("-", f)
        print(f"report: {path}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from depthsync_storage import DepthStore, StoreError

    try:
        store = DepthStore.open(args.store, mode="r")
        ids = [args.video] if args.video else store.video_ids()
        rows = []
        for vid in ids:
            v = store.video(vid)
            for key in v.children("metrics"):
                rec = v.record(f"metrics/{key}")
                if rec is None:
                    continue
                rows.append({"video": vid, "key": key, "preset": rec.get("preset"), "model": rec.get("model"),
                             "tracker": rec.get("tracker"), "frames": rec.get("frames"),
                             "windows": len(rec.get("windows") or []), "completed_at": rec.get("completed_at"),
                             "metrics": rec.get("summary") or {}})
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    if args.json:
        _print_json(rows)
        return 0
    if not rows:
        print(f"no metrics in {args.store}" + (f" for video {args.video!r}" if args.video else ""))
        return 0
    cols = [("depth.abs_rel", "AbsRel"), ("depth.delta1", "d1"), ("depth.per_window.abs_rel", "AbsRel/w"),
            ("depth.per_window.delta1", "d1/w"), ("video.mfc.mfc", "MFC"), ("video.ate.ate", "ATE"),
            ("video.rpe.rpe_trans", "RPE-t"), ("video.rpe.rpe_rot_deg", "RPE-r")]
    header = ["video", "preset", "model", "tracker", "frames", "windows"] + [c[1] for c in cols]
    table = [header]
    for r in rows:
        m = r["metrics"]
        table.append([str(r["video"]), str(r["preset"]), str(r["model"]), str(r["tracker"]), str(r["frames"]),
                      str(r["windows"])] + [f"{m[k]:.4f}" if isinstance(m.get(k), float) else "" for k, _ in cols])
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
    return 0


def cmd_plugins(args: argparse.Namespace) -> int:
    from depthsync_flows import components

    entries = [e.as_dict() for e in components.registry().all()]
    if args.json:
        _print_json(entries)
        return 0
    header = ["kind", "name", "version", "package", "description"]
    table = [header] + [[e[h] for h in header] for e in entries]
    widths = [max(len(str(row[i])) for row in table) for i in range(len(header) - 1)]
    for row in table:
        print(("  ".join(str(c).ljust(w) for c, w in zip(row[:-1], widths)) + "  " + str(row[-1])).rstrip())
    return 0


def cmd_presets(args: argparse.Namespace) -> int:
    from depthsync_tasks.method.config import PRESET_DESCRIPTIONS, presets

    all_p = presets()
    if args.json:
        _print_json({name: {"description": PRESET_DESCRIPTIONS.get(name, ""), "summary": cfg.summary(),
                            "config": cfg.to_dict()} for name, cfg in all_p.items()})
        return 0
    width = max(len(n) for n in all_p)
    for name, cfg in all_p.items():
        print(f"{name.ljust(width)}  {PRESET_DESCRIPTIONS.get(name, '')}")
        print(f"{' ' * width}  {cfg.summary()}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    try:
        from depthsync_flows import train
    except ModuleNotFoundError as exc:
        if exc.name == "depthsync_flows.train":
            raise UsageError("training is not available: module depthsync_flows.train is not installed") from None
        raise
    rc = train.main(list(args.args))
    return int(rc or 0)


def cmd_train_normals(args: argparse.Namespace) -> int:
    from depthsync_flows import train_normals

    return int(train_normals.main(list(args.args)) or 0)


COMMANDS = {"run": cmd_run, "collection": cmd_collection, "demo": cmd_demo, "eval": cmd_eval, "benchmark": cmd_benchmark,
            "plugins": cmd_plugins, "presets": cmd_presets, "train": cmd_train,
            "train-normals": cmd_train_normals}


def _setup_threads() -> None:
    """torch threads: ``DEPTHSYNC_THREADS`` (default 1). The small models of this project run no
    faster on more threads, and on a busy machine several threads per process spin and slow a
    window down many times over (measured: 5 s with 1 thread, 144 s with 2 on a loaded 2-core box)."""
    import torch

    try:
        n = int(os.environ.get("DEPTHSYNC_THREADS", "1"))
    except ValueError:
        raise UsageError(f"DEPTHSYNC_THREADS={os.environ['DEPTHSYNC_THREADS']!r}: expected a positive integer") from None
    torch.set_num_threads(max(1, n))


def _setup_environment() -> None:
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    # FFmpeg's own messages (e.g. "moov atom not found") would add lines to a one-line error
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    # Prefect's console logs go to stderr so that --json output on stdout stays clean
    os.environ.setdefault("PREFECT_LOGGING_TO_API_BATCH_INTERVAL", "0.5")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    _setup_environment()
    try:
        rest = [a for a in argv if a != "--debug"]
        if rest and rest[0] in ("train", "train-normals"):  # everything after it belongs to the trainer
            cmd = COMMANDS[rest[0]]
            return cmd(argparse.Namespace(args=argv[argv.index(rest[0]) + 1:]))
        parser = build_parser()
        args = parser.parse_args(argv)
        args.argv = argv
        if args.command is None:
            parser.print_help()
            return EXIT_INPUT
        if args.command in ("run", "collection", "demo", "benchmark"):
            _setup_threads()
        return COMMANDS[args.command](args)
    except UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug:
            raise
        msg = _known_error(exc)
        if msg is not None:
            print(f"{PROG}: error: {msg}", file=sys.stderr)
            return EXIT_INPUT
        print(f"{PROG}: internal error: {type(exc).__name__}: {' '.join(str(exc).split())[:500]}; "
              "run with --debug for the traceback", file=sys.stderr)
        return EXIT_INTERNAL


def _known_error(exc: BaseException) -> str | None:
    """Input errors that surface inside a flow (e.g. a video that fails past its first frame)."""
    try:
        from depthsync_tasks.inputs import InputError
    except Exception:  # pragma: no cover - inputs missing
        InputError = ()  # type: ignore[assignment]
    from depthsync_storage import StoreError

    known: tuple[type, ...] = (StoreError,) + ((InputError,) if InputError else ())
    try:  # a configuration whose scale-guidance lr diverges at this window size: the message says what to set
        from depthsync_tasks.method.guidance import ScaleGuidanceDivergenceError

        known += (ScaleGuidanceDivergenceError,)
    except ImportError:  # pragma: no cover
        pass
    if isinstance(exc, known):
        return " ".join(str(exc).split())
    return None


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
