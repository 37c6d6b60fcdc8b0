"""The ``video`` flow: decode -> (cameras) -> normals -> tracks -> windows in order -> stitch -> evaluate."""
from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from typing import Any

from depthsync_flows import tasks
from depthsync_flows.settings import RunSettings
from depthsync_storage import DepthStore
from depthsync_storage.redact import redact_url


def _fmt(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.1f}s"
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}m{s:02d}s" if m < 60 else f"{m // 60}h{m % 60:02d}m"


def input_name(source: str) -> str:
    return os.path.basename(os.path.normpath(source)) or source


def input_kind(source: str) -> str:
    """The input's kind as its reader names it (``video``, ``tum``, ``7scenes``, ``generic``,
    ``images``; empty for a URL), the ``kind`` attribute of its video group."""
    if "://" in source:
        return ""
    from depthsync_tasks.inputs.readers import input_kind as kind_of

    return kind_of(source)


_QUIET = logging.getLogger("depthsync.flows.probe")
_QUIET.addHandler(logging.NullHandler())
_QUIET.propagate = False


class _Plain:
    """The tasks' plain functions (``task.fn``) under the tasks' names."""

    def __getattr__(self, name: str):
        return getattr(tasks, name).fn


class Progress:
    """Elapsed time and an ETA over the window tasks (computed windows only set the pace)."""

    def __init__(self, total: int):
        self.total = total
        self.t0 = time.perf_counter()
        self.done = 0
        self.computed_seconds = 0.0
        self.computed = 0

    def step(self, seconds: float, cached: bool) -> str:
        self.done += 1
        if not cached:
            self.computed += 1
            self.computed_seconds += seconds
        left = self.total - self.done
        pace = self.computed_seconds / self.computed if self.computed else 0.0
        return f"elapsed {_fmt(time.perf_counter() - self.t0)}, ETA {_fmt(left * pace)}"


def run_video(
    source: str, settings: dict[str, Any], video_id: str | None = None, probe_only: bool = False,
    plain: bool = False,
) -> dict[str, Any]:
    """The body of the flow (inside a flow run: its tasks are Prefect task runs).

    ``probe_only``: call the tasks' plain functions inside ``tasks.probe()``, which answers only
    from the store and raises ``tasks.NotCached`` at the first result that is missing (how the
    command line finds, without starting Prefect, that a run is already complete).
    ``plain``: compute with the tasks' plain functions (``task.fn``), no Prefect task runs (the
    same results and store writes; for callers outside a flow run, e.g. worker processes).

    Outside probe mode the run holds the video's lock (``DepthStore.lock_video``: a lock file, on S3 a lease)
    from here to its last result: a second run of the same video waits for it (logging "waiting
    for process N") and then finds its results in the store; ``DEPTHSYNC_LOCK_TIMEOUT`` bounds
    the wait.
    """
    t_start = time.perf_counter()
    log = _QUIET if probe_only else tasks.log()
    s = RunSettings.from_dict(settings)
    source = os.path.abspath(source) if "://" not in source else source
    store = DepthStore.open(s.store)
    if video_id is None:
        video_id = store.claim_video(input_name(source), source, kind=input_kind(source))
    if probe_only:  # reads only: no lock
        return _run_claimed(source, settings, s, video_id, log, _Plain(), t_start)
    # one writer per video: a second run of it waits here (then finds its results in the store)
    with store.lock_video(video_id, timeout=lock_timeout(), on_wait=lambda line: log.info("%s", line)):
        return _run_claimed(source, settings, s, video_id, log, _Plain() if plain else tasks, t_start)


def lock_timeout() -> float | None:
    """How long a run waits for another run of the same video: ``DEPTHSYNC_LOCK_TIMEOUT`` seconds
    (unset: no limit; 0: stop at once with "video X is in use by process N since T")."""
    from depthsync_storage.lock import timeout_from_env

    return timeout_from_env()


def _run_claimed(source: str, settings: dict[str, Any], s: RunSettings, video_id: str, log, task_calls,
                 t_start: float) -> dict[str, Any]:
    from depthsync_tasks.method.windows import plan_windows, window_overlaps

    cfg = s.method()
    log.info("video %s: %s -> %s [%s; model %s, tracker %s, normals %s]", video_id, source, redact_url(s.store),
             cfg.summary(), s.model["name"], s.tracker["name"], s.normals["name"])
    done: list[tuple[str, bool]] = []

    from depthsync_flows import progress

    probing = log is _QUIET
    if not probing:
        progress.set_phase("decode")
    t = time.perf_counter()
    frames = task_calls.decode_frames(settings, source, video_id)
    done.append(("decode", frames["cached"]))
    log.info("progress: decode %s in %s", "cached" if frames["cached"] else "done", _fmt(time.perf_counter() - t))

    auto = tasks.default_cameras(s, frames)
    if auto is not None:  # known-cameras on a video without poses: its cameras by structure from motion
        s.cameras = auto
        settings = s.to_dict()
        log.info("cameras: the input has no camera poses: its cameras come from %s (choose with --cameras)",
                 auto["name"])
    why = tasks.anchor_poses_missing(cfg, frames, video_id, estimated=tasks.uses_cameras(s))
    if why:  # before any window: known-cameras anchoring on a video without cameras
        from depthsync_tasks.inputs import InputError

        raise InputError(why)
    cameras = None
    if tasks.uses_cameras(s):  # the camera precompute: once per decode and estimator, whatever the preset
        if not probing:
            progress.set_phase("cameras")
        t = time.perf_counter()
        cameras = task_calls.estimate_cameras(settings, video_id, frames)
        done.append(("cameras", cameras["cached"]))
        log.info("progress: cameras %s in %s", "cached" if cameras["cached"] else "done",
                 _fmt(time.perf_counter() - t))
        (log.warning if cameras.get("why") else log.info)("%s", tasks.cameras_summary(cameras))
    windows = plan_windows(frames["frames"], cfg.window.size, cfg.window.overlap)
    overlaps = window_overlaps(windows)
    log.info("plan: %d frames at %dx%d, %s of %d (overlap %d)", frames["frames"], frames["height"],
             frames["width"], plural(len(windows), "window"), cfg.window.size, cfg.window.overlap)
    if not probing:
        progress.set_phase("normals and tracks")

    t = time.perf_counter()
    normals = task_calls.estimate_normals(settings, video_id, frames)
    done.append(("normals", normals["cached"]))
    log.info("progress: normals %s in %s", "cached" if normals["cached"] else "done", _fmt(time.perf_counter() - t))

    tracks_set = tasks.tracks_key(s, frames, windows)
    reuse = tasks.incremental.run_reuse(s, video_id, frames, cameras is not None)  # keys that follow a growing input
    tracks_refs = []
    prog = Progress(len(windows))
    for i, w in enumerate(windows):
        t = time.perf_counter()
        ref = task_calls.track_window(settings, video_id, tracks_set, i, w, frames, source,
                                      **({"content": reuse.span(w)} if reuse.span(w) else {}))
        tracks_refs.append(ref)
        done.append(("tracks", ref["cached"]))
        log.info("progress: tracks %d/%d %s, %s", i + 1, len(windows), "cached" if ref["cached"] else "done",
                 prog.step(time.perf_counter() - t, ref["cached"]))

    windows_set = tasks.windows_key(s, frames, windows, tracks_set, normals, cameras)
    prev_key = None
    prog = Progress(len(windows))
    timings = []
    window_keys = []
    bar_ctx = (contextlib.nullcontext() if probing
               else progress.window_bar(len(windows), cfg.sampler.num_steps, video_id))
    with bar_ctx as bar:
        for i, (w, o) in enumerate(zip(windows, overlaps)):
            if bar is not None:
                bar.start_window(i, w)
            t = time.perf_counter()
            reuse.before(windows_set, i, w, prev_key)
            ref = task_calls.denoise(settings, video_id, windows_set, i, w, o, prev_key, tracks_refs[i], normals,
                                     frames, **({"cameras_ref": cameras} if cameras is not None else {}),
                                     **({"content": reuse.window(w)} if reuse.window(w) else {}))
            reuse.after(ref["cached"])
            if bar is not None:
                bar.end_window(i, ref["timing"], ref["cached"])
            prev_key = _after_window(log, prog, i, w, ref, windows, window_keys, timings, done, t)
    if not probing:
        progress.set_phase("stitch and evaluate")

    stitched = task_calls.stitch(settings, video_id, windows_set, [list(w) for w in windows], prev_key, frames,
                                 window_keys=window_keys, tracks_set=tracks_set)
    done.append(("stitch", stitched["cached"]))
    log.info("%s%s", reuse.line(), f"; stitch: {stitched['reused_frames']} frames reused"
             if stitched.get("reused_frames") else "")
    metrics: dict[str, Any] = {}
    metrics_raw: dict[str, Any] = {}
    if frames["has_gt"]:
        ev = task_calls.evaluate(settings, video_id, frames, stitched, [list(w) for w in windows], tracks_refs)
        done.append(("evaluate", ev["cached"]))
        metrics_raw = ev["metrics"]
        metrics = tasks.flatten_metrics(metrics_raw)
    seconds = time.perf_counter() - t_start
    computed = [name for name, c in done if not c]
    cached = [name for name, c in done if c]
    log.info("video %s: finished in %s; %d tasks computed, %d cached%s", video_id, _fmt(seconds), len(computed),
             len(cached), " (recomputed nothing)" if not computed else "")
    if cameras is not None and cameras.get("why"):  # the run's last line says the cameras failed it
        log.warning("%s", tasks.cameras_summary(cameras))
    return {
        "video": video_id,
        "source": source,
        "store": s.store,
        "frames": frames["frames"],
        "resolution": [frames["height"], frames["width"]],
        "windows": len(windows),
        "windows_reused": reuse.summary(),
        "status": "completed",
        "seconds": round(seconds, 3),
        "stitched": stitched["path"],
        "metrics": metrics,
        "computed": computed,
        "cached": cached,
        "timings": timings,
        "error": "",
        **({"cameras": {k: cameras[k] for k in ("estimator", "registered", "frames", "intrinsics_source", "why",
                                                "key")}} if cameras is not None else {}),
        # references for callers that build on the run (the benchmark stitches prefixes of it)
        "internals": {
            "frames_ref": frames, "windows": [list(w) for w in windows], "windows_set": windows_set,
            "window_keys": window_keys, "tracks_refs": tracks_refs, "space": stitched["space"],
            "metrics_raw": metrics_raw,
        },
    }


def _after_window(log, prog, i, w, ref, windows, window_keys, timings, done, t) -> str:
    """Record window ``i``'s result and log its line (time split, elapsed, ETA); its key."""
    window_keys.append(ref["key"])
    timings.append(ref["timing"])
    done.append(("window", ref["cached"]))
    tm = ref["timing"] or {}
    parts = ", ".join(f"{name} {tm.get(name, 0.0):.2f}s" for name in
                      ("denoiser", "vae", "scale_guidance", "geometry_guidance", "post"))
    log.info("progress: window %d/%d frames %d-%d %s (%s; total %.2fs), %s", i + 1, len(windows), w[0], w[1],
             "cached" if ref["cached"] else "done", parts, tm.get("total", 0.0),
             prog.step(time.perf_counter() - t, ref["cached"]))
    return ref["key"]


def plural(n: int, word: str) -> str:
    """``1 window``, ``3 windows``."""
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _video(source: str, settings: dict[str, Any], video_id: str | None = None, name: str = "run") -> dict[str, Any]:
    """Consistent depth for one video into the store (every step cached in the store)."""
    return run_video(source, settings, video_id)


_made = threading.Lock()


def __getattr__(name: str) -> Any:
    """``video_flow``, the ``video`` Prefect flow (the body above), made when first asked for: so importing
    this module (``run_video``, ``answer_from_store``) does not import Prefect."""
    if name != "video_flow":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    with _made:
        if "video_flow" not in globals():
            from prefect import flow

            from depthsync_flows import prefect_params

            prefect_params.install()
            made = flow(name="video", flow_run_name="video-{name}", validate_parameters=False)(_video)
            globals()["video_flow"] = made
    return globals()["video_flow"]


def answer_from_store(source: str, settings: dict[str, Any]) -> tuple[dict[str, Any], list[str]] | None:
    """The result of a run whose every task result is already complete in the store, with the
    "cached: <task> <key>" lines, read without starting Prefect; None when anything is missing.

    When something is missing while another process holds the video's lock (a second run of an
    input being processed), this waits for that run (logging "waiting for process N") and looks
    again, so the second run answers from the store and computes nothing."""
    found = _probe(source, settings)
    if found is None:
        # another run of this video may be writing it: wait for it, then look again
        s = RunSettings.from_dict(settings)
        store = DepthStore.open(s.store)
        src = os.path.abspath(source) if "://" not in source else source
        video_id = store.claim_video(input_name(src), src, kind=input_kind(src))
        if store.video_in_use(video_id):
            with store.lock_video(video_id, timeout=lock_timeout(), on_wait=_stderr_line):
                pass
            found = _probe(source, settings)
    return found


def _probe(source: str, settings: dict[str, Any]) -> tuple[dict[str, Any], list[str]] | None:
    try:
        with tasks.probe() as lines:
            result = run_video(source, settings, probe_only=True)
    except tasks.NotCached:
        return None
    result["answered_from_store"] = True
    return result, lines


def _stderr_line(msg: str) -> None:
    """A log line on stderr before any flow (and its logger) exists, in the command line's format."""
    import sys

    now = time.time()
    stamp = time.strftime("%H:%M:%S", time.localtime(now)) + f".{int(now % 1 * 1000):03d}"
    print(f"{stamp} | INFO    | depthsync - {msg}", file=sys.stderr, flush=True)
