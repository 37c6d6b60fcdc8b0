"""What an export asks for, and whether it can run: the formats, the output resolution, an anchors
file, an output folder that can be written, the videos of the store and which stored result of
each is exported. Everything here is checked before the first file is written; a bad request
raises :class:`ExportError` with one line naming what was wrong.

The stitched result exported (:func:`find_stitched`) is the one ``stitched`` names (a path or key),
else the latest completed one whose configuration equals ``config`` (when given), else the latest
completed one (of ``preset`` when given: ``depthsync export --preset P`` and ``api.open_result``).
"""
from __future__ import annotations

import json
import os
import re
import tempfile
from typing import Any

import numpy as np

from depthsync_flows.tasks.store import stitch_decoded_path
from depthsync_storage import DepthStore, StoreError, VideoGroup, dumps, layout

FORMATS = ("mp4", "npz", "png16", "exr", "ply", "cameras")


class ExportError(ValueError):
    """A bad export request; the message is one line naming what was wrong (credentials in a store
    URL masked)."""

    def __init__(self, *args):
        from depthsync_storage.redact import redact_text

        super().__init__(*(redact_text(a) for a in args))


def check_formats(formats: list[str]) -> None:
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise ExportError(f"format {', '.join(repr(b) for b in bad) or 'none given'}: "
                          f"expected one of {', '.join(FORMATS)}")


def check_out(out: str) -> None:
    """The output folder ``out`` exists (created when absent) and a file can be written in it."""
    try:
        os.makedirs(out, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".depthsync-write-check.", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ExportError(f"output folder {out!r} cannot be written ({exc.strerror or exc})") from None


def parse_output_resolution(text: str | None) -> str | tuple[int, int]:
    """``native`` (the input's), ``processing`` (the store's) or ``HxW``."""
    if text is None or text == "native":
        return "native"
    if text == "processing":
        return "processing"
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if m and int(m.group(1)) >= 8 and int(m.group(2)) >= 8:
        return int(m.group(1)), int(m.group(2))
    raise ExportError(f"--output-resolution {text!r}: expected native, processing or HxW (e.g. 480x640)")


def read_anchors(path: str) -> np.ndarray:
    """An anchors file: one ``frame x y depth`` per line (pixels of the input at its own
    resolution, depth in metres; ``#`` comments, commas allowed) -> float64 ``[N,4]``."""
    try:
        with open(path) as f:
            rows = [ln.split("#", 1)[0].replace(",", " ").split() for ln in f]
        a = np.array([r for r in rows if r], dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise ExportError(f"--anchors {path!r}: cannot read ({' '.join(str(exc).split())}); expected lines "
                          "'frame x y depth_in_metres'") from None
    if a.ndim != 2 or a.shape[1] != 4 or len(a) < 2:
        raise ExportError(f"--anchors {path!r}: expected at least 2 lines of 'frame x y depth_in_metres'")
    return a


def open_for_export(store_url: str, video: str | None, formats: list[str]) -> tuple[DepthStore, list[str]]:
    """The store (read-only) and the videos to export: ``video``, or every video of the store."""
    check_formats(formats)
    try:
        store = DepthStore.open(store_url, mode="r")
    except StoreError as exc:
        raise ExportError(str(exc)) from None
    ids = store.video_ids()
    if video is not None and video not in ids:
        raise ExportError(f"store {store_url!r} has no video {video!r}; it has {', '.join(ids) or 'none'}")
    if not ids:
        raise ExportError(f"store {store_url!r} holds no video; run one first (depthsync run)")
    return store, [video] if video is not None else ids


def preset_of(record: dict[str, Any]) -> str | None:
    """The preset a stitched result's record was made with."""
    return json.loads(record.get("config_json") or "{}").get("preset")


def find_stitched(v: VideoGroup, stitched: str | None = None, config: dict[str, Any] | None = None,
                  preset: str | None = None) -> str:
    """The path of the stitched result to export (see the module docstring)."""
    keys = v.children(layout.STITCHED)
    done = [(v.record(f"{layout.STITCHED}/{k}"), k) for k in keys]
    done = [(rec, k) for rec, k in done if rec is not None]
    if preset is not None and not stitched:
        done = [(rec, k) for rec, k in done if preset_of(rec) == preset]
        if not done:
            raise ExportError(f"video {v.video_id!r} in store {v.store_url!r} has no finished result of preset "
                              f"{preset!r}; run it first (depthsync run --preset {preset})")
    if stitched:
        k = stitched.rstrip("/").rsplit("/", 1)[-1]
        if any(kk == k for _, kk in done):
            return f"{layout.STITCHED}/{k}"
        raise ExportError(f"video {v.video_id!r} in store {v.store_url!r} has no finished stitched result {k!r}")
    if config is not None:
        want = dumps(config)
        done = [(rec, k) for rec, k in done if rec.get("config_json") == want]
        if not done:
            raise ExportError(f"video {v.video_id!r} in store {v.store_url!r} has no finished result for "
                              f"preset {config.get('preset')!r} with these settings; run it first (depthsync run)")
    if not done:
        raise ExportError(f"video {v.video_id!r} in store {v.store_url!r} has no finished stitched result; "
                          "run it to the end first (depthsync run)")
    done.sort(key=lambda rk: str(rk[0].get("completed_at", "")))
    return f"{layout.STITCHED}/{done[-1][1]}"


def input_source(v: VideoGroup, stitch_path: str) -> Any:
    """The input the stitched result at ``stitch_path`` was decoded from (its decode's ``source``,
    else the video's)."""
    return v.read_attrs(stitch_decoded_path(v, stitch_path, layout.FRAMES)).get("source") or v.attrs.get("source")


def native_hw(v: VideoGroup, stitch_path: str) -> tuple[int, int]:
    """The input's own ``(H, W)`` (its first frame read)."""
    from depthsync_tasks.inputs import open_input

    return tuple(open_input(input_source(v, stitch_path), max_frames=1).frames.shape[1:3])


def output_hw(v: VideoGroup, stitch_path: str, output_resolution: str | tuple[int, int],
              processing: tuple[int, int]) -> tuple[int, int]:
    """The ``(H, W)`` of the files: ``processing``'s, the input's (``native``) or the one asked for."""
    if output_resolution == "processing":
        return processing
    if output_resolution == "native":
        return native_hw(v, stitch_path)
    return tuple(output_resolution)
