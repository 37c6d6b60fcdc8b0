"""The ``depthsync`` command line.

    depthsync run INPUT [options]              one video (file or sequence folder) into the store
    depthsync collection INPUTS... [options]   many videos (files, folders, globs), a summary table
    depthsync deploy [INPUTS...] [options]     the collection flow as a Prefect deployment (process work pool)
    depthsync demo [options]                   synthetic video -> depth video + metrics
    depthsync eval STORE [--video ID] [--json] the stored metrics as a table
    depthsync status STORE [--video ID] [--json] where each video stands: writing, finished, partial
    depthsync prune STORE [--keep K] [--apply]  reclaim space: half-written results, or all but the latest
    depthsync benchmark [options]              presets x lengths x datasets, cached, with a report
    depthsync plugins [--json]                 registered models, trackers, normal estimators
    depthsync presets [--json]                 the named method presets
    depthsync train ...                        training (``depthsync_flows.cli.train``)
    depthsync train-normals ...                normal estimator training (``depthsync_flows.cli.train_normals``)
    depthsync export-weights RUN STEM          a training run's EMA weights in the shipped format

One module per subcommand, each with ``add_parser(subparsers)`` and ``command(args) -> int``:

    run            ``depthsync_flows.cli.run`` (also the one-video report and metrics line)
    collection     ``depthsync_flows.cli.collection``
    demo           ``depthsync_flows.cli.demo``
    benchmark      ``depthsync_flows.cli.benchmark``
    eval           ``depthsync_flows.cli.eval_cmd``
    status         ``depthsync_flows.cli.status``
    prune          ``depthsync_flows.cli.prune`` (over ``depthsync_flows.prune``)
    plugins        ``depthsync_flows.cli.plugins``
    presets        ``depthsync_flows.cli.presets``
    train          ``depthsync_flows.cli.train`` (the trainer's own command line)
    train-normals  ``depthsync_flows.cli.train_normals`` (the normal estimator trainer's command line)
    export-weights ``depthsync_flows.cli.export_weights``

``depthsync_flows.cli.common`` is the layer they share: the run options, value parsing, the
configuration and run settings built from the options, the exit codes and :class:`UsageError`.
This module assembles the parser and runs a command: the environment and torch threads, and every
error turned into one line.

Exit status: 0 success; 1 an internal error (our bug: one line and "run with --debug for the
traceback"); 2 bad input (a missing or unreadable input, an unknown plugin or preset, a bad option
or configuration value, a missing file an option names, a resolution that does not fit in memory;
checked before any flow starts where it can be, one line ``depthsync: error: ...``); 3 a plugin
failed (it raised, returned output that breaks its contract or does not satisfy its protocol:
``depthsync: error: tracker 'X' (package P V) failed on video Y: <message>``), or some videos of a
collection failed; 130 interrupted (SIGINT or SIGTERM: one line, the run stops within seconds).
Tracebacks, ours and Prefect's, only with ``--debug``.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading

from depthsync_flows.cli import (benchmark, collection, demo, eval_cmd, export, export_weights, plugins, presets,
                                 prune, run, status, train, train_normals)
from depthsync_flows.cli.benchmark import BENCH_LENGTHS, BENCH_PRESETS
from depthsync_flows.cli.common import (
    EXIT_FAILED_VIDEOS,
    EXIT_INPUT,
    EXIT_INTERNAL,
    PROG,
    UsageError,
    Parser,
    add_run_options,
    build_config,
    build_settings,
    check_component,
    check_input,
    load_config_file,
    parse_int,
    parse_pairs,
    parse_resolution,
    parse_value,
    print_json,
)
from depthsync_flows.cli.demo import DEMO_DEFAULTS, render_demo_input, write_depth_video
from depthsync_flows.cli.run import metrics_line, run_one
from depthsync_storage.redact import redact_text

__all__ = [
    "BENCH_LENGTHS", "BENCH_PRESETS", "COMMANDS", "DEMO_DEFAULTS", "EXIT_FAILED_VIDEOS", "EXIT_INPUT", "EXIT_INTERNAL",
    "EXIT_INTERRUPTED", "EXIT_PLUGIN", "PROG", "UsageError", "add_run_options", "build_config", "build_parser",
    "build_settings", "check_component", "check_input", "load_config_file", "main", "metrics_line", "parse_int",
    "parse_pairs", "parse_resolution", "parse_value", "print_json", "render_demo_input", "run_one", "write_depth_video",
]

#: the subcommand modules, in the order of ``depthsync --help``
_MODULES = {"run": run, "collection": collection, "demo": demo, "benchmark": benchmark, "eval": eval_cmd,
            "status": status, "prune": prune, "export": export,
            "plugins": plugins, "presets": presets, "train": train, "train-normals": train_normals,
            "export-weights": export_weights}

COMMANDS = {name: module.command for name, module in _MODULES.items()}
COMMANDS["deploy"] = collection.deploy_command  # its parser is added by cli/collection.py


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog=PROG, description="Scale- and geometry-consistent video depth (DepthSync) as resumable flows")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for module in _MODULES.values():
        module.add_parser(sub)
    return parser


def _setup_threads() -> None:
    """torch threads: ``DEPTHSYNC_THREADS`` (default 1). The small models of this project run no
    faster on more threads, and on a busy machine several threads per process spin and slow a
    window down many times over (measured: 5 s with 1 thread, 144 s with 2 on a loaded 2-core box).
    Applied when torch is imported (``torch_threads``): a command answered from the store never imports it."""
    try:
        n = int(os.environ.get("DEPTHSYNC_THREADS", "1"))
    except ValueError:
        raise UsageError(f"DEPTHSYNC_THREADS={os.environ['DEPTHSYNC_THREADS']!r}: "
                         "expected a positive integer") from None
    from depthsync_flows.cli.torch_threads import when_imported

    when_imported(lambda torch: torch.set_num_threads(max(1, n)))


def _setup_environment() -> None:
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    # FFmpeg's own messages (e.g. "moov atom not found") would add lines to a one-line error
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    # Prefect's console logs go to stderr so that --json output on stdout stays clean
    os.environ.setdefault("PREFECT_LOGGING_TO_API_BATCH_INTERVAL", "0.5")


EXIT_PLUGIN = 3
EXIT_INTERRUPTED = 130


class _NoTracebacks(logging.Filter):
    """Prefect's console lines without their tracebacks (they come back with ``--debug``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.exc_info, record.exc_text, record.stack_info = None, None, None
        msg = record.getMessage()
        if "Traceback (most recent call last)" in msg:
            record.msg, record.args = msg.split("Traceback (most recent call last)")[0].rstrip(), ()
        return True


def _quiet_tracebacks() -> None:
    import prefect  # noqa: F401  (sets up Prefect's logging, whose handlers get the filter)

    loggers = [logging.getLogger()] + [lg for name, lg in logging.Logger.manager.loggerDict.items()
                                       if isinstance(lg, logging.Logger) and name.startswith("prefect")]
    for lg in loggers:
        for h in lg.handlers:
            if not any(isinstance(f, _NoTracebacks) for f in h.filters):
                h.addFilter(_NoTracebacks())


#: the starts of Prefect's own console lines, shown only with --verbose
PREFECT_BANNERS = ("Starting temporary server", "Stopping temporary server", "See https://", "Beginning flow run",
                   "Beginning subflow run", "Created flow run", "Created task run", "View at ", "Finished in state",
                   "Executing flow", "Running on ")


class _NoBanners(logging.Filter):
    """Prefect's own lines (its temporary server, flow and task run states) off the console."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage().lstrip()
        except Exception:  # pragma: no cover - a record whose arguments do not format
            return True
        return not msg.startswith(PREFECT_BANNERS)


def _console_handlers() -> list[logging.Handler]:
    from prefect.logging.configuration import ensure_logging_setup

    ensure_logging_setup()  # (``import prefect`` alone does not configure its handlers)

    loggers = [logging.getLogger()] + [lg for name, lg in logging.Logger.manager.loggerDict.items()
                                       if isinstance(lg, logging.Logger) and (name.startswith("prefect")
                                                                              or name.startswith("depthsync"))]
    return [h for lg in loggers for h in lg.handlers if isinstance(h, logging.StreamHandler)]


def _setup_output(quiet: bool, verbose: bool) -> None:
    """--quiet (errors and the result only), default (a progress bar, depthsync's log lines, no
    Prefect banners), --verbose (Prefect's lines too)."""
    from depthsync_flows import progress
    from depthsync_flows.cli import common

    if quiet and verbose:
        raise UsageError("--quiet and --verbose: expected at most one of them")
    common.QUIET["on"] = quiet
    progress.configure("off" if quiet else "bar")
    for h in _console_handlers():  # (main() may run again in one process: each call sets its own)
        _to_this_stderr(h)
        if quiet:
            h.__dict__.setdefault("_depthsync_level", h.level)
            h.setLevel(logging.ERROR)
        elif "_depthsync_level" in h.__dict__:
            h.setLevel(h.__dict__.pop("_depthsync_level"))
        banners = [f for f in h.filters if isinstance(f, _NoBanners)]
        if verbose:
            for f in banners:
                h.removeFilter(f)
        elif not banners:
            h.addFilter(_NoBanners())
        if not getattr(h, "_depthsync_bar_aware", False):  # a log line clears the bar and redraws it after
            h._depthsync_bar_aware = True
            h.emit = _bar_aware(h.emit)


def _to_this_stderr(h: logging.Handler) -> None:
    """Prefect's console handlers keep the stderr of the first command of a process; one that has
    been closed since (a caller that captured it) would print a ``--- Logging error ---`` traceback
    for every line. They write to this command's stderr."""
    if not type(h).__module__.startswith("prefect") or not isinstance(h, logging.StreamHandler):
        return
    if h.stream is not sys.stderr:
        h.stream = sys.stderr  # (setStream would flush the old one, which may be closed)
    console = getattr(h, "console", None)  # Prefect's rich console handler prints through its own file
    if console is not None and getattr(console, "file", sys.stderr) is not sys.stderr:
        console.file = sys.stderr


def _reset_output() -> None:
    """Back to the library's defaults after a command (main() may run again in one process)."""
    from depthsync_flows.cli import common

    common.QUIET["on"] = False
    if "depthsync_flows.progress" in sys.modules:
        sys.modules["depthsync_flows.progress"].configure("log")


def _bar_aware(emit):
    def wrapped(record):
        from depthsync_flows import progress

        bar = progress.active_bar()
        if bar is None:
            return emit(record)
        bar.clear()
        try:
            return emit(record)
        finally:
            bar.redraw()

    return wrapped


def _on_signal(signum, frame):  # SIGTERM stops like Ctrl-C: one line, exit status 130
    raise KeyboardInterrupt(signal.Signals(signum).name)


def _drain_prefect(timeout: float = 3.0) -> None:
    """Send or drop Prefect's queued events and logs within ``timeout`` (else the interpreter's
    exit waits on them, for minutes when the server is gone)."""
    if "prefect" not in sys.modules:
        return
    try:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        for worker in (APILogWorker, EventsWorker):
            worker.drain_all(timeout=timeout)
    except Exception:
        pass


def main(argv: list[str] | None = None) -> int:
    console = argv is None  # the command itself (not a caller in a process that goes on): ends in order
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    _setup_environment()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        return _main(argv, debug)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _reset_output()
        if console:  # clients drained, then Prefect's temporary server stopped, then a quiet teardown
            from depthsync_flows.cli import shutdown

            shutdown.shutdown()


def _main(argv: list[str], debug: bool) -> int:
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
            _setup_output(bool(getattr(args, "quiet", False)), bool(getattr(args, "verbose", False)))
            if not debug:
                _quiet_tracebacks()
            from depthsync_flows.cli import shutdown

            shutdown.install_server_log_on_use()  # Prefect's temporary server writes to its log file
            from depthsync_flows import validate

            try:  # a bad DEPTHSYNC_PLUGIN_TIMEOUT (or _BUILD_TIMEOUT) is said before any flow starts
                validate.plugin_timeout()
                from depthsync_flows import watch

                watch.build_timeout()
            except ValueError as exc:
                raise UsageError(str(exc)) from None
        if os.environ.get("DEPTHSYNC_TRACE_HOOKS"):  # every command shows what the plugin hooks gave
            from depthsync_flows import components

            components.registry()
        return COMMANDS[args.command](args)
    except UsageError as exc:
        print(f"{PROG}: error: {redact_text(str(exc))}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt as exc:
        _drain_prefect()
        why = f" by {exc.args[0]}" if exc.args and str(exc.args[0]).startswith("SIG") else ""
        print(f"{PROG}: interrupted{why}; finished results stay in the store, a rerun resumes", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        if debug:
            raise
        from depthsync_plugins import PluginError

        if isinstance(exc, PluginError):
            print(f"{PROG}: error: {' '.join(str(exc).split())}", file=sys.stderr)
            return EXIT_PLUGIN
        if isinstance(exc, OSError) and getattr(exc, "filename", None):  # a file the user named is missing
            print(f"{PROG}: error: {' '.join(str(exc).split())}", file=sys.stderr)
            return EXIT_INPUT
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
