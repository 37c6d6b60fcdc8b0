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
