"""The mp4 export's colours: one robust range per video (exact percentiles, also from a video in
chunks: :class:`OrderStats`), the colour bar and the side-by-side frames (RGB | colour-mapped depth |
bar). The colour map is matplotlib's ``turbo`` with near = warm (red), far = cold (blue).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from depthsync_tasks.outputs.visualize import colour_lut, colorize

#: the colour map of the mp4 export (matplotlib name); near is warm
COLOUR_MAP = "turbo"
#: what the mp4's colour range is (its side file's ``range``)
COLOUR_RANGE = "2nd-98th percentile of the valid depths of all frames (one range per video)"


def robust_range(values: np.ndarray, lo: float = 2.0, hi: float = 98.0) -> tuple[float, float]:
    """The ``lo``/``hi`` percentiles of the finite, positive values of all frames."""
    v = np.asarray(values, np.float64)
    ok = v[np.isfinite(v) & (v > 0)]
    if ok.size == 0:
        return 0.0, 1.0
    a, b = np.percentile(ok, [lo, hi])
    return float(a), float(b if b > a else a + 1e-6)


class OrderStats:
    """Exact order statistics of the valid (finite, > 0) float32 values of a video seen in chunks,
    with memory independent of its length: the values ``np.percentile`` / ``np.median`` give on all
    of them at once, bit for bit.

    Pass 1, :meth:`add` on every chunk: counts by the high 16 bits of the float32 bit pattern (for
    positive floats the pattern's order is the value's order). :meth:`want` then names the
    percentiles / the median asked for; pass 2, :meth:`refine` on the same chunks again: counts by the
    low 16 bits inside the (at most six) bins holding their ranks. :meth:`percentile`,
    :meth:`median` and :meth:`robust_range` are then exact (numpy's ``linear`` interpolation between
    the two ranks around ``(n - 1) * q / 100``, as ``np.percentile`` computes it)."""

    _BINS = 1 << 16

    def __init__(self) -> None:
        self.n = 0
        self._hi = np.zeros(self._BINS, np.int64)
        self._where: dict[int, tuple[int, int]] = {}  # rank -> (high bin, rank inside it)
        self._lo: dict[int, np.ndarray] = {}  # high bin -> counts by the low 16 bits

    @staticmethod
    def _bits(values: np.ndarray) -> np.ndarray:
        v = np.asarray(values, np.float32).reshape(-1)
        return v[np.isfinite(v) & (v > 0)].view(np.uint32)

    def add(self, values: np.ndarray) -> None:
        """Pass 1: count ``values`` (any shape, float32; invalid ones left out)."""
        b = self._bits(values)
        self.n += int(b.size)
        self._hi += np.bincount(b >> 16, minlength=self._BINS)

    def _ranks(self, q: float) -> tuple[int, int, float]:
        """The ranks below and above ``np.percentile``'s virtual index of ``q`` and the weight."""
        v = (self.n - 1) * (float(q) / 100)
        if v >= self.n - 1:
            return self.n - 1, self.n - 1, v + 1.0
        i = int(np.floor(v))
        return i, i + 1, v - i

    def want(self, percentiles: tuple[float, ...] = (), median: bool = False) -> bool:
        """Name what is asked for after pass 1; True when pass 2 (:meth:`refine`) is needed."""
        ranks: list[int] = []
        if self.n:
            for q in percentiles:
                ranks += self._ranks(q)[:2]
            if median:
                ranks += [self.n // 2 - 1, self.n // 2] if self.n % 2 == 0 else [(self.n - 1) // 2]
        cum = np.cumsum(self._hi)
        for r in ranks:
            k = int(np.searchsorted(cum, r, side="right"))
            self._where[r] = (k, r - (int(cum[k - 1]) if k else 0))
            self._lo.setdefault(k, np.zeros(self._BINS, np.int64))
        return bool(self._lo)

    def refine(self, values: np.ndarray) -> None:
        """Pass 2: count ``values`` (the chunks of pass 1 again) inside the bins asked for."""
        if not self._lo:
            return
        b = self._bits(values)
        hi = b >> 16
        for k, counts in self._lo.items():
            counts += np.bincount(b[hi == k] & 0xFFFF, minlength=self._BINS)

    def value(self, rank: int) -> np.float32:
        """The value of ``rank`` (0 = the smallest), as ``np.sort(values)[rank]``."""
        k, r = self._where[rank]
        lo = int(np.searchsorted(np.cumsum(self._lo[k]), r, side="right"))
        return np.array([(k << 16) | lo], np.uint32).view(np.float32)[0]

    def percentile(self, q: float) -> float:
        """``np.percentile(values.astype(np.float64), q)`` (``linear``)."""
        i, j, t = self._ranks(q)
        a, b = float(self.value(i)), float(self.value(j))
        d = b - a
        return b - d * (1 - t) if t >= 0.5 else a + d * t  # numpy's _lerp

    def median(self) -> np.float32:
        """``np.median(values)`` of the float32 values (the mean of the two middle ones in float32)."""
        if self.n % 2:
            return self.value((self.n - 1) // 2)
        return np.float32(self.value(self.n // 2 - 1) + self.value(self.n // 2)) / np.float32(2)

    def robust_range(self, lo: float = 2.0, hi: float = 98.0) -> tuple[float, float]:
        """:func:`robust_range` of the values (``want(percentiles=(lo, hi))`` and pass 2 first)."""
        if self.n == 0:
            return 0.0, 1.0
        a, b = self.percentile(lo), self.percentile(hi)
        return float(a), float(b if b > a else a + 1e-6)


def colour_bar(height: int, vmin: float, vmax: float, unit: str, width: int = 16, label_width: int = 76) -> np.ndarray:
    """uint8 ``[height, width + label_width, 3]``: the colour map top = near (``vmin``, warm) to
    bottom = far (``vmax``), with the two values and the unit written beside it."""
    import cv2

    t = np.linspace(1.0, 0.0, height)  # top warm
    bar = colour_lut(COLOUR_MAP)[np.round(t * 255).astype(np.int64)]  # [height,3]
    out = np.zeros((height, width + label_width, 3), np.uint8)
    out[:, :width] = bar[:, None, :]
    scale = max(0.3, min(0.45, height / 400))
    for text, y in ((f"{vmin:.3g}", int(14 * scale / 0.4)), (f"{vmax:.3g}", height - 4), (unit, height // 2)):
        cv2.putText(out, text, (width + 3, max(10, y)), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return out


def depth_colour_video(depth: np.ndarray, rgb: np.ndarray, unit: str, valid: np.ndarray | None = None,
                       gap: int = 2) -> tuple[np.ndarray, dict[str, Any]]:
    """RGB, colour-mapped depth (near warm) and a colour bar side by side -> (uint8 ``[T,H,W',3]``,
    ``{"colour_map", "vmin", "vmax", "range"}``). ``depth [T,H,W]``; ``rgb`` uint8 ``[T,H,W,3]``."""
    d = np.asarray(depth, np.float64)
    rgb = np.asarray(rgb, np.uint8)
    if d.ndim != 3 or rgb.shape != d.shape + (3,):
        raise ValueError(f"depth [T,H,W] and rgb [T,H,W,3] must match, got {d.shape} and {rgb.shape}")
    ok = np.isfinite(d) & (d > 0) if valid is None else np.asarray(valid, bool)
    vmin, vmax = robust_range(np.where(ok, d, np.nan))
    return depth_colour_frames(d, rgb, vmin, vmax, unit, valid=ok, gap=gap), colour_info(vmin, vmax)


def colour_info(vmin: float, vmax: float) -> dict[str, Any]:
    """What :func:`depth_colour_video` says about its colours: ``{"colour_map", "vmin", "vmax", "range"}``."""
    return {"colour_map": f"matplotlib {COLOUR_MAP}, near = warm (red), far = cold (blue)", "vmin": vmin,
            "vmax": vmax, "range": COLOUR_RANGE}


def depth_colour_frames(depth: np.ndarray, rgb: np.ndarray, vmin: float, vmax: float, unit: str,
                        valid: np.ndarray | None = None, gap: int = 2) -> np.ndarray:
    """The frames of :func:`depth_colour_video` for a part of the video (``depth [t,H,W]``, ``rgb``
    uint8 ``[t,H,W,3]``) with the video's colour range ``vmin``/``vmax`` -> uint8 ``[t,H,W',3]``."""
    d = np.asarray(depth, np.float64)
    rgb = np.asarray(rgb, np.uint8)
    if d.ndim != 3 or rgb.shape != d.shape + (3,):
        raise ValueError(f"depth [T,H,W] and rgb [T,H,W,3] must match, got {d.shape} and {rgb.shape}")
    ok = np.isfinite(d) & (d > 0) if valid is None else np.asarray(valid, bool)
    colour = colorize(d, invert=True, vmin=vmin, vmax=vmax, cmap=COLOUR_MAP, mask=ok)  # near (small) = warm
    T, H, W = d.shape
    bar = colour_bar(H, vmin, vmax, unit)
    sep = np.zeros((T, H, gap, 3), np.uint8)
    frames = np.concatenate([rgb, sep, colour, sep, np.broadcast_to(bar, (T,) + bar.shape)], axis=2)
    return np.ascontiguousarray(frames)
