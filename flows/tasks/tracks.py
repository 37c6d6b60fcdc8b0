"""The tracks task: point tracks through one window with the configured tracker.
"""
from __future__ import annotations

import time
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE

from depthsync_flows import components, validate
from depthsync_flows.settings import TASK_VERSIONS, RunSettings, key
from depthsync_flows.tasks._common import _cached, _miss, decoded_path, log, made_from, open_video, provenance, rgb_float
from depthsync_storage import layout


# ---------------------------------------------------------------------- tracks
def tracks_key(settings: RunSettings, frames_ref: dict[str, Any], windows: list[tuple[int, int]]) -> str:
    return key("tracks", TASK_VERSIONS["tracks"], frames_ref["content"], [list(w) for w in windows], settings.spec("tracker").identity())


@task(name="tracks", cache_policy=NO_CACHE)
def track_window(
    settings: dict[str, Any], video_id: str, tracks_set: str, index: int, window: tuple[int, int],
    frames_ref: dict[str, Any],
) -> dict[str, Any]:
    """Point tracks through window ``index`` of the decode ``frames_ref`` into ``tracks/<key>/w###``."""
    s = RunSettings.from_dict(settings)
    v = open_video(s.store, video_id)
    start, end = int(window[0]), int(window[1])
    k = key(tracks_set, index, start, end)
    path = f"{layout.TRACKS}/{tracks_set}/{layout.window_name(index)}"
    rec = v.record(path)
    if rec is not None and rec.get("cache_key") == k:
        _cached("tracks", k, f"window {index}")
        return {"key": k, "path": path, "points": rec.get("num_points"), "cached": True}
    _miss("tracks", k)
    t0 = time.perf_counter()
    tracker = components.load(s.spec("tracker"))
    rgb = rgb_float(v.read(decoded_path(frames_ref, layout.FRAMES), slice(start, end)))
    points, visible = validate.tracks(s.spec("tracker"), video_id, validate.call(s.spec("tracker"), video_id, tracker.track, rgb), rgb.shape)
    seconds = time.perf_counter() - t0
    v.write_group(
        path,
        {"points": points, "visible": visible},
        cache_key=k,
        attrs={**provenance("tracks", s, ("tracker",), None), "start": start, "end": end,
               "num_points": int(points.shape[0]), "seconds": seconds},
        requires=made_from(frames_ref),
    )
    log().info("tracks: window %d frames %d-%d, %d points in %.2fs", index, start, end, points.shape[0], seconds)
    return {"key": k, "path": path, "points": int(points.shape[0]), "cached": False}
