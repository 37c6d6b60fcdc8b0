"""Frames read on demand, so that an input of any length is never held whole in memory.

``open_input(path, lazy=True)`` gives a :class:`~depthsync_tasks.inputs.base.VideoInput` whose
``frames`` and ``gt_depth`` are :class:`LazyFrames`: they have a ``shape`` and a ``dtype`` like an
array, ``frames[a:b]`` reads (and resizes) only those frames, ``frames.chunks(n)`` walks the input
``n`` frames at a time, and ``np.asarray(frames)`` reads everything (what the eager reader does).

Frame folders read the listed files of a range; a video file is decoded in order (PyAV, OpenCV
when PyAV cannot open it) and its frame count before decoding is the number of packets the
container holds (demuxed, not decoded), which the decoder may fall short of on a damaged file:
:attr:`depthsync_tasks.inputs.video.VideoFrames.decoded` says how many frames a full pass gave.
"""
from __future__ import annotations

import contextlib
import contextvars
import logging
from typing import Callable, Iterator

import numpy as np

_log = logging.getLogger("depthsync.inputs")

#: set inside :func:`lazy_reading`: the readers defer frame reads instead of stacking them
_LAZY: contextvars.ContextVar[bool] = contextvars.ContextVar("depthsync_lazy_frames", default=False)


@contextlib.contextmanager
def lazy_reading():
    """Within this context the folder readers return :class:`LazyFrames` instead of arrays."""
    token = _LAZY.set(True)
    try:
        yield
    finally:
        _LAZY.reset(token)


def is_lazy() -> bool:
    return _LAZY.get()


class LazyFrames:
    """``count`` frames of shape ``frame_shape`` and ``dtype``, read by ``read(a, b)`` -> ``[b-a, ...]``.

    Indexing with an int or a slice reads only the frames asked for; :meth:`chunks` reads in
    order; :meth:`map` applies a frame-wise function (resizing, unit conversion) on read.
    """

    def __init__(self, count: int, frame_shape: tuple[int, ...], dtype, read: Callable[[int, int], np.ndarray]):
        self.count = int(count)
        self.frame_shape = tuple(int(s) for s in frame_shape)
        self.dtype = np.dtype(dtype)
        self._read = read

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.count,) + self.frame_shape

    @property
    def ndim(self) -> int:
        return 1 + len(self.frame_shape)

    def __len__(self) -> int:
        return self.count

    def __repr__(self) -> str:
        return f"{type(self).__name__}(shape={self.shape}, dtype={self.dtype})"

    def __getitem__(self, index):
        if isinstance(index, (int, np.integer)) and not isinstance(index, bool):
            i = int(index) + (self.count if index < 0 else 0)
            if not 0 <= i < self.count:
                raise IndexError(f"frame {index} out of range for {self.count} frames")
            return self._read(i, i + 1)[0]
        if isinstance(index, slice):
            a, b, step = index.indices(self.count)
            if step != 1:
                return self._read(a, b)[::step] if b > a else np.zeros((0,) + self.frame_shape, self.dtype)
            if b <= a:
                return np.zeros((0,) + self.frame_shape, self.dtype)
            return self._read(a, b)
        raise TypeError(f"frames can be indexed by an int or a slice, got {type(index).__name__}")

    def __iter__(self) -> Iterator[np.ndarray]:
        for _, chunk in self.chunks(16):
            yield from chunk

    def chunks(self, size: int) -> Iterator[tuple[int, np.ndarray]]:
        """``(start, frames[start:start + size])`` in order, the last chunk shorter."""
        if size < 1:
            raise ValueError(f"chunk size must be >= 1, got {size}")
        for a in range(0, self.count, size):
            yield a, self._read(a, min(self.count, a + size))

    def map(self, fn: Callable[[np.ndarray], np.ndarray], frame_shape: tuple[int, ...] | None = None,
            dtype=None) -> "LazyFrames":
        """These frames with ``fn`` (frame-wise: ``fn(x)[i]`` depends on ``x[i]`` only) applied on read.
        The result's frame shape and dtype: as given, else from ``fn`` on the first frame (one read;
        for a video, one more decode of its first frame)."""
        if frame_shape is None or dtype is None:
            probe = fn(self[0:1]) if self.count else None
            frame_shape = probe.shape[1:] if probe is not None else self.frame_shape
            dtype = probe.dtype if probe is not None else self.dtype
        return _Mapped(self, fn, frame_shape, dtype)

    def __array__(self, dtype=None, copy=None):
        out = self._read(0, self.count) if self.count else np.zeros(self.shape, self.dtype)
        return out.astype(dtype) if dtype is not None else out


class _Mapped(LazyFrames):
    def __init__(self, base: LazyFrames, fn, frame_shape, dtype):
        super().__init__(base.count, frame_shape, dtype, lambda a, b: fn(base._read(a, b)))
        self._base, self._fn = base, fn

    def chunks(self, size: int) -> Iterator[tuple[int, np.ndarray]]:
        for a, chunk in self._base.chunks(size):  # keeps the base's order (a video decodes once)
            yield a, self._fn(chunk)
