"""Depth in the cameras' units (``post.anchor``, the ``known-cameras`` preset): the one affine map of
a video's anchoring, inverted.

Every anchored window is fitted to its tracks triangulated under the cameras (the input's poses or an
estimator's), so its values are in the cameras' units, then mapped into the model's range by one map
the first anchored window fixes (``values = a * anchored + b``, recorded as ``info.post.anchor.map``
by every later window; ``method.anchoring.anchor_window``). Inverting that map gives the stitched
video in the cameras' units: ``anchored = values / a - b / a``. A window left as predicted after the
first anchored one is bridged to its neighbour in the mapped range (``post.anchor_bridge``), so it
follows the same units without its own evidence; windows before the first anchored one are in the
model's own range, and the record says from which frame on the video is in the cameras' units.

When the cameras are in metres (an RGB-D dataset's, an AR device's, a metric SLAM solve) this is
metric depth without ground truth. :func:`pose_units` says which units a camera source gives.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

__all__ = ["pose_map", "pose_units"]

#: input kinds whose pose files are in metres by the dataset's own definition
METRIC_POSE_INPUTS = {"tum": "the TUM RGB-D dataset's poses are in metres",
                      "7scenes": "the 7-Scenes dataset's poses are in metres"}


def pose_units(input_kind: str | None, estimator: str | None) -> dict[str, Any]:
    """The units of a video's cameras: ``{"metric": bool, "unit": "m" or None, "said": one line}``.

    ``estimator`` None or ``"input"``: the input's own poses (metres for TUM and 7-Scenes, whose formats
    define them so; assumed metres for the generic format's ``poses.txt``, which states no units);
    ``"file"``: a camera file the user gave (assumed metres: a TUM trajectory or ``poses.txt`` usually is,
    a COLMAP model is in its reconstruction's arbitrary units, so check); anything else (``colmap``,
    ``tracks``, a plugin's estimator): a reconstruction from the frames alone, whose scale is arbitrary."""
    if estimator in (None, "input"):
        if input_kind in METRIC_POSE_INPUTS:
            return {"metric": True, "unit": "m", "said": f"metres ({METRIC_POSE_INPUTS[input_kind]})"}
        return {"metric": True, "unit": "m",
                "said": f"metres, assumed (the {input_kind or 'input'} input's poses state no units)"}
    if estimator == "file":
        return {"metric": True, "unit": "m",
                "said": "metres, assumed (the camera file states no units; a COLMAP model's are arbitrary)"}
    return {"metric": False, "unit": None,
            "said": f"the {estimator} reconstruction's units (its scale is arbitrary: not metric)"}


def pose_map(records: Sequence[dict[str, Any] | None], windows: Sequence[Sequence[int]]) -> dict[str, Any] | None:
    """The stitched video's map into the cameras' units from its windows' anchoring records
    (``info.post.anchor`` of each window, None where a window has none), or None when no window was
    anchored (nothing in the cameras' units).

    Returns ``{"scale", "shift"}`` with ``anchored = scale * values + shift`` (``1/a``, ``-b/a`` of the
    anchoring's map), ``"anchored_windows"``, ``"windows"``, ``"left_as_predicted"`` (the indices of the
    windows not anchored), ``"anchored_frames"`` (``[start, end)`` spans of the anchored windows' frames,
    merged: the frames whose units rest on their own cameras) and ``"from_frame"`` (the first frame of the first
    anchored window: frames before it are the model's own range). A window whose recorded map is not the
    video's (a store damaged or made by another version) is an error naming it."""
    if len(records) != len(windows):
        raise ValueError(f"pose_map: {len(records)} anchoring records for {len(windows)} windows; expected one each")
    first = next((i for i, r in enumerate(records) if r and r.get("anchored") and r.get("map") is not None), None)
    if first is None:
        return None
    a, b = (float(x) for x in records[first]["map"])
    # the sign does not matter: an anchored window holds exactly ``a * anchored + b`` (a map that runs against
    # the prediction flips the model's range, and the inverse still gives the anchored values back)
    if not (math.isfinite(a) and math.isfinite(b) and a != 0):
        raise ValueError(f"pose_map: window {first}'s anchoring map ({a!r}, {b!r}) is not a non-zero, finite "
                         "scale and a finite shift")
    for i, r in enumerate(records[first + 1:], first + 1):
        m = (r or {}).get("map")
        if m is None:
            continue
        if not all(math.isclose(float(x), y, rel_tol=1e-9, abs_tol=1e-12) for x, y in zip(m, (a, b))):
            raise ValueError(f"pose_map: window {i}'s anchoring map {list(m)} differs from window {first}'s "
                             f"{[a, b]}; expected every window to share the first anchored window's map")
    left = [i for i, r in enumerate(records) if not (r and r.get("anchored"))]
    spans: list[list[int]] = []  # the frames of the anchored windows, merged
    for i, (s, e) in enumerate(windows):
        if i not in left:
            if spans and int(s) <= spans[-1][1]:
                spans[-1][1] = max(spans[-1][1], int(e))
            else:
                spans.append([int(s), int(e)])
    return {"scale": 1.0 / a, "shift": -b / a, "anchored_windows": len(records) - len(left),
            "windows": len(records), "left_as_predicted": left, "from_frame": int(windows[first][0]),
            "anchored_frames": spans,
            "formula": "value in the cameras' units = scale * stitched value + shift"}
