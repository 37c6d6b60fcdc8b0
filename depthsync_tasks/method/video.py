"""A whole video through the windowed sampler, in memory: the loop the window tasks run one task at a
time (window ``k`` after window ``k-1``, its seed ``seed + k``, its first frame ``start``), then
one stitch.

The flows run the same :func:`~depthsync_tasks.method.sampler.denoise_window` per window, reading
and writing each result in the store; this is the loop for callers that hold the frames and need
no store (the benchmarks, the tests, a notebook holding a model).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import torch

from depthsync_tasks.method.config import Config
from depthsync_tasks.method.sampler import denoise_window
from depthsync_tasks.method.stitching import stitch_windows
from depthsync_tasks.method.windows import WindowInputs, WindowResult, plan_windows, window_overlaps
from depthsync_tasks.protocols import BaseDepthModel, Tracks

__all__ = ["VideoResult", "run_windows"]


@dataclass
class VideoResult:
    """``values`` ``[T,H,W]`` the stitched video in model space (``model.output_space``) on the CPU;
    ``windows`` the ``(start, end)`` frame ranges; ``results`` one :class:`WindowResult` per window."""

    values: torch.Tensor
    windows: list[tuple[int, int]]
    results: list[WindowResult]


def run_windows(
    model: BaseDepthModel,
    rgb: torch.Tensor,
    config: Config,
    *,
    intrinsics: Any = None,
    tracks: Sequence[Tracks | None] | Callable[[int, int], Tracks | None] | None = None,
    normals: torch.Tensor | None = None,
    poses: Any = None,
    windows: Sequence[tuple[int, int]] | None = None,
    seed: int | None = None,
    progress: Callable[[int, dict[str, Any]], None] | None = None,
) -> VideoResult:
    """Denoise every window of a video in order and stitch them.

    Args:
        model: a :class:`~depthsync_tasks.protocols.BaseDepthModel`.
        rgb: ``[T,3,H,W]`` float in ``[0,1]`` at processing resolution.
        config: the method configuration (its ``window`` section plans the windows).
        intrinsics: ``[3,3]`` at processing resolution, or None (see :class:`WindowInputs`).
        tracks: each window's point tracks: a list (one per window), a function ``(start, end) ->
            Tracks`` of the window's frames, or None.
        normals: ``[T,3,H,W]`` unit normals of the whole video, or None.
        poses: ``[T,4,4]`` camera-to-world poses of the whole video (``post.anchor``), or None.
        windows: the frame ranges (default ``plan_windows(T, window.size, window.overlap)``).
        seed: window ``k`` gets seed ``seed + k`` (default ``config.sampler.seed``, as the flows).
        progress: optional ``progress(k, event)`` with window ``k``'s sampler events.
    """
    if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4:
        raise ValueError(f"rgb must be a tensor [T,3,H,W], got {getattr(rgb, 'shape', type(rgb))}")
    T = int(rgb.shape[0])
    plan = [(int(s), int(e)) for s, e in windows] if windows is not None else \
        plan_windows(T, config.window.size, config.window.overlap)
    if not plan or plan[-1][1] > T:
        raise ValueError(f"windows {plan} do not fit a video of {T} frames")
    if isinstance(tracks, Sequence) and len(tracks) != len(plan):
        raise ValueError(f"tracks: {len(tracks)} entries for {len(plan)} windows; expected one per window")
    base = int(config.sampler.seed if seed is None else seed)
    video = WindowInputs(rgb, intrinsics=intrinsics, normals=normals, poses=poses, start=0)
    results: list[WindowResult] = []
    prev: WindowResult | None = None
    for k, ((s, e), o) in enumerate(zip(plan, window_overlaps(plan))):
        window_tracks = tracks(s, e) if callable(tracks) else (tracks[k] if tracks is not None else None)
        inputs = video.frames(s, e)
        inputs.tracks, inputs.overlap, inputs.seed = window_tracks, o if prev is not None else 0, base + k
        report = None if progress is None else (lambda event, k=k: progress(k, event))
        prev = denoise_window(model, inputs, config, prev, progress=report)
        results.append(prev)
    return VideoResult(values=stitch_windows(model, results, plan), windows=plan, results=results)
