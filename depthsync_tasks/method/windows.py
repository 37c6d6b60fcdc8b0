"""Sliding windows over a video and the weights that stitch them.

The partition is DepthCrafter's (``depth_crafter_ppl.py``): windows of ``size`` frames start every
``stride = size - overlap`` frames, and a new window is started while ``start < T - overlap``; the
last window is cut at ``T`` (it may be shorter than ``size``). A video no longer than ``size`` is a
single window. Consecutive windows share exactly ``overlap`` frames, except that a short last window
still shares ``overlap`` frames with the one before it.

Stitching (DepthCrafter): in the overlap of windows ``k-1`` and ``k`` the latents are blended with
``w = linspace(0, 1, overlap)``: ``out = w * current + (1 - w) * previous``, so the first shared
frame is the previous window's and the last one the current window's.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

from depthsync_tasks.protocols import Tracks

if TYPE_CHECKING:  # in annotations; blend_weights imports it: planning windows needs no torch
    import torch


def plan_windows(num_frames: int, size: int, overlap: int) -> list[tuple[int, int]]:
    """Half-open ``(start, end)`` frame ranges of the sliding windows.

    Args:
        num_frames: ``T``, number of frames of the video (>= 1).
        size: window length in frames (>= 1).
        overlap: frames shared by consecutive windows, ``0 <= overlap < size``.

    Returns:
        ``[(0, size), (stride, stride + size), ..., (s, T)]`` with ``stride = size - overlap``.
        When ``T <= size`` the single window ``(0, T)``.

    Raises:
        ValueError: naming the argument, for non-positive ``num_frames``/``size``, negative
            ``overlap`` or ``overlap >= size``.
    """
    for name, value in (("num_frames", num_frames), ("size", size), ("overlap", overlap)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} must be an int, got {value!r}")
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if size < 1:
        raise ValueError(f"window size must be >= 1, got {size}")
    if overlap < 0:
        raise ValueError(f"window overlap must be >= 0, got {overlap}")
    if overlap >= size:
        raise ValueError(f"window overlap must be smaller than the window size, got overlap={overlap} >= size={size}")
    if num_frames <= size:
        return [(0, num_frames)]
    stride = size - overlap
    windows = []
    start = 0
    while start < num_frames - overlap:  # DepthCrafter's loop condition
        windows.append((start, min(start + size, num_frames)))
        start += stride
    return windows


def window_overlaps(windows: list[tuple[int, int]]) -> list[int]:
    """Frames each window shares with the previous one (0 for the first window).

    Raises ``ValueError`` when the windows do not start at 0, are not contiguous or leave a gap.
    """
    if not windows:
        raise ValueError("windows must not be empty")
    if windows[0][0] != 0:
        raise ValueError(f"the first window must start at frame 0, got {windows[0]}")
    overlaps = [0]
    for (s0, e0), (s1, e1) in zip(windows[:-1], windows[1:]):
        if not (s0 < s1 <= e0 < e1):
            raise ValueError(f"windows {(s0, e0)} and {(s1, e1)} must overlap or touch and advance")
        overlaps.append(e0 - s1)
    return overlaps


def blend_weights(overlap: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Weights ``[overlap]`` of the current window in an overlap: ``linspace(0, 1, overlap)``.

    ``overlap = 1`` gives ``[0.]`` (``torch.linspace``'s convention, as DepthCrafter): the single
    shared frame keeps the previous window's latent.
    """
    if isinstance(overlap, bool) or not isinstance(overlap, int) or overlap < 0:
        raise ValueError(f"overlap must be an int >= 0, got {overlap!r}")
    import torch

    return torch.linspace(0.0, 1.0, overlap, device=device)


@dataclass
class WindowInputs:
    """What one window is denoised from, besides the model, the configuration and the previous
    window's result (:func:`depthsync_tasks.method.sampler.denoise_window`).

    Attributes:
        rgb: ``[T,3,H,W]`` float in ``[0,1]`` at processing resolution.
        overlap: ``o``, frames shared with the previous window (its last ``o`` are this window's
            first ``o``); ignored for a first window.
        intrinsics: ``[3,3]`` at processing resolution, or None for
            ``geometry.default_intrinsics(H, W)`` (read only by geometry guidance and post-processing).
        tracks: the window's point tracks (``[N,T,2]`` with visibility), or None.
        normals: ``[T,3,H,W]`` unit normals, or None (normal loss off).
        poses: ``[T,4,4]`` camera-to-world poses of the window's frames (one scale for the video), read
            only by ``post.anchor`` (and its geometry under ``geometry.poses = "input"``).
        seed: the seed of the window's initial noise under ``sampler.noise = "window"`` (the flows
            pass ``sampler.seed + index``).
        start: the window's first frame in the video (``sampler.noise = "frame"`` draws frame
            ``start + j``'s noise from ``(sampler.seed, start + j)``); None: 0 for a first window, else
            the frame after the previous window's last minus the overlap.
    """

    rgb: torch.Tensor
    overlap: int = 0
    intrinsics: Any = None
    tracks: Tracks | None = None
    normals: torch.Tensor | None = None
    poses: Any = None
    seed: int = 0
    start: int | None = None

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    def frames(self, a: int, b: int) -> "WindowInputs":
        """The inputs of frames ``[a, b)`` of this window (tracks, normals and poses cut alike)."""
        tracks = None if self.tracks is None else Tracks(self.tracks.points[:, a:b], self.tracks.visible[:, a:b])
        return replace(self, rgb=self.rgb[a:b], tracks=tracks,
                       normals=None if self.normals is None else self.normals[a:b],
                       poses=None if self.poses is None else self.poses[a:b],
                       start=None if self.start is None else self.start + a)


@dataclass
class WindowResult:
    """The result of one window.

    latents: ``[T,C,h,w]`` final (denoised, post-processed) latents, float32 on the CPU.
    values: ``[T,H,W]`` ``model.decode(latents)``, model space (``model.output_space``).
    timing: seconds per part (see :mod:`depthsync_tasks.method.sampler`).
    info: json-able record: per guided step the sigma, the fitted scale/shift, iterations, losses
        and contraction factor of scale guidance and the optimiser's info of geometry guidance.
    """

    latents: torch.Tensor
    values: torch.Tensor
    timing: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
