"""Video files (``.mp4 .mov .avi .mkv .webm .m4v``): decoded with PyAV, falling back to OpenCV.
"""
from __future__ import annotations

import logging
import os
import threading
from pathlib import Path
from typing import Iterator

import numpy as np

from depthsync_tasks.inputs.base import EXPECTED_INPUT, InputError, VideoInput
from depthsync_tasks.inputs.lazy import LazyFrames

_log = logging.getLogger("depthsync.inputs")


def _stated_frames(stream, container=None) -> int | None:
    """The frame count the container states (its index, else duration x frame rate), or None."""
    try:
        if stream.frames and stream.frames > 0:
            return int(stream.frames)
        rate = float(stream.average_rate) if stream.average_rate else None
        if rate and stream.duration and stream.time_base:
            return int(round(float(stream.duration * stream.time_base) * rate))
        if rate and container is not None and container.duration:
            return int(round(container.duration / 1_000_000 * rate))
    except Exception:  # pragma: no cover - odd containers state nothing usable
        return None
    return None


def truncation_message(path: Path, stated: int, got: int) -> str:
    return (f"{path}: the container states {stated} frames but decoding ended after {got} "
            "(truncated or damaged file)")


def truncated(path: Path, stated: int | None, got: int, strict: bool, log: bool = True) -> str | None:
    """The warning for a video that ended early (logged unless ``log`` is false), or
    :class:`InputError` when ``strict``."""
    if stated is None or got >= stated:
        return None
    msg = truncation_message(path, stated, got)
    if strict:
        raise InputError(f"{msg}; --strict makes this an error")
    if log:
        _log.warning("depthsync: warning: %s", msg)
    return msg


def probe_video(path: Path) -> tuple[int | None, int]:
    """Cheap truncation check without decoding: the frame count the container states and the
    number of video packets that can actually be read (demuxing only)."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise InputError(f"{path}: the file has no video stream; expected {EXPECTED_INPUT}")
            stream = container.streams.video[0]
            stated = _stated_frames(stream, container)
            got = 0
            try:
                for packet in container.demux(stream):
                    if packet.size:
                        got += 1
            except av.error.FFmpegError:
                pass
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{path}: unreadable, corrupt or empty video ({type(exc).__name__}: {exc}); "
                         "expected a video with at least one frame") from None
    return stated, got


def presentation_times(path: Path, stride: int = 1, max_frames: int | None = None) -> np.ndarray | None:
    """The kept frames' presentation times in seconds (float64, the container's clock: packet pts x
    time base, in presentation order), demuxed without decoding; None when the container gives no
    time for a packet or PyAV cannot read it."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                return None
            stream = container.streams.video[0]
            tb = stream.time_base
            pts = []
            for packet in container.demux(stream):
                if packet.size:
                    if packet.pts is None or tb is None:
                        return None
                    pts.append(packet.pts)
    except Exception:  # noqa: BLE001 - no times is an answer (the frames still decode)
        return None
    t = np.sort(np.asarray(pts, np.float64)) * float(tb)
    t = t[::stride]
    return t[:max_frames] if max_frames is not None else t


# ----------------------------------------------------------------------------------------------
# readers
# ----------------------------------------------------------------------------------------------
def quarter_turns(rotation: float | None) -> int:
    """``rotation``, an angle in degrees counter-clockwise (PyAV's ``VideoFrame.rotation``, the container's
    display matrix; a phone's portrait video is stored landscape with -90 or 90), as quarter turns 0..3."""
    return int(round(float(rotation or 0) / 90.0)) % 4


def upright(frame: np.ndarray, turns: int) -> np.ndarray:
    """A decoded frame as it is meant to be shown: turned counter-clockwise by ``turns`` quarter turns
    (:func:`quarter_turns`), as FFmpeg's and OpenCV's players show it (OpenCV's decoder, the fallback
    below, turns it the same way itself)."""
    return np.ascontiguousarray(np.rot90(frame, turns)) if turns else frame


def iter_video(path: Path, stride: int, max_frames: int | None, status: dict | None = None) -> Iterator[np.ndarray]:
    """The kept frames of a video (every ``stride``-th, at most ``max_frames``), RGB uint8
    ``[H,W,3]`` upright (turned by the container's display rotation, :func:`upright`), decoded one at a
    time: PyAV, or OpenCV when PyAV gives no frame at all.

    ``status`` (filled as decoding goes): ``fps``, ``stated`` (the container's frame count),
    ``decoded`` (frames decoded, kept or not), ``complete`` (decoding ran to the end of the
    stream, not stopped by ``max_frames``), ``error`` (what ended PyAV early, or None) and ``turns``
    (the quarter turns the last frame was given by :func:`upright`).
    """
    st = status if status is not None else {}
    st.update({"fps": 30.0, "stated": None, "decoded": 0, "complete": False, "error": None, "turns": 0})
    kept = 0
    try:
        import av

        with av.open(str(path)) as container:
            streams = container.streams.video
            if not streams:
                raise InputError(f"{path}: the file has no video stream; expected {EXPECTED_INPUT}")
            stream = streams[0]
            if stream.average_rate:
                st["fps"] = float(stream.average_rate)
            st["stated"] = _stated_frames(stream, container)
            st["complete"] = True
            try:
                for k, frame in enumerate(container.decode(stream)):
                    st["decoded"] = k + 1
                    if k % stride == 0:
                        kept += 1
                        st["turns"] = quarter_turns(getattr(frame, "rotation", 0))
                        yield upright(frame.to_ndarray(format="rgb24"), st["turns"])
                        if max_frames is not None and kept >= max_frames:
                            st["complete"] = False  # stopped on purpose: nothing to compare
                            return
            except av.error.FFmpegError:
                if not kept:
                    raise  # nothing decoded: let OpenCV try
    except InputError:
        raise
    except Exception as exc:  # PyAV failed
        st["error"] = exc
        if kept:  # frames already handed out: the stream ends here
            _log.warning("depthsync: warning: %s: decoding stopped after %d frames (%s: %s)", path, kept,
                         type(exc).__name__, exc)
            return
    if kept:
        return
    import cv2

    cap = cv2.VideoCapture(str(path))  # PyAV gave nothing: try OpenCV's decoders
    try:
        if cap.isOpened():
            st["fps"] = float(cap.get(cv2.CAP_PROP_FPS) or st["fps"]) or st["fps"]
            if cap.get(cv2.CAP_PROP_ORIENTATION_AUTO):  # OpenCV turns the frames itself: record how far
                st["turns"] = quarter_turns(-float(cap.get(cv2.CAP_PROP_ORIENTATION_META) or 0))
            k = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                if k % stride == 0:
                    kept += 1
                    yield frame[..., ::-1].copy()
                    if max_frames is not None and kept >= max_frames:
                        break
                k += 1
    finally:
        cap.release()
    if not kept:
        error = st["error"]
        why = f" ({type(error).__name__}: {error})" if error is not None else " (no frames decoded)"
        raise InputError(f"{path}: unreadable, corrupt or empty video{why}; expected a video with at least one frame")


class VideoFrames(LazyFrames):
    """A video file's frames (every ``stride``-th, at most ``max_frames``), decoded in order.

    ``count`` before decoding is the container's packet count (after stride and cap); a pass that
    decodes fewer sets :attr:`decoded` and :attr:`warning` (the truncation message, logged once).
    :meth:`chunks` decodes the file once. Reading a range goes on from where the last read of this
    file stopped (:class:`_Cursor`): ranges read in order (the tracks task's windows, each
    overlapping the one before) decode the file once in all; a range before that decodes from the start.
    """

    def __init__(self, path: Path, stride: int, max_frames: int | None, strict: bool, count: int,
                 frame_shape: tuple[int, ...], stated: int | None):
        super().__init__(count, frame_shape, np.uint8, self._range)
        self.path, self.stride, self.max_frames, self.strict, self.stated = path, stride, max_frames, strict, stated
        self.decoded: int | None = None
        self.warning: str | None = None

    def _range(self, a: int, b: int) -> np.ndarray:
        if a == 0 and b >= self.count:  # the whole video: a full pass (it sets decoded and warning)
            return self._range_from_start(a, b)
        with _CURSOR_LOCK:
            cursor = _cursor_for(self)
            try:
                return cursor.read(a, b)
            except BaseException:  # a failed read leaves nothing to go on from
                _forget(cursor)
                raise

    def _range_from_start(self, a: int, b: int) -> np.ndarray:
        out = []
        for start, chunk in self.chunks(max(1, b - a)):
            if start + len(chunk) > a:
                out.append(chunk[max(0, a - start):b - start])
            if start + len(chunk) >= b:
                break
        return np.concatenate(out) if out else np.zeros((0,) + self.frame_shape, np.uint8)

    def chunks(self, size: int) -> Iterator[tuple[int, np.ndarray]]:
        if size < 1:
            raise ValueError(f"chunk size must be >= 1, got {size}")
        buf: list[np.ndarray] = []
        start = kept = 0
        status: dict = {}
        for frame in iter_video(self.path, self.stride, self.max_frames, status):
            if frame.shape != self.frame_shape:
                raise InputError(f"{self.path}: frame {kept} has size {frame.shape[:2]}, expected "
                                 f"{self.frame_shape[:2]} like the first frame")
            buf.append(frame)
            kept += 1
            if len(buf) == size:
                yield start, np.stack(buf)
                start, buf = start + len(buf), []
        if buf:
            yield start, np.stack(buf)
        first_pass = self.decoded is None
        self.decoded = kept
        if status.get("complete") and status.get("error") is None:
            self.warning = truncated(self.path, self.stated, status["decoded"], self.strict, log=first_pass)


class _Cursor:
    """A decoder of one video file left where the last range read stopped, with that range's frames
    (``tail``), so that the next range, which starts inside it or right after it, decodes only its new
    frames. One per process (:func:`_cursor_for`): the last file read; dropped at the end of the file."""

    def __init__(self, frames: VideoFrames, ident: tuple):
        self.ident, self.frames = ident, frames
        self.gen = iter_video(frames.path, frames.stride, frames.max_frames)
        self.next = 0  # index of the frame the decoder gives next
        self.tail: list[np.ndarray] = []  # frames next - len(tail) .. next - 1

    def read(self, a: int, b: int) -> np.ndarray:
        if a < self.next - len(self.tail):  # before what is kept: decode from the start again
            self.__init__(self.frames, self.ident)
        start = self.next - len(self.tail)
        shape = self.frames.frame_shape
        if b <= self.next:  # all among the kept frames (a >= start here)
            return np.stack(self.tail[a - start:b - start]) if b > a else np.zeros((0,) + shape, np.uint8)
        got = self.tail[max(0, a - start):]  # frames a .. next - 1 of those kept
        while self.next < b:
            frame = next(self.gen, None)
            if frame is None:
                break
            if frame.shape != shape:
                raise InputError(f"{self.frames.path}: frame {self.next} has size {frame.shape[:2]}, expected "
                                 f"{shape[:2]} like the first frame")
            if self.next >= a:
                got.append(frame)
            self.next += 1
        self.tail = got  # frames max(a, ...) .. next - 1: the next range (overlapping this one) starts in it
        if self.next < b or b >= self.frames.count:  # the end of the file: nothing to go on from
            _forget(self)
        return np.stack(got) if got else np.zeros((0,) + shape, np.uint8)


_CURSOR_LOCK = threading.Lock()
_CURSOR: list[_Cursor] = []


def _cursor_for(frames: VideoFrames) -> _Cursor:
    """The process's cursor on ``frames``' file (same file, size, modification time, stride and cap),
    else a new one in its place."""
    st = os.stat(frames.path)
    ident = (os.path.realpath(frames.path), st.st_size, st.st_mtime_ns, frames.stride, frames.max_frames,
             frames.frame_shape)
    if not _CURSOR or _CURSOR[0].ident != ident:
        _CURSOR[:] = [_Cursor(frames, ident)]
    return _CURSOR[0]


def _forget(cursor: _Cursor) -> None:
    if _CURSOR and _CURSOR[0] is cursor:
        _CURSOR.clear()


def open_video_lazy(path: Path, stride, max_frames, strict: bool = False) -> VideoInput:
    """The video as :class:`VideoFrames`: the frame count from the
    container's packets (demuxed, not decoded), the size and rate from its first frame."""
    stated, packets = probe_video(path)
    status: dict = {}
    first = next(iter_video(path, 1, 1, status))
    count = max(1, (max(packets, 1) + stride - 1) // stride)
    if max_frames is not None:
        count = min(count, max_frames)
    frames = VideoFrames(path, stride, max_frames, strict, count, first.shape, stated)
    return VideoInput(frames=frames, intrinsics=None, gt_depth=None, gt_poses=None, kind="video",
                      source=str(path), fps=status["fps"] / stride, files=[path], settings=_turned(status),
                      timestamps=presentation_times(path, stride, max_frames))


def _turned(status: dict) -> dict:
    """The reading settings that enter a video's content hash: the quarter turns that made it upright,
    only when there are any (so the hash of a video shown as stored is what it was before turns were read)."""
    return {"upright_turns": int(status["turns"])} if status.get("turns") else {}


def open_video(path: Path, stride, max_frames, strict: bool = False) -> VideoInput:
    status: dict = {}
    frames = np.stack(list(iter_video(path, stride, max_frames, status)))
    if status["complete"] and status["error"] is None:
        truncated(path, status["stated"], status["decoded"], strict)
    return VideoInput(frames=frames, intrinsics=None, gt_depth=None, gt_poses=None, kind="video",
                      source=str(path), fps=status["fps"] / stride, files=[path], settings=_turned(status),
                      timestamps=presentation_times(path, stride, max_frames))
