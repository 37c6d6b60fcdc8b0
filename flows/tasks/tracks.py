"""The tracks task: point tracks through one window with the configured tracker.

By default the tracker sees the decoded frames, at processing resolution. With
``settings.track_resolution`` (``--track-resolution native`` or ``HxW``) it sees the window read
again from the input at that resolution, and its points are mapped back to processing-resolution
pixels (pixel centres: ``(x + 0.5) * W / W_track - 0.5``), so that every later task reads the
tracks as before: at the model's 96x128, tracks found on the source's pixels are several times more
precise (``benchmarks/studies/odometry/``, ``dis@4``). The tracker's own pixel options
(``grid_spacing``, ``fb_threshold``, ...) are then in the tracking resolution's pixels. A video file's
windows, read in order, decode it once in all: each read goes on from where the window before stopped,
keeping that window's frames for the overlap (``inputs.video.VideoFrames``; a frame folder reads its files).
"""
from __future__ import annotations

import re
import time
from typing import Any

import numpy as np


from depthsync_flows import components, validate
from depthsync_flows.deferred import NO_CACHE, task
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, key
from depthsync_flows.tasks import cache, incremental
from depthsync_flows.tasks.runlog import log
from depthsync_flows.tasks.store import decoded_path, made_from, open_video, provenance, rgb_float
from depthsync_storage import layout


# ---------------------------------------------------------------------- tracks
def tracks_key(settings: RunSettings, frames_ref: dict[str, Any], windows: list[tuple[int, int]]) -> str:
    if incremental_tracks(settings, frames_ref):  # each window's key then names the frames it covers
        return key("tracks", TASK_VERSIONS["tracks"], "incremental", incremental.SCHEME, frames_ref["static"],
                   settings.spec("tracker").identity())
    parts = ["tracks", TASK_VERSIONS["tracks"], frames_ref["content"], [list(w) for w in windows],
             settings.spec("tracker").identity()]
    if settings.track_resolution is not None:  # the default's keys are those of before the option
        parts.append({"track_resolution": settings.track_resolution})
    return key(*parts)


def incremental_tracks(settings: RunSettings, frames_ref: dict[str, Any]) -> bool:
    """Whether the tracks are keyed window by window on the frames they cover (``tasks.incremental``):
    a decode with frame digests, tracked on the decoded frames (not at another resolution)."""
    return incremental.tracks_incremental(settings, frames_ref)


def track_size(track_resolution: str | list[int | None], hw: tuple[int, int]) -> tuple[int, int] | int | None:
    """What ``open_input(resolution=...)`` reads for ``track_resolution`` with processing size ``hw``:
    None for ``"native"``, ``(N*H, N*W)`` for ``"xN"``, a width or ``(H, W)`` for a size."""
    if track_resolution == "native":
        return None
    if isinstance(track_resolution, str):
        m = re.fullmatch(r"x(\d+)", track_resolution)
        if not m or int(m.group(1)) < 1:
            raise ValueError(f"track_resolution {track_resolution!r}: expected native, xN (N times the processing "
                             "resolution) or [H, W]")
        f = int(m.group(1))
        return (int(hw[0]) * f, int(hw[1]) * f)
    req = tuple(track_resolution)
    return int(req[1]) if req[0] is None else (int(req[0]), int(req[1]))


def _track_frames(s: RunSettings, video_id: str, source: str | None, start: int, end: int,
                  hw: tuple[int, int]) -> np.ndarray:
    """Frames ``start:end`` at the tracking resolution, read from the input as the decode read it
    (``hw``: the processing resolution, which ``"xN"`` multiplies)."""
    from depthsync_tasks.inputs import InputError, open_input

    if source is None:
        raise ValueError(f"{video_id}: track_resolution {s.track_resolution!r} needs the input's path (source)")
    req = track_size(s.track_resolution, hw)
    vi = open_input(source, resolution=req, stride=s.stride, max_frames=s.max_frames, lazy=True)
    frames = np.asarray(vi.frames[start:end])
    if frames.shape[0] != end - start:
        raise InputError(f"{source}: frames {start}-{end} read {frames.shape[0]} frames at the tracking resolution, "
                         f"expected {end - start} (the input changed since it was decoded?)")
    return frames


def to_processing_pixels(points: np.ndarray, track_hw: tuple[int, int], hw: tuple[int, int]) -> np.ndarray:
    """Track points ``[N,T,2]`` (x, y) in pixels of a ``track_hw`` image -> pixels of an ``hw`` one
    (pixel centres map to pixel centres)."""
    sx, sy = hw[1] / track_hw[1], hw[0] / track_hw[0]
    out = np.array(points, np.float32, copy=True)
    out[..., 0] = (out[..., 0] + 0.5) * sx - 0.5
    out[..., 1] = (out[..., 1] + 0.5) * sy - 0.5
    return out


@task(name="tracks", cache_policy=NO_CACHE)
def track_window(
    settings: dict[str, Any], video_id: str, tracks_set: str, index: int, window: tuple[int, int],
    frames_ref: dict[str, Any], source: str | None = None, content: str | None = None,
) -> dict[str, Any]:
    """Point tracks through window ``index`` of the decode ``frames_ref`` into ``tracks/<key>/w###``
    (``source``, the input's path, is read only with ``settings.track_resolution``; see the module;
    ``content``: the key of the window's frames, ``incremental.FrameKeys.span``, with incremental keys)."""
    s = RunSettings.from_dict(settings)
    v = open_video(s.store, video_id)
    start, end = int(window[0]), int(window[1])
    if content is None and incremental_tracks(s, frames_ref):  # a caller that did not say: the same key
        content = incremental.FrameKeys.read(v, frames_ref).span(start, end)
    k = key(tracks_set, index, start, end) if content is None else key(tracks_set, index, start, end, content)
    path = f"{layout.TRACKS}/{tracks_set}/{layout.window_name(index)}"
    rec = cache.lookup(v, "tracks", path, k, f"window {index}")
    if rec is not None:
        return {"key": k, "path": path, "points": rec.get("num_points"), "cached": True}
    t0 = time.perf_counter()
    tracker = components.load(s.spec("tracker"))
    if s.track_resolution is None:
        rgb = rgb_float(v.read(decoded_path(frames_ref, layout.FRAMES), slice(start, end)))
    else:
        rgb = rgb_float(_track_frames(s, video_id, source, start, end,
                                      (int(frames_ref["height"]), int(frames_ref["width"]))))
    found = validate.call(s.spec("tracker"), video_id, tracker.track, rgb)
    points, visible = validate.tracks(s.spec("tracker"), video_id, found, rgb.shape)
    track_hw = (int(rgb.shape[2]), int(rgb.shape[3]))
    hw = (int(frames_ref["height"]), int(frames_ref["width"]))
    if track_hw != hw:
        points = to_processing_pixels(points, track_hw, hw)
    seconds = time.perf_counter() - t0
    v.write_group(
        path,
        {"points": points, "visible": visible},
        cache_key=k,
        attrs={**provenance("tracks", s, ("tracker",), None), "start": start, "end": end,
               "num_points": int(points.shape[0]), "seconds": seconds,
               "track_resolution": list(track_hw),
               **({"content": content, "decode": frames_ref.get("path")} if content is not None else {})},
        # incremental keys name the frames themselves: the result stays valid past the decode it was read from
        requires=made_from(frames_ref) if content is None else {},
    )
    log().info("tracks: window %d frames %d-%d, %d points in %.2fs", index, start, end, points.shape[0], seconds)
    return {"key": k, "path": path, "points": int(points.shape[0]), "cached": False}
