"""Turning depth, disparity and errors into pictures and videos.

* ``colorize(values [T,H,W]) -> uint8 [T,H,W,3]``: a perceptual colour map (turbo by default, or
  any matplotlib colour map by name), applied through a 256-entry lookup table in numpy.
* ``write_video(frames uint8 [T,H,W,3], path, fps)``: mp4 through PyAV (H.264, or MPEG-4 part 2 when
  libx264 is not available), fast start (the ``moov`` index before the frames); odd sizes are padded
  by one pixel (edge replicated) to even.
  ``VideoWriter(path, fps)`` writes the same file from frames given in parts (``write(frames)``).
* ``side_by_side(*videos)``: frames of several ``[T,H,W,3]`` uint8 videos next to each other.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ["colorize", "write_video", "VideoWriter", "side_by_side", "to_uint8_rgb"]


@lru_cache(maxsize=16)
def colour_lut(cmap: str) -> np.ndarray:
    """[256,3] uint8 lookup table of a matplotlib colour map."""
    from matplotlib import colormaps

    try:
        cm = colormaps[cmap]
    except KeyError:
        raise ValueError(f"unknown colour map {cmap!r}; "
                         "expected a matplotlib colour map name such as 'turbo'") from None
    table = cm(np.linspace(0.0, 1.0, 256))[:, :3]
    return np.round(table * 255).astype(np.uint8)


def colorize(values, invert: bool = False, vmin: float | None = None, vmax: float | None = None,
             cmap: str = "turbo", mask=None) -> np.ndarray:
    """Map ``values [T,H,W]`` (or ``[H,W]``) to colours ``uint8 [T,H,W,3]`` (or ``[H,W,3]``).

    The range ``[vmin, vmax]`` defaults to the 2nd and 98th percentiles of the finite (and, if given,
    ``mask``-ed) values over all frames, so a video shares one scale. ``invert`` flips the map
    (e.g. so that near is warm for depth). Non-finite or masked-out values are black.
    """
    v = np.asarray(values.detach().cpu() if hasattr(values, "detach") else values, dtype=np.float64)
    if v.ndim not in (2, 3):
        raise ValueError(f"colorize expects values [T,H,W] or [H,W], got shape {v.shape}")
    valid = np.isfinite(v)
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != v.shape:
            raise ValueError(f"mask must have the shape of values {v.shape}, got {m.shape}")
        valid &= m
    if vmin is None or vmax is None:
        finite = v[valid]
        lo, hi = (np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0))
        vmin = float(lo) if vmin is None else vmin
        vmax = float(hi) if vmax is None else vmax
    span = vmax - vmin if vmax > vmin else 1.0
    x = np.clip((np.where(valid, v, vmin) - vmin) / span, 0.0, 1.0)
    if invert:
        x = 1.0 - x
    out = colour_lut(cmap)[np.round(x * 255).astype(np.int64)]
    out[~valid] = 0
    return out


def to_uint8_rgb(rgb) -> np.ndarray:
    """RGB torch/numpy ``[T,3,H,W]`` float in [0,1] or ``[T,H,W,3]`` uint8 -> ``[T,H,W,3]`` uint8."""
    a = rgb.detach().cpu().numpy() if hasattr(rgb, "detach") else np.asarray(rgb)
    if a.dtype == np.uint8:
        if a.ndim != 4 or a.shape[-1] != 3:
            raise ValueError(f"uint8 frames must be [T,H,W,3], got shape {a.shape}")
        return a
    if a.ndim != 4 or a.shape[1] != 3:
        raise ValueError(f"float RGB must be [T,3,H,W] in [0,1], got shape {a.shape}")
    return np.round(np.clip(a, 0.0, 1.0) * 255).astype(np.uint8).transpose(0, 2, 3, 1)


def side_by_side(*videos, gap: int = 2) -> np.ndarray:
    """Place videos (each ``[T,H,W,3]`` uint8, or ``[T,3,H,W]`` float) next to each other.

    Videos of another height are resized (nearest) to the first one's height; ``gap`` black columns
    separate them. Returns ``uint8 [T,H,sum(W)+gaps,3]``."""
    if not videos:
        raise ValueError("side_by_side needs at least one video")
    vids = [to_uint8_rgb(v) for v in videos]
    T, H = vids[0].shape[:2]
    parts = []
    for k, v in enumerate(vids):
        if v.shape[0] != T:
            raise ValueError(f"video {k} has {v.shape[0]} frames, expected {T} like video 0")
        if v.shape[1] != H:
            import cv2

            w = max(1, round(v.shape[2] * H / v.shape[1]))
            v = np.stack([cv2.resize(f, (w, H), interpolation=cv2.INTER_NEAREST) for f in v])
        if k and gap:
            parts.append(np.zeros((T, H, gap, 3), np.uint8))
        parts.append(v)
    return np.concatenate(parts, axis=2)


def write_video(frames, path, fps: float = 15.0, crf: int = 18) -> Path:
    """Write ``frames`` (``[T,H,W,3]`` uint8, or ``[T,3,H,W]`` float in [0,1]) as an mp4 via PyAV.

    Uses libx264 (``crf`` quality, yuv420p) or mpeg4 when libx264 is not available. Odd heights or
    widths are padded by replicating the last row/column. Returns the path. (:class:`VideoWriter`
    writes the same file from frames given in parts.)"""
    arr = to_uint8_rgb(frames)
    if arr.shape[0] == 0:
        raise ValueError("write_video needs at least one frame")
    with VideoWriter(path, fps=fps, crf=crf) as out:
        out.write(arr)
    return Path(path)


class VideoWriter:
    """``with VideoWriter(path, fps) as out: out.write(frames) ...``: the mp4 of :func:`write_video`
    from frames given in parts (each ``[t,H,W,3]`` uint8 or ``[t,3,H,W]`` float, all of one size),
    encoded as they come, so that a video of any length is never held whole in memory. The file
    is the same as :func:`write_video` of all the frames at once. The container is opened at the
    first frame; closing without any frame is the same ``ValueError`` as :func:`write_video`'s.

    ``live``: an mp4 that players read while it is written instead (``run --follow --export mp4``):
    ``empty_moov`` (the index first, empty), a fragment per frame written through to the file
    (``flush_packets``), a keyframe a second, and x264 without look-ahead (``zerolatency``), so each frame is
    readable in the file once the next one is encoded."""

    def __init__(self, path, fps: float = 15.0, crf: int = 18, live: bool = False):
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.path, self.fps, self.crf, self.live = Path(path), fps, crf, live
        self.frames = 0
        self._container = self._stream = None
        self._size: tuple[int, int] | None = None

    def _open(self, H: int, W: int) -> None:
        from fractions import Fraction

        import av

        self.path.parent.mkdir(parents=True, exist_ok=True)
        rate = Fraction(self.fps).limit_denominator(1001)
        # fast start: the index (moov atom) before the frames, so that a browser plays while it downloads
        mp4 = self.path.suffix.lower() in (".mp4", ".m4v", ".mov")
        options = {"movflags": "+faststart"} if mp4 else {}
        if self.live:
            options = {"movflags": "frag_every_frame+empty_moov+default_base_moof", "flush_packets": "1"}
        self._container = av.open(str(self.path), mode="w", options=options)
        gop = max(1, round(self.fps))
        if "libx264" in av.codecs_available:
            stream = self._container.add_stream("libx264", rate=rate)
            stream.options = {"crf": str(self.crf), "preset": "fast"}
            if self.live:
                stream.options = {**stream.options, "tune": "zerolatency", "g": str(gop)}
        else:
            stream = self._container.add_stream("mpeg4", rate=rate)
            stream.bit_rate = 8_000_000
            if self.live:
                stream.gop_size = gop
        stream.width, stream.height = W + W % 2, H + H % 2
        stream.pix_fmt = "yuv420p"
        self._stream, self._size = stream, (H, W)

    def write(self, frames) -> None:
        """Encode ``frames`` (``[t,H,W,3]`` uint8 or ``[t,3,H,W]`` float in [0,1]) after those written."""
        import av

        arr = to_uint8_rgb(frames)
        if arr.shape[0] == 0:
            return
        H, W = arr.shape[1:3]
        if self._container is None:
            self._open(H, W)
        elif (H, W) != self._size:
            raise ValueError(f"frames of size {H}x{W} after frames of size {self._size[0]}x{self._size[1]}; "
                             "a video has one frame size")
        ph, pw = H % 2, W % 2
        if ph or pw:
            arr = np.pad(arr, ((0, 0), (0, ph), (0, pw), (0, 0)), mode="edge")
        for frame in arr:
            for packet in self._stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                self._container.mux(packet)
        self.frames += arr.shape[0]

    def close(self) -> Path:
        """Flush the encoder and close the file; ``ValueError`` when no frame was written."""
        if self._container is None:
            raise ValueError("write_video needs at least one frame")
        try:
            for packet in self._stream.encode():
                self._container.mux(packet)
        finally:
            self._container.close()
            self._container = None
        return self.path

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self._container is not None:
            self._container.close()
            self._container = None
