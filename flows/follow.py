"""``depthsync run --follow FOLDER``: a folder that is still being written, processed as it grows.

Each time the folder holds the frames of one more whole window, the video is run on its first
frames up to that window's end (``max_frames``): with the incremental keys (``tasks.incremental``)
that run answers every earlier window from the store and computes only the new one, and its stitch
copies the frames that were final before. So every window is denoised once, as soon as its frames
exist, and the stored stitched result always holds every frame before the next window's overlap
in its final value (the disparity; the depth's floor follows the maximum over all frames, so the
depth of earlier frames may still change until the end).

Following ends when the folder has not grown for ``idle`` seconds, or when the ``marker`` file
exists; a last run on all the frames then computes the last (shorter) window and the stitch, which
equal those of a one-shot run of the whole folder. SIGINT or SIGTERM stop it at once (the command
line's exit status 130); every finished window is in the store and a rerun, with ``--follow`` or
without, goes on from there.

A frame counts once the input reads (the reader's own checks: depth frames and pose lines as many
as the colour frames) and every frame's header is complete (a PNG to its IEND trailer): a writer
that is half way through a frame is waited for. Folders only (the frame folder kinds of
``depthsync_tasks.inputs``); a growing video file is not followed.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

#: seconds between two looks at the folder
POLL = 0.2
#: seconds before each further look when the folder reads as inconsistent (a writer between two files)
LOOK_AGAIN = (0.013, 0.029, 0.047)


@dataclass
class Step:
    """One run of the loop: the frames it ran on, when, and what it computed."""

    frames: int
    started: float
    seconds: float
    windows: int
    computed_windows: int
    final_frames: int
    last: bool = False


@dataclass
class FollowResult:
    result: dict[str, Any]
    steps: list[Step] = field(default_factory=list)
    ended_by: str = ""


def available(source: str, stride: int = 1, max_frames: int | None = None) -> int:
    """How many frames of the folder can be read now (0 while it reads as no input or an inconsistent one:
    a writer between a colour frame and its depth or pose)."""
    from depthsync_tasks.inputs import InputError, open_input
    from depthsync_tasks.inputs.readers import check_input

    # a writer between a colour frame and its depth reads as inconsistent for a moment: look again a few times
    # at short, uneven gaps, so that a look every POLL seconds cannot lock onto the writer's own period
    for gap in LOOK_AGAIN + (None,):
        try:
            n = open_input(source, stride=stride, max_frames=max_frames, lazy=True).num_frames
            check_input(source, stride=stride, max_frames=n)  # every frame's header complete
            return int(n)
        except (InputError, OSError, ValueError):
            if gap is None:
                return 0
            time.sleep(gap)
    return 0


def whole_windows_end(n: int, size: int, overlap: int) -> int:
    """The end of the last whole window among ``n`` frames (0 when fewer than one window): windows of
    ``size`` start every ``size - overlap`` frames, and a video cut there plans exactly those windows."""
    if n < size:
        return 0
    stride = size - overlap
    return (n - size) // stride * stride + size


def final_frames(frames: int, size: int, overlap: int, last: bool) -> int:
    """Frames of a run on ``frames`` frames whose stitched values no later frame changes."""
    if last:
        return frames
    return max(0, frames - overlap)


def follow(source: str, settings: dict[str, Any], idle: float = 10.0, marker: str | None = None,
           on_step: Callable[[Step, dict[str, Any]], None] | None = None, poll: float = POLL) -> FollowResult:
    """Follow the folder ``source`` (see the module); ``on_step`` is called after every run."""
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.video import run_video

    s = RunSettings.from_dict(settings)
    cfg = s.method()
    size, overlap = int(cfg.window.size), int(cfg.window.overlap)
    cap = s.max_frames
    marker_path = None
    if marker:
        marker_path = marker if os.path.isabs(marker) else os.path.join(source, marker)
    out = FollowResult(result={})
    done_to = 0  # frames run on so far
    seen, last_growth = -1, time.monotonic()

    def run(frames: int | None, last: bool) -> bool:
        from depthsync_tasks.inputs import InputError

        t0 = time.monotonic()
        try:
            r = run_video(source, {**settings, "max_frames": frames}, plain=True)
        except InputError:
            if last:
                raise
            return False  # the writer moved on between two listings (colour and depth out of step): again
        step = Step(frames=int(r["frames"]), started=t0, seconds=time.monotonic() - t0, windows=int(r["windows"]),
                    computed_windows=r["computed"].count("window"),
                    final_frames=final_frames(int(r["frames"]), size, overlap, last), last=last)
        out.steps.append(step)
        out.result = r
        if on_step is not None:
            on_step(step, r)
        return True

    while True:
        n = available(source, s.stride, cap)
        now = time.monotonic()
        if n != seen:
            seen, last_growth = n, now
        target = whole_windows_end(n, size, overlap)
        if cap is not None and n >= cap:
            out.ended_by = f"the frame cap ({cap} frames)"
            break
        if marker_path is not None and os.path.exists(marker_path):
            out.ended_by = f"the marker {marker_path}"
            break
        if target > done_to:
            if run(target, last=False):
                done_to = target
            else:
                time.sleep(poll)
            continue
        if now - last_growth >= idle:  # with no frame at all: the error below
            out.ended_by = f"no new frame for {idle:g}s"
            break
        time.sleep(poll)
    n = available(source, s.stride, cap)
    if n == 0:
        from depthsync_tasks.inputs import InputError

        raise InputError(f"{source}: no readable frames when following ended ({out.ended_by}); expected a folder "
                         "of frames (see docs/usage.md#inputs)")
    run(cap, last=True)  # the run's own frame cap (none: every frame), as a one-shot run asks: the same decode
    return out


def check_folder(source: str) -> None:
    """``--follow``'s input: a folder (it may hold no frame yet), else an :class:`InputError`."""
    from depthsync_tasks.inputs import InputError

    if not os.path.isdir(source):
        raise InputError(f"{source}: --follow reads a folder that is being written; expected a folder (a video file "
                         "or a pipe is not followed: run it once it is written)")


def run_following(source: str, settings: dict[str, Any], idle: float, marker: str | None,
                  live: Any = None) -> dict[str, Any]:
    """The command line's ``run --follow``: one log line per run, the last run's result with ``follow``
    (the runs, how following ended); ``live`` (a ``follow_export.LiveExport``) appends each run's final
    frames to its files."""
    from depthsync_flows.cli.common import stderr_log

    stderr_log(f"follow: {source}: a run each time a window's frames are there; ends after {idle:g}s without a new "
               f"frame{f' or when {marker} exists' if marker else ''} (Ctrl-C or SIGTERM stop it; a rerun goes on)")

    if live is not None:
        live.say = stderr_log

    def on_step(step: Step, r: dict[str, Any]) -> None:
        stderr_log(step_line(step))
        if live is not None:
            live.step(step, r)

    try:
        got = follow(source, settings, idle=idle, marker=marker, on_step=on_step)
    finally:
        if live is not None:
            live.close()
    stderr_log(f"follow: ended by {got.ended_by}, {len(got.steps)} runs")
    return {**got.result, "follow": {"ended_by": got.ended_by, "runs": [
        {"frames": st.frames, "seconds": round(st.seconds, 3), "computed_windows": st.computed_windows,
         "final_frames": st.final_frames} for st in got.steps]}}


def step_line(step: Step) -> str:
    """``follow: 26 frames, 4 windows (1 computed) in 3.2s; frames 0-24 final``."""
    what = ("all frames" if step.last else f"frames 0-{step.final_frames - 1} final" if step.final_frames
            else "none final")
    return (f"follow: {step.frames} frames, {step.windows} windows ({step.computed_windows} computed) in "
            f"{step.seconds:.1f}s; {what}")
