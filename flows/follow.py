"""``depthsync run --follow INPUT``: a folder (or a video file) that is still being written, processed as it
grows.

Each time the folder holds the frames of one more whole window, the video is run on its first
frames up to that window's end (``max_frames``): with the incremental keys (``tasks.incremental``)
that run answers every earlier window from the store and computes only the new one, and its stitch
copies the frames that were final before. So every window is denoised once, as soon as its frames
exist, and the stored stitched result always holds every frame before the next window's overlap
in its final value (the disparity; the depth's floor follows the maximum over all frames, so the
depth of earlier frames may still change until the end).

Following ends when the folder has not grown for ``idle`` seconds (a video file: neither its frames
nor its size), or when the ``marker`` file exists; a last run on all the frames then computes the last
(shorter) window and the stitch, which equal those of a one-shot run of the whole folder. SIGINT or
SIGTERM stop it at once (the command line's exit status 130); every finished window is in the store
and a rerun, with ``--follow`` or without, goes on from there.

A frame counts once the input reads (the reader's own checks: depth frames and pose lines as many
as the colour frames) and every frame's header is complete (a PNG to its IEND trailer): a writer
that is half way through a frame is waited for. The frame folder kinds of ``depthsync_tasks.inputs``,
and a video file that is read while it grows: a fragmented mp4 (``moof`` fragments, or ``mvex`` in
its ``moov``) or a Matroska file (mkv, or webm: VP8/VP9 in Matroska), whose frames count once the
container holds :data:`VIDEO_MARGIN` packets after them (a frame may need later packets: reordered
B-frames, a VP8/VP9 alt-ref frame); the decoded frames of the file so far
are those of the finished file, so the keys and results are as for a folder. A plain mp4 or mov (its
``moov`` index is written at the end), an avi (its index too) are refused in one line, and so is a named
pipe (each run reads the input from its first frame again) unless it is copied into a file that is followed
(``--copy-to FILE``, :func:`follow_pipe`).
"""
from __future__ import annotations

import os
import threading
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


#: packets of a growing video file not counted yet: the frames before them decode as in the finished file
VIDEO_MARGIN = 8
#: video files that can be followed (an mp4 or mov only when fragmented: :func:`not_followable`)
FOLLOWED_VIDEOS = (".mp4", ".m4v", ".mov", ".mkv", ".webm")
#: Matroska files: their clusters are readable as they are written
MATROSKA = (".mkv", ".webm")


def available(source: str, stride: int = 1, max_frames: int | None = None, final: bool = False) -> int:
    """How many frames of the folder can be read now (0 while it reads as no input or an inconsistent one:
    a writer between a colour frame and its depth or pose); of a video file, the frames before its last
    :data:`VIDEO_MARGIN` packets (all of them when ``final``)."""
    from depthsync_tasks.inputs import InputError, open_input
    from depthsync_tasks.inputs.readers import check_input

    if os.path.isfile(source):
        return video_available(source, stride, max_frames, final)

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


def video_available(source: str, stride: int, max_frames: int | None, final: bool) -> int:
    """:func:`available` of a growing video file: its packets demuxed now (none while it cannot be opened yet),
    less :data:`VIDEO_MARGIN` unless ``final``, every ``stride``-th, at most ``max_frames``; an
    :class:`InputError` once the file shows it cannot be followed (:func:`not_followable`)."""
    from pathlib import Path

    from depthsync_tasks.inputs import InputError
    from depthsync_tasks.inputs.video import probe_video

    why = not_followable(source)
    if why:
        raise InputError(f"{source}: {why}; {FOLLOWED}")
    try:
        _, packets = probe_video(Path(source))
    except InputError:
        return 0
    n = packets if final else max(0, packets - VIDEO_MARGIN)
    n = (n + stride - 1) // stride
    return n if max_frames is None else min(n, int(max_frames))


FOLLOWED = ("expected a folder being written, or a fragmented mp4 (ffmpeg -movflags frag_keyframe+empty_moov), "
            "mkv or webm file being written")


def not_followable(path: str) -> str | None:
    """Why the video file ``path`` cannot be read while it grows, or None (also while it is too short to say)."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".avi":
        return "an avi cannot be followed: its index is written at its end"
    if suffix not in FOLLOWED_VIDEOS:
        return "not a video file that can be read while it grows"
    if suffix in MATROSKA:
        return None
    if mp4_fragmented(path) is False:
        return ("a plain mp4 cannot be followed: its index (moov) describes every frame and is written once "
                "they are all there (run it without --follow once it is written)")
    return None


def mp4_fragmented(path: str) -> bool | None:
    """Whether an mp4/mov file is fragmented (a ``moof`` box, or ``mvex`` in its ``moov``): False for a plain one
    (a ``moov`` without ``mvex``, or the frames' ``mdat`` before any ``moov``), None while it holds too little
    to say."""
    try:
        total = os.path.getsize(path)
        with open(path, "rb") as f:
            pos = 0
            while pos + 8 <= total:
                f.seek(pos)
                head = f.read(16)
                size, kind = int.from_bytes(head[:4], "big"), head[4:8]
                body = 8
                if size == 1 and len(head) >= 16:
                    size, body = int.from_bytes(head[8:16], "big"), 16
                elif size == 0:
                    size = total - pos
                if kind == b"moof":
                    return True
                if kind == b"moov":
                    child, end = pos + body, min(total, pos + size)
                    while child + 8 <= end:
                        f.seek(child)
                        h = f.read(8)
                        csize = int.from_bytes(h[:4], "big")
                        if h[4:8] == b"mvex":
                            return True
                        if csize < 8:
                            break
                        child += csize
                    return False if pos + size <= total else None
                if kind == b"mdat":
                    return False
                if size < 8:
                    return None
                pos += size
    except OSError:
        return None
    return None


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
           on_step: Callable[[Step, dict[str, Any]], None] | None = None, poll: float = POLL,
           until: Callable[[], str | None] | None = None, video_id: str | None = None,
           last_source: Callable[[], str] | None = None) -> FollowResult:
    """Follow the folder or video file ``source`` (see the module); ``on_step`` is called after every run.

    ``until``: also ends following once it returns a reason (a pipe's copy: the pipe ended); ``video_id``: the
    store's video group every run writes (else the one of ``source``); ``last_source``: called when following
    ends, the path the last run reads (a pipe's copy under its final name)."""
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.video import run_video

    s = RunSettings.from_dict(settings)
    cfg = s.method()
    size, overlap = int(cfg.window.size), int(cfg.window.overlap)
    cap = s.max_frames
    marker_path = None
    if marker:
        here = source if os.path.isdir(source) else os.path.dirname(source)  # a video file: its folder
        marker_path = marker if os.path.isabs(marker) else os.path.join(here, marker)
    out = FollowResult(result={})
    done_to = 0  # frames run on so far
    seen, last_growth = None, time.monotonic()

    def run(frames: int | None, last: bool) -> bool:
        from depthsync_tasks.inputs import InputError

        t0 = time.monotonic()
        try:
            r = run_video(source, {**settings, "max_frames": frames}, video_id=video_id, plain=True)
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
        mark = (n, size_of(source))  # a video file that grows counts before its next frame does (the margin)
        if mark != seen:
            seen, last_growth = mark, now
        target = whole_windows_end(n, size, overlap)
        if cap is not None and n >= cap:
            out.ended_by = f"the frame cap ({cap} frames)"
            break
        if marker_path is not None and os.path.exists(marker_path):
            out.ended_by = f"the marker {marker_path}"
            break
        why = until() if until is not None else None
        if why:
            out.ended_by = why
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
    if last_source is not None:
        source = last_source()
    n = available(source, s.stride, cap, final=True)
    if n == 0:
        from depthsync_tasks.inputs import InputError

        raise InputError(f"{source}: no readable frames when following ended ({out.ended_by}); expected a folder "
                         "of frames or a video (see docs/usage.md#inputs)")
    run(cap, last=True)  # the run's own frame cap (none: every frame), as a one-shot run asks: the same decode
    return out


def size_of(source: str) -> int | None:
    """A video file's size now (None for a folder, or a file not there yet)."""
    try:
        return os.path.getsize(source) if os.path.isfile(source) else None
    except OSError:
        return None


def check_folder(source: str) -> None:
    """``--follow``'s input: a folder (it may hold no frame yet) or a video file that can be read while it
    grows (:func:`not_followable`; it may hold no frame yet), else an :class:`InputError`."""
    import stat

    from depthsync_tasks.inputs import InputError

    if os.path.isdir(source):
        return
    if os.path.exists(source) and stat.S_ISFIFO(os.stat(source).st_mode):
        raise InputError(f"{source}: a named pipe is followed through a copy that can be read again: add --copy-to "
                         f"FILE.mkv (or .webm, or a fragmented .mp4, as the pipe's container is); {FOLLOWED}")
    if not os.path.isfile(source) or os.path.splitext(source)[1].lower() not in FOLLOWED_VIDEOS + (".avi",):
        raise InputError(f"{source}: --follow reads a folder that is being written or a video file that grows; "
                         f"{FOLLOWED}")
    why = not_followable(source)
    if why:
        raise InputError(f"{source}: {why}; {FOLLOWED}")


def is_pipe(path: str) -> bool:
    import stat

    try:
        return stat.S_ISFIFO(os.stat(path).st_mode)
    except OSError:
        return False


def partial_name(copy_to: str) -> str:
    """Where a pipe's copy is written until the pipe ends: ``capture.mkv`` -> ``capture.partial.mkv`` (its
    container's suffix kept, which is what the follow reads it by)."""
    stem, suffix = os.path.splitext(copy_to)
    return f"{stem}.partial{suffix}"


def check_pipe_copy(pipe: str, copy_to: str) -> None:
    """``--follow PIPE --copy-to FILE``'s arguments, else an :class:`InputError` in one line: PIPE a named pipe,
    FILE a new file of a container that can be read while it grows, in a folder that exists."""
    from depthsync_tasks.inputs import InputError

    if not is_pipe(pipe):
        raise InputError(f"{pipe}: --copy-to copies a named pipe into a file; expected a named pipe (mkfifo), or "
                         "no --copy-to for a folder or video file")
    suffix = os.path.splitext(copy_to)[1].lower()
    if suffix not in FOLLOWED_VIDEOS:
        raise InputError(f"--copy-to {copy_to}: expected a file name ending {', '.join(FOLLOWED_VIDEOS)} (the "
                         "container the pipe carries: ffmpeg ... -f matroska for .mkv, -f webm for .webm)")
    if os.path.exists(copy_to):
        raise InputError(f"--copy-to {copy_to}: the file exists (a finished copy: run it without --follow); "
                         "expected a new file name")
    folder = os.path.dirname(os.path.abspath(copy_to))
    if not os.path.isdir(folder):
        raise InputError(f"--copy-to {copy_to}: its folder {folder} does not exist")


class PipeCopy(threading.Thread):
    """Copies the named pipe ``pipe`` into the file ``path`` (created empty before), each read written through at
    once, so that a follow of ``path`` sees it grow, until the pipe's writer closes it (``eof``) or
    :meth:`stop`; ``ended`` is set then, and ``error`` says why a read or write failed. The copy is fsynced
    when it ends."""

    def __init__(self, pipe: str, path: str):
        super().__init__(daemon=True, name="depthsync-pipe-copy")
        self.pipe, self.path = pipe, path
        self.ended, self.opened, self._halt = threading.Event(), threading.Event(), threading.Event()
        self.eof, self.error, self.bytes = False, "", 0

    def run(self) -> None:
        import select

        src = out = None
        try:
            out = os.open(self.path, os.O_WRONLY | os.O_APPEND)
            src = os.open(self.pipe, os.O_RDONLY)  # waits for the pipe's writer
            self.opened.set()
            while not self._halt.is_set():
                if not select.select([src], [], [], 0.2)[0]:
                    continue
                data = os.read(src, 1 << 20)
                if not data:
                    self.eof = True
                    break
                view = memoryview(data)
                while view:
                    view = view[os.write(out, view):]
                self.bytes += len(data)
            os.fsync(out)
        except OSError as exc:
            self.error = f"{exc.strerror or exc} ({exc.filename or self.pipe})"
        finally:
            for fd in (src, out):
                if fd is not None:
                    os.close(fd)
            self.ended.set()

    def stop(self, timeout: float = 5.0) -> None:
        """End the copy (a writer still writing then gets SIGPIPE) and wait for it."""
        self._halt.set()
        if not self.opened.is_set():  # still waiting for a writer: be one, so that its open returns
            try:
                os.close(os.open(self.pipe, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
        self.join(timeout)


def follow_pipe(pipe: str, copy_to: str, settings: dict[str, Any],
                on_step: Callable[[Step, dict[str, Any]], None] | None = None,
                say: Callable[[str], None] = lambda line: None, poll: float = POLL) -> FollowResult:
    """``--follow PIPE --copy-to FILE``: the pipe copied into ``partial_name(FILE)`` while that copy is followed
    as a growing video file; when the pipe's writer closes it the copy is renamed ``FILE`` and the last run
    reads it there. Following ends with the pipe (or the frame cap), not after an idle time (a pipe's writer
    may pause) nor on a marker file. Every run writes the video group of ``FILE`` (claimed first), so a later
    ``depthsync run FILE`` finds the whole result. A stopped run (SIGINT, SIGTERM) keeps the partial copy, which
    holds every byte the pipe gave; rerun the same command and it runs that copy's frames (the pipe cannot give
    them again) without reading the pipe, then renames it ``FILE``."""
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.video import input_name
    from depthsync_storage import DepthStore
    from depthsync_tasks.inputs import InputError

    copy_to = os.path.abspath(copy_to)
    partial = partial_name(copy_to)
    video_id = DepthStore.open(RunSettings.from_dict(settings).store).claim_video(input_name(copy_to), copy_to,
                                                                                  kind="video")

    def finished_copy() -> str:
        os.replace(partial, copy_to)
        try:  # the new name on the disk too
            fd = os.open(os.path.dirname(copy_to), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:
            pass
        return copy_to

    if os.path.exists(partial):  # left by a run that was stopped: its frames are only there now
        say(f"follow: {partial} is the copy a stopped run left; running its frames (the pipe cannot give them "
            f"again), then it becomes {copy_to}; the pipe is not read (a new capture: another --copy-to)")
        return follow(partial, settings, idle=float("inf"), on_step=on_step, poll=poll,
                      until=lambda: "the copy of a stopped run", video_id=video_id, last_source=finished_copy)
    with open(partial, "xb"):
        pass
    copier = PipeCopy(pipe, partial)
    copier.start()

    def ended() -> str | None:
        if not copier.ended.is_set():
            return None
        return f"the pipe's error: {copier.error}" if copier.error else "the end of the pipe"

    def last() -> str:
        copier.stop()
        if copier.error:
            raise InputError(f"{pipe}: copying it into {partial} failed: {copier.error} (the copy so far is kept)")
        if copier.bytes == 0:
            os.remove(partial)
            raise InputError(f"{pipe}: the pipe ended before any byte came; expected a video stream written into "
                             f"it (ffmpeg ... -f matroska {pipe})")
        return finished_copy()

    try:
        return follow(partial, settings, idle=float("inf"), on_step=on_step, poll=poll, until=ended,
                      video_id=video_id, last_source=last)
    finally:
        copier.stop()  # on SIGINT or SIGTERM: the copy so far stays under its partial name


def run_following(source: str, settings: dict[str, Any], idle: float, marker: str | None,
                  live: Any = None, copy_to: str | None = None) -> dict[str, Any]:
    """The command line's ``run --follow``: one log line per run, the last run's result with ``follow``
    (the runs, how following ended); ``live`` (a ``follow_export.LiveExport``) appends each run's final
    frames to its files; ``copy_to``: ``source`` is a named pipe copied into that file (:func:`follow_pipe`)."""
    from depthsync_flows.cli.common import stderr_log

    if copy_to is not None:
        stderr_log(f"follow: {source}: copied into {partial_name(os.path.abspath(copy_to))} (renamed {copy_to} when "
                   "the pipe ends), a run each time a window's frames are there; ends when the pipe's writer closes "
                   "it (Ctrl-C or SIGTERM stop it and keep the copy; the same command again runs the copy)")
    else:
        stderr_log(f"follow: {source}: a run each time a window's frames are there; ends after {idle:g}s without a "
                   f"new frame{f' or when {marker} exists' if marker else ''} (Ctrl-C or SIGTERM stop it; a rerun "
                   "goes on)")

    if live is not None:
        live.say = stderr_log

    def on_step(step: Step, r: dict[str, Any]) -> None:
        stderr_log(step_line(step))
        if live is not None:
            live.step(step, r)

    try:
        if copy_to is not None:
            got = follow_pipe(source, copy_to, settings, on_step=on_step, say=stderr_log)
        else:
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
