"""Progress a person can follow: a tqdm bar over a run's windows, fed from inside each window.

The sampler (``depthsync_tasks.method.sampler.denoise_window``) calls a ``progress`` callback
per denoising step and per guidance iteration; the window task gets that callback from
:func:`window_callback`, which feeds the active :class:`WindowBar` (or, with no bar, a log line
at most every :data:`LOG_EVERY` seconds). The bar shows the window, the denoising step, the
stage and guidance iteration inside it, the last window's time split and an ETA that appears
after the first denoising step (from the step times until a window has finished, then from the
window times).

Modes (:func:`configure`): ``"log"`` (the library default: throttled log lines, no bar),
``"bar"`` (the command line: a bar on stderr; when stderr is not a terminal each refresh is one
timestamped line, at most every :data:`LINE_EVERY` seconds) and ``"off"`` (``--quiet``).
:func:`heartbeat` prints a timestamped "still working" line every :data:`HEARTBEAT_EVERY`
seconds while no bar is shown (Prefect's start, decode, stitch, evaluation).
"""
from __future__ import annotations

import contextlib
import re
import sys
import threading
import time
from typing import Any, Callable

LOG_EVERY = 5.0
LINE_EVERY = 4.0
TTY_EVERY = 0.2
HEARTBEAT_EVERY = 5.0

_STATE: dict[str, Any] = {"mode": "log", "bar": None, "phase": None}
_LOCK = threading.RLock()


def configure(mode: str) -> None:
    if mode not in ("log", "bar", "off"):
        raise ValueError(f"progress mode must be log, bar or off, got {mode!r}")
    _STATE["mode"] = mode


def mode() -> str:
    return _STATE["mode"]


def fmt_seconds(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.1f}s"
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}m{s:02d}s" if m < 60 else f"{m // 60}h{m % 60:02d}m"


def stamp() -> str:
    now = time.time()
    return time.strftime("%H:%M:%S", time.localtime(now)) + f".{int(now % 1 * 1000):03d}"


def set_phase(what: str | None) -> None:
    """What the run is doing now (the heartbeat's text)."""
    _STATE["phase"] = what


class _Lines:
    """A file for tqdm when stderr is not a terminal: each refresh becomes one timestamped line."""

    def __init__(self, stream):
        self.stream = stream
        self.last = ""

    def write(self, s: str) -> None:
        for part in re.split(r"[\r\n]", s):
            part = part.strip()
            if part and part != self.last:
                self.last = part
                print(f"{stamp()} | PROGRESS | {part}", file=self.stream, flush=True)

    def flush(self) -> None:
        self.stream.flush()


_SPLIT = (("denoiser", "denoiser"), ("vae", "vae"), ("scale_guidance", "scale"), ("geometry_guidance", "geometry"),
          ("post", "post"))


class WindowBar:
    """The bar over one run's windows (see the module docstring)."""

    def __init__(self, total: int, num_steps: int, video: str, stream=None):
        from tqdm import tqdm

        stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.total, self.num_steps = int(total), max(1, int(num_steps))
        self.index, self.window, self.t_window = 0, (0, 0), time.perf_counter()
        self.t_step = self.t_window
        self.steps_done, self.step_seconds, self.window_seconds = 0, [], []
        self.split = ""
        self.where = "starting"
        self.last_refresh = 0.0
        self.every = TTY_EVERY if self.tty else LINE_EVERY
        self.bar = tqdm(total=self.total, desc=f"{video} windows", file=stream if self.tty else _Lines(stream),
                        dynamic_ncols=self.tty, ncols=None if self.tty else 200, mininterval=0, miniters=0,
                        leave=True, bar_format="{desc}: {percentage:3.0f}%|{bar:20}| {n:.2f}/{total:.0f} "
                                               "[{elapsed}{postfix}]")

    # ------------------------------------------------------------------ feeding
    def start_window(self, index: int, window: tuple[int, int]) -> None:
        with _LOCK:
            self.index, self.window, self.t_window, self.steps_done = int(index), tuple(window), time.perf_counter(), 0
            self.t_step = self.t_window
            self.where = "starting"
            self._show(force=True)

    def event(self, ev: dict[str, Any]) -> None:
        with _LOCK:
            stage, step, n = ev.get("stage"), int(ev.get("step", 0)), int(ev.get("num_steps", self.num_steps))
            self.num_steps = max(1, n)
            force = False
            if stage == "step_done":
                self.steps_done, self.t_step = step, time.perf_counter()
                self.step_seconds.append(float(ev.get("seconds", 0.0)))
                self.where = f"step {step}/{n} done"
                force = True
            elif stage == "done":
                self.where = "decoding"
            elif "iter" in ev:
                what = "post-processing" if stage == "post" else f"step {step}/{n} {stage}"
                self.where = f"{what} iter {ev['iter']}/{ev['iters']}"
            else:
                self.where = f"step {step}/{n} {stage}"
            self._show(force=force)

    def end_window(self, index: int, timing: dict[str, Any] | None, cached: bool) -> None:
        with _LOCK:
            tm = timing or {}
            if not cached:
                self.window_seconds.append(time.perf_counter() - self.t_window)
                self.split = ", ".join(f"{label} {float(tm.get(k, 0.0)):.1f}s" for k, label in _SPLIT)
                self.split = f"last window {float(tm.get('total', 0.0)):.1f}s: {self.split}"
            self.index, self.steps_done, self.where = int(index), self.num_steps, "cached" if cached else "done"
            self._show(force=True)
            self.index, self.steps_done = int(index) + 1, 0

    def close(self) -> None:
        with _LOCK:
            self._show(force=True)
            self.bar.close()

    # ------------------------------------------------------------------ showing
    def eta(self) -> float | None:
        """Seconds left, or None before the first denoising step of a computed window."""
        left_after = max(0, self.total - self.index - 1)
        if self.window_seconds:  # from the windows' times, less what the current one has run
            per_window = sum(self.window_seconds) / len(self.window_seconds)
            in_window = max(0.0, per_window - (time.perf_counter() - self.t_window))
        elif self.step_seconds:  # before the first window ends: from the steps' times
            per_step = sum(self.step_seconds) / len(self.step_seconds)
            per_window = per_step * self.num_steps
            in_window = max(0.0, per_step * max(0, self.num_steps - self.steps_done)
                            - (time.perf_counter() - self.t_step))  # less what the current step has run
        else:
            return None
        return (in_window if self.index < self.total else 0.0) + per_window * left_after

    def _show(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last_refresh < self.every:
            return
        self.last_refresh = now
        frac = min(1.0, self.steps_done / self.num_steps) if self.index < self.total else 0.0
        self.bar.n = min(float(self.total), self.index + frac)
        eta = self.eta()
        parts = []
        if self.index < self.total:
            parts.append(f"window {self.index + 1}/{self.total} frames {self.window[0]}-{self.window[1]}: {self.where}")
        parts.append(f"ETA {fmt_seconds(eta)}" if eta is not None else "ETA after the first denoising step")
        if self.split:
            parts.append(self.split)
        self.bar.set_postfix_str("; ".join(parts), refresh=False)
        self.bar.refresh()

    def clear(self) -> None:
        if self.tty:
            self.bar.clear()

    def redraw(self) -> None:
        if self.tty:
            self.bar.refresh()


# ---------------------------------------------------------------------- for the flow and the task
@contextlib.contextmanager
def window_bar(total: int, num_steps: int, video: str):
    """The active bar over a run's windows in ``bar`` mode (else None)."""
    if _STATE["mode"] != "bar":
        yield None
        return
    bar = WindowBar(total, num_steps, video)
    _STATE["bar"] = bar
    try:
        yield bar
    finally:
        _STATE["bar"] = None
        bar.close()


def active_bar() -> WindowBar | None:
    return _STATE["bar"]


def window_callback(index: int, log: Callable[[str], None]) -> Callable[[dict[str, Any]], None] | None:
    """The sampler's ``progress`` callback for window ``index``: the active bar, or a log line
    (``log``) at most every :data:`LOG_EVERY` seconds; None in ``off`` mode."""
    if _STATE["mode"] == "off":
        return None
    bar = _STATE["bar"]
    if bar is not None:
        return bar.event
    last = [time.perf_counter()]

    def cb(ev: dict[str, Any]) -> None:
        now = time.perf_counter()
        if now - last[0] < LOG_EVERY:
            return
        last[0] = now
        it = f" iter {ev['iter']}/{ev['iters']}" if "iter" in ev else ""
        log(f"window {index}: step {ev.get('step')}/{ev.get('num_steps')} {ev.get('stage')}{it}, "
            f"{fmt_seconds(ev.get('elapsed', 0.0))} into the window")

    return cb


@contextlib.contextmanager
def heartbeat(stream=None, every: float = HEARTBEAT_EVERY):
    """While the body runs, a timestamped "still working: <phase>" line every ``every`` seconds
    when no bar is shown (in ``bar`` mode only)."""
    if _STATE["mode"] != "bar":
        yield
        return
    stream = sys.stderr if stream is None else stream
    stop = threading.Event()
    t0 = time.perf_counter()

    def beat() -> None:
        while not stop.wait(every):
            if _STATE["bar"] is None:
                with _LOCK:
                    print(f"{stamp()} | PROGRESS | still working: {_STATE['phase'] or 'running'} "
                          f"({fmt_seconds(time.perf_counter() - t0)} since the start)", file=stream, flush=True)

    th = threading.Thread(target=beat, name="depthsync-heartbeat", daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(timeout=2)
