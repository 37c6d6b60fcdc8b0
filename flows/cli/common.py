"""The layer every subcommand shares: the parser class, the run options, value parsing, the
configuration and settings built from the options (each checked, bad input a :class:`UsageError`),
and the output helpers.

Nothing here imports a heavy module at import time: ``depthsync --help`` stays fast.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from typing import Any

from depthsync_storage.redact import redact_text

PROG = "depthsync"
EXIT_INPUT = 2
EXIT_INTERNAL = 1
EXIT_FAILED_VIDEOS = 3


class UsageError(Exception):
    """Bad input from the user; the message names it and what was expected (credentials in a store
    URL masked)."""

    def __init__(self, *args):
        from depthsync_storage.redact import redact_text

        super().__init__(*(redact_text(a) for a in args))


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UsageError(message)


# ---------------------------------------------------------------------- argument parsing
def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options of the commands that run the method (run, collection, demo, benchmark)."""
    from depthsync_plugins.builtin import DEFAULT_MODEL

    p.add_argument("--store", default=None, help="Zarr store: a folder or an fsspec URL (default depthsync.zarr)")
    p.add_argument("--preset", default=None, help="method preset (default paper; see `depthsync presets`)")
    p.add_argument("--model", default=DEFAULT_MODEL, help=f"base model (default {DEFAULT_MODEL})")
    p.add_argument("--model-option", action="append", default=[], metavar="K=V", help="option of the base model")
    p.add_argument("--tracker", default=None, help="point tracker (default: the preset's, else lk)")
    p.add_argument("--tracker-option", action="append", default=[], metavar="K=V")
    p.add_argument("--normals", default="none", help="normal estimator (default none: normal loss off)")
    p.add_argument("--normals-option", action="append", default=[], metavar="K=V")
    p.add_argument("--cameras", default=None,
                   help="camera estimator of the presets that anchor to cameras (known-cameras): input (the input's "
                        "poses, the default), colmap, file (--cameras-option path=PATH), or a plugin's")
    p.add_argument("--cameras-option", action="append", default=[], metavar="K=V", help="option of the camera "
                   "estimator")
    p.add_argument("--window", type=str, default=None, help="window size in frames (config window.size)")
    p.add_argument("--overlap", type=str, default=None, help="window overlap in frames (config window.overlap)")
    p.add_argument("--resolution", default=None,
                   help="processing resolution HxW or a width W (default: the model's; an input wider than it keeps "
                        "its aspect ratio at the model's height)")
    p.add_argument("--track-resolution", default=None,
                   help="resolution the tracker sees: processing (default: the decoded frames), native (the input's), "
                        "xN (N times the processing resolution) or HxW / a width W; tracks are stored in "
                        "processing-resolution pixels (default: the preset's, else processing)")
    p.add_argument("--stride", type=str, default=None, help="use every n-th frame (default 1)")
    p.add_argument("--max-frames", type=str, default=None, help="use at most this many frames")
    p.add_argument("--config", default=None, metavar="FILE", help="configuration overrides, JSON or TOML")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override one configuration value")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--runner", default="local", help="local (default), dask (local cluster), dask://HOST:PORT or "
                   "dask+tls://HOST:PORT (a TLS scheduler; certificates from Dask's configuration)")
    p.add_argument("--always-flow", action="store_true",
                   help="start the Prefect flow even when the store already holds every result of the run "
                        "(by default such a run is answered from the store, without starting Prefect)")
    p.add_argument("--strict", action="store_true",
                   help="a video that holds fewer frames than its container states is an error, not a warning "
                        "(collection: every input is checked before any runs; the first bad one stops the command; "
                        "without it, each input still gets the memory bound and one that would not fit fails alone)")
    p.add_argument("--quiet", action="store_true",
                   help="for scripts: no progress or log lines, only errors and the result")
    p.add_argument("--verbose", action="store_true",
                   help="also Prefect's own lines (server start, flow and task run states)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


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


def parse_track_resolution(text: str | None) -> str | list[int | None] | None:
    """``--track-resolution``: ``processing`` or absent -> None, ``native``, ``xN`` (N times the processing
    resolution), else as ``--resolution``."""
    if text is None or text.strip() == "processing":
        return None
    if text.strip() == "native":
        return "native"
    m = re.fullmatch(r"\s*[xX](\d+)\s*", text)
    if m and 1 <= int(m.group(1)) <= 16:
        return f"x{int(m.group(1))}"
    try:
        return parse_resolution(text)
    except UsageError:
        raise UsageError(f"--track-resolution {text!r}: expected processing, native, xN (N = 1-16 times the "
                         "processing resolution, e.g. x4), HxW (e.g. 480x640) or a width (e.g. 640)") from None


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
    from depthsync_tasks.method.presets import get_preset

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
    if cfg.sampler.num_steps < 1:
        raise UsageError(f"sampler.num_steps {cfg.sampler.num_steps}: expected >= 1")
    from depthsync_tasks.method.conflicts import config_conflict

    why = config_conflict(cfg)  # keys that contradict each other: refused here, before any flow starts
    if why:
        raise UsageError(why)
    return cfg


def check_component(kind: str, name: str, options: dict[str, Any], flag: str, build: bool | None) -> dict[str, Any]:
    """The plugin exists (and, when ``build``, accepts its options); its spec as a dict. ``build=None``: built
    when options are given or a plugin package offers it; a built-in component with its defaults is not
    (its defaults are this project's, tested; building the built-in trackers and normal estimators imports
    OpenCV and torch, which a run answered from the store never needs), only its version is checked."""
    from depthsync_flows import components
    from depthsync_plugins import PluginError

    reg = components.registry()
    try:
        entry = reg.get(kind, name)
    except KeyError as exc:
        raise UsageError(f"{flag} {name!r}: {exc.args[0]}") from None
    if build is None:
        build = bool(options) or entry.plugin_name != "depthsync.builtin"
    spec = components.ComponentSpec(kind, name, options)
    if build:
        try:
            components.load(spec)
        except PluginError as exc:
            raise UsageError(f"{flag} {name!r}: {exc}") from None
        except ImportError as exc:  # an optional library the component needs (e.g. pycolmap): one line asking for it
            raise UsageError(f"{flag} {name!r}: {' '.join(str(exc).split())}") from None
        except (TypeError, ValueError, KeyError, OSError) as exc:  # OSError: a file the options name is missing
            raise UsageError(
                f"{flag}-option {json.dumps(options)}: {components.KIND_LABEL[kind]} {name!r} rejected its options "
                f"({' '.join(str(exc).split())})"
            ) from None
    else:  # not built: its version (what cache keys use) is computed now, which finds its weights
        try:
            spec.identity()
        except FileNotFoundError as exc:  # e.g. WeightsNotFoundError: every path tried, how to get them
            raise UsageError(" ".join(str(exc).split())) from None
    return spec.to_dict()


def check_input(path: str, strict: bool = False, settings=None) -> None:
    """The input exists, every frame passes the cheap check of headers and sizes
    (``depthsync_tasks.inputs.check_input``, which bounds a frame's pixels) and the reader opens it
    (one frame read); with the run's ``settings``, one window at the size the input will be
    processed at (its own aspect ratio, with or without ``--resolution``) must fit in memory
    (:func:`check_memory`)."""
    from depthsync_tasks.inputs import InputError, open_input
    from depthsync_tasks.inputs import check_input as check_frames

    if not os.path.exists(path):
        raise UsageError(f"input {path!r} does not exist; expected a video file or a folder of frames")
    try:
        check_frames(path, strict=strict)
        first = open_input(path, max_frames=1)
        if settings is not None:
            check_memory(path, tuple(first.frames.shape[1:3]), settings.resolution, settings.model,
                         settings.method().window.size)
    except InputError as exc:
        raise UsageError(str(exc)) from None
    except UsageError:
        raise
    except Exception as exc:
        raise UsageError(f"input {path!r} cannot be read ({' '.join(str(exc).split())}); expected a video file or "
                         "a folder of frames") from None


def memory_refusal(path: str, settings, window: int | None = None) -> str | None:
    """Finding 8's allocation bound for one input of a collection run without ``--strict``: the reason
    (the line :func:`check_memory` gives) when one window at the size the input would be processed at
    needs more memory than there is, or when a frame's header states more pixels than a frame may have
    (checked first, so no frame is read that would not fit), else None. An input that is bad in another
    way, or cannot be opened, is left to the flow, which reports it as before. ``window``: the window size
    (default: the settings' method's)."""
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.inputs import check_input as check_frames
    from depthsync_tasks.inputs.base import FrameTooLarge

    try:
        check_frames(path, strict=False)
        first = open_input(path, max_frames=1)
    except FrameTooLarge as exc:
        return " ".join(str(exc).split())
    except Exception:
        return None
    try:
        check_memory(path, tuple(first.frames.shape[1:3]), settings.resolution, settings.model,
                     settings.method().window.size if window is None else window)
    except UsageError as exc:
        return str(exc)
    return None


def _check_guidance_applies(name: str, cfg) -> None:
    """In-loop guidance asked of a regression base model (its factory says ``kind = "regression"``)
    is refused before any flow starts, with the sampler's one-line reason."""
    from depthsync_flows import components

    if getattr(components.registry().get("model", name).registration.factory, "kind", None) == "regression":
        from depthsync_tasks.method.sampler import in_loop_guidance_refusal

        why = in_loop_guidance_refusal(name, cfg)
        if why:
            raise UsageError(why)


def build_settings(args: argparse.Namespace, store_default: str, config_extra: dict[str, Any] | None = None):
    from depthsync_flows.settings import RunSettings
    from depthsync_storage import DepthStore, StoreError

    cfg = build_config(args, config_extra)
    model_opts = parse_pairs(args.model_option, "--model-option")
    model = check_component("model", args.model, model_opts, "--model", build=bool(model_opts))
    _check_guidance_applies(args.model, cfg)
    tracker_name, tracker_opts, track_resolution = run_defaults(args, cfg.preset)
    tracker = check_component("tracker", tracker_name, tracker_opts, "--tracker", build=None)
    normals = check_component("normals", args.normals, parse_pairs(args.normals_option, "--normals-option"),
                              "--normals", build=None)
    cameras = None
    cameras_opts = parse_pairs(getattr(args, "cameras_option", []) or [], "--cameras-option")
    if getattr(args, "cameras", None) is not None or cameras_opts:
        # no --cameras: None, the input's poses as before estimators (no camera task, the same keys)
        cameras = check_component("cameras", args.cameras or "input", cameras_opts, "--cameras", build=True)
    import importlib.util

    from depthsync_flows.tasks.cameras import DEFAULT_ESTIMATOR

    # known-cameras on a video without poses, as a new user types it: colmap's cameras when pycolmap is there
    default_cameras = DEFAULT_ESTIMATOR if cameras is None and importlib.util.find_spec("pycolmap") else None
    store = args.store or store_default
    try:
        DepthStore.open(store)
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    if args.runner not in ("local", "dask") and not re.fullmatch(r"dask(\+tls)?://[^:/\s]+:\d+", args.runner):
        raise UsageError(f"--runner {args.runner!r}: expected local, dask, dask://HOST:PORT or dask+tls://HOST:PORT")
    if args.runner.startswith("dask+tls://"):
        check_dask_tls(args.runner)
    from depthsync_storage import normalise_url

    resolution = check_resolution(parse_resolution(args.resolution), model, cfg.window.size, args.resolution)
    return RunSettings(
        store=normalise_url(store),
        config=cfg.to_dict(),
        model=model,
        tracker=tracker,
        normals=normals,
        cameras=cameras,
        default_cameras=default_cameras,
        resolution=resolution,
        track_resolution=track_resolution,
        stride=parse_int(args.stride, "--stride") or 1,
        max_frames=parse_int(args.max_frames, "--max-frames"),
    )


#: the Dask settings a ``dask+tls://`` runner's client needs, and the environment variables that set them
DASK_TLS = {"distributed.comm.tls.ca-file": "DASK_DISTRIBUTED__COMM__TLS__CA_FILE",
            "distributed.comm.tls.client.cert": "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT",
            "distributed.comm.tls.client.key": "DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY"}


def check_dask_tls(runner: str) -> None:
    """``--runner dask+tls://HOST:PORT``: the client's certificates come from Dask's own configuration
    (:data:`DASK_TLS`, e.g. its environment variables); each must name a readable file."""
    import dask.config

    seen = dask.config.collect()  # the configuration files and the environment as they are now

    def value(key: str):
        return dask.config.get(key, None) or dask.config.get(key, None, config=seen)

    missing = [env for key, env in DASK_TLS.items() if not value(key)]
    if missing:
        raise UsageError(f"--runner {runner}: a TLS scheduler needs Dask's TLS settings for this client; "
                         f"expected {', '.join(missing)} (or distributed.comm.tls.* in a Dask configuration file)")
    for key, env in DASK_TLS.items():
        path = str(value(key))
        if not os.access(path, os.R_OK):
            raise UsageError(f"--runner {runner}: {env} (distributed.comm.tls) {path!r}: no such readable file; "
                             "expected a PEM file")


def run_defaults(args: argparse.Namespace, preset: str) -> tuple[str, dict[str, Any], Any]:
    """The tracker (name, options) and the track resolution of a run: the command line's where it names
    them, else the preset's (``PRESET_RUN_SETTINGS``: ``tracked-cameras`` brings DIS at 4x), else lk at
    the processing resolution. The preset's tracker options apply only with its tracker, under the
    command line's ``--tracker-option``."""
    from depthsync_tasks.method.presets import preset_run_settings

    brought = preset_run_settings(preset)
    opts = parse_pairs(args.tracker_option, "--tracker-option")
    name = getattr(args, "tracker", None)
    if name is None and "tracker" in brought:
        name = brought["tracker"]["name"]
        opts = {**brought["tracker"].get("options", {}), **opts}
    text = getattr(args, "track_resolution", None)
    resolution = parse_track_resolution(text) if text is not None else brought.get("track_resolution")
    return name or "lk", opts, resolution


def check_memory(path: str, native: tuple[int, int], request, model: dict[str, Any], window: int) -> None:
    """Refuse an input whose window at the processing size (the decode task's rule from the input's
    ``native`` ``(H, W)`` and the ``--resolution`` request or none) would need more memory than is
    available: one line naming the input and both sizes."""
    from depthsync_flows import resolution
    from depthsync_flows.components import ComponentSpec

    plan = resolution.resolution_plan(ComponentSpec.from_dict(model), request, window, native)
    have = resolution.available_memory()
    if plan["need_bytes"] > have:
        H, W = plan["hw"]
        raise UsageError(
            f"input {path!r} ({native[0]}x{native[1]}) would be processed at {H}x{W}: a window of {window} "
            f"frames would need about {plan['need_bytes'] / 2**30:.1f} GiB of memory with base model "
            f"{model['name']!r}, and {have / 2**30:.1f} GiB is available; expected a --resolution HxW "
            "closer to the model's default or a smaller --window")


def check_resolution(request, model: dict[str, Any], window: int, text: str | None):
    """A ``--resolution`` request: its rounding to the model's multiple announced (once, here),
    and refused when one window at that size would need more memory than there is."""
    if request is None:
        return None
    from depthsync_flows import resolution
    from depthsync_flows.components import ComponentSpec

    plan = resolution.resolution_plan(ComponentSpec.from_dict(model), request, window)
    have = resolution.available_memory()
    # a width alone takes the input's aspect ratio: its memory is checked with the input (check_memory)
    if plan["hw"][0] is not None and plan["need_bytes"] > have:
        raise UsageError(
            f"--resolution {text}: a window of {window} frames at {'x'.join(str(v) for v in plan['hw'] if v)} "
            f"would need about {plan['need_bytes'] / 2**30:.1f} GiB of memory with base model {model['name']!r}, "
            f"and {have / 2**30:.1f} GiB is available; expected a smaller --resolution or --window")
    if plan["rounded"]:
        got = "x".join(str(v) for v in plan["hw"]) if plan["hw"][0] else f"width {plan['hw'][1]}"
        note(f"--resolution {text} rounded to {got} (base model {model['name']!r} needs "
             f"multiples of {plan['multiple']})")
    trained = [int(v) for v in plan.get("default") or []]
    got_hw = [v for v in plan["hw"]]
    if trained and (got_hw[1] != trained[1] or (got_hw[0] is not None and got_hw[0] != trained[0])):
        got = "x".join(str(v) for v in got_hw) if got_hw[0] else f"width {got_hw[1]}"
        note(f"processing resolution {got} differs from {trained[0]}x{trained[1]}, the resolution base "
             f"model {model['name']!r} was trained at (its default); expect lower quality", "warning")
    return request


#: set by the command line's ``--quiet``: notes and log lines are not printed
QUIET = {"on": False}


def note(msg: str, level: str = "note") -> None:
    """One line on stderr, ``depthsync: note: ...`` (or ``warning``); nothing under --quiet."""
    if not QUIET["on"]:
        print(f"{PROG}: {level}: {redact_text(msg)}", file=sys.stderr)


# ---------------------------------------------------------------------- output
def add_store_reader(sub: Any, name: str, help: str) -> argparse.ArgumentParser:
    """The parser of a command that reads a store: ``STORE [--video ID] [--json]`` (``eval``, ``status``)."""
    p = sub.add_parser(name, help=help)
    p.add_argument("store", help="the Zarr store runs wrote (a folder or an fsspec URL)")
    p.add_argument("--video", default=None, help="only this video (default: every video in the store)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def print_table(table: list[list[str]]) -> None:
    """Rows of cells in left-aligned columns two spaces apart (the first row the header)."""
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())


def print_json(obj: Any) -> None:
    from depthsync_storage import json_safe

    print(redact_text(json.dumps(json_safe(obj), indent=2, sort_keys=True)))


def stderr_log(msg: str) -> None:
    if QUIET["on"]:
        return
    now = time.time()
    stamp = time.strftime("%H:%M:%S", time.localtime(now)) + f".{int(now % 1 * 1000):03d}"
    print(f"{stamp} | INFO    | depthsync - {redact_text(msg)}", file=sys.stderr, flush=True)
