"""A stitched result's depth in its cameras' units (``known-cameras``): the record the stitch writes
(``metric`` in the stitched group's attributes), read back for the evaluation, the exports
(``--anchors poses``) and the Python API, and made from the windows' records for a result stitched
before the stitch wrote it. The mathematics is ``depthsync_tasks.method.metric_units``.
"""
from __future__ import annotations

from typing import Any

from depthsync_flows.tasks.store import decoded_path
from depthsync_storage import VideoGroup, layout

__all__ = ["pose_metric", "pose_metric_record"]


def pose_metric_record(v: VideoGroup, windows_set: str, windows: list[tuple[int, int]],
                       decode_path: str | None, space: str) -> dict[str, Any] | None:
    """The ``metric`` record of a stitch of ``windows`` (of ``windows/<windows_set>``): the map into the
    cameras' units (``metric_units.pose_map``) with the units (``metric_units.pose_units``) and where the
    cameras came from, or None when no window holds an anchoring record (not ``known-cameras``) or none
    was anchored."""
    from depthsync_tasks.method.metric_units import pose_map, pose_units

    records, estimator = [], None
    for i in range(len(windows)):
        rec = v.record(f"{layout.WINDOWS}/{windows_set}/{layout.window_name(i)}") or {}
        anchor = ((rec.get("info") or {}).get("post") or {}).get("anchor")
        records.append(anchor)
        name = ((rec.get("plugins") or {}).get("cameras") or {}).get("name")
        if estimator is None and name:
            estimator = str(name)
        elif estimator is None and anchor and "odometry" in anchor:
            estimator = "tracks"
    if not any(r is not None for r in records):
        return None
    m = pose_map(records, windows)
    if m is None:
        return None
    kind = (v.record(decoded_path(decode_path or None, layout.FRAMES)) or {}).get("input_kind")
    units = pose_units(kind, estimator)
    return {**m, "cameras": estimator or "input", **units, "space": space}


def pose_metric(v: VideoGroup, stitch_path: str) -> dict[str, Any] | None:
    """The stitched result's ``metric`` record (see :func:`pose_metric_record`): as the stitch wrote it,
    else made from its windows' records (a result stitched before the record, or its ``anchored_frames``,
    existed); None when the result is not anchored to cameras."""
    attrs = v.read_attrs(stitch_path) or {}
    if "metric" in attrs and (attrs["metric"] is None or "anchored_frames" in attrs["metric"]):
        return attrs["metric"]
    wins = [tuple(int(x) for x in w) for w in attrs.get("windows") or []]
    if not wins or not attrs.get("windows_set"):
        return None
    return pose_metric_record(v, attrs["windows_set"], wins, attrs.get("decode"), attrs.get("space", "disparity"))


def pose_far(v: VideoGroup, stitch_path: str, pm: dict[str, Any], min_disparity: float, chunk: int = 16) -> float:
    """The far clamp of the stitched result's depth in its cameras' units (``pm``: :func:`pose_metric`): the
    relative conversion's (``1 / (min_disparity * max disparity)``), the maximum over every frame of the
    mapped disparity, read ``chunk`` frames at a time. ``ValueError`` when no frame has a finite value."""
    import numpy as np

    from depthsync_tasks.evaluation.metric_depth import far_depth

    path = f"{stitch_path}/disparity"
    top = -np.inf
    for a in range(0, int(v.shape(path)[0]), chunk):
        x = pm["scale"] * np.asarray(v.read(path, slice(a, a + chunk)), np.float64) + pm["shift"]
        x = x[np.isfinite(x)]
        top = max(top, float(x.max())) if x.size else top
    return far_depth(top, "disparity", min_disparity)
