"""Reclaiming a store's space: what ``depthsync prune`` removes, and removing it safely.

A store keeps every result of every setting tried (that is what makes a changed setting recompute only
what depends on it), and the leftovers of runs that were killed or failed. Two policies:

- ``incomplete`` (the default): only nodes without a completion record that the store bears out
  (``VideoGroup.record``): half-written windows, tracks, stitches, decodes of stopped runs and results
  invalidated since. A run never reads them (it overwrites them), so removing them loses nothing.
- ``latest``: also every finished result except the video's latest stitched result (by completion time)
  and what it is made of: its window set, its decode and that decode's tracks, normals and decode
  requests, and the metrics and upsampled depth made from it. A rerun of the latest settings then
  computes nothing (``tests/test_prune.py``); other settings recompute.

Safety: a video is pruned only while this process holds its lock (on S3 its lease), so no run writes it
meanwhile (a video in use is skipped, and said so); each node's completion record is dropped before its
data is deleted, so a prune killed halfway leaves nodes that read as absent, never as complete; results are
removed before what they are made of. Without ``apply`` nothing is written: the plan lists every node with
its size.

Leftovers of a killed writer in a local store (:func:`leftovers`): Zarr's temporary files
(``<name>.<32 hex>.partial``, renamed into place once written) and folders inside a group that hold
no ``zarr.json`` (a node whose metadata was never written). Zarr warns about each when it walks the
group, and no reader uses them; every policy removes them first (``why`` = ``"leftover"``). The next
writer of a node removes those inside it (it replaces the node's folder).
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import warnings
from typing import Any, Callable

from depthsync_storage import DepthStore, VideoGroup, VideoInUse, layout
from depthsync_storage.redact import redact_url

POLICIES = ("incomplete", "latest")

#: result kinds in the order they are removed: results before what they are made of
_ORDER = (layout.METRICS, layout.UPSAMPLED, layout.STITCHED, layout.WINDOWS, layout.TRACKS, layout.NORMALS,
          layout.DECODE_REQUESTS, layout.DECODED)


@dataclasses.dataclass
class Removal:
    video: str
    path: str  # relative to the video group
    why: str  # "incomplete" or "superseded"
    bytes: int | None = None


def _units(v: VideoGroup) -> list[tuple[str, str, dict[str, Any] | None]]:
    """Every result node of a video as ``(kind, path, record or None)``. Windows and tracks are
    per-window nodes inside a set; a decode's record is its frames array's."""
    out = []
    for kind in _ORDER:
        for key in v.children(kind):
            if kind in (layout.WINDOWS, layout.TRACKS):
                members = v.children(f"{kind}/{key}")
                if not members:
                    out.append((kind, f"{kind}/{key}", None))  # an empty set left by a stopped run
                for m in members:
                    out.append((kind, f"{kind}/{key}/{m}", v.record(f"{kind}/{key}/{m}")))
            elif kind == layout.DECODED:
                out.append((kind, f"{kind}/{key}", v.record(f"{kind}/{key}/{layout.FRAMES}")))
            else:
                out.append((kind, f"{kind}/{key}", v.record(f"{kind}/{key}")))
    return out


def _kept_by_latest(units: list[tuple[str, str, dict[str, Any] | None]]) -> set[str] | None:
    """The paths the latest finished stitched result needs (None: the video has none, keep all).
    Results finished at the same recorded time (stores written before records had milliseconds) are
    all kept: which of them is the latest is not known."""
    stitched = [(rec.get("completed_at") or "", path, rec) for kind, path, rec in units
                if kind == layout.STITCHED and rec is not None]
    if not stitched:
        return None
    last = max(t for t, _, _ in stitched)
    keep: set[str] = set()
    for t, spath, srec in stitched:
        if t != last:
            continue
        decode = layout.decode_key(srec) or str(srec.get("decode") or "").split("/")[-1]
        wset = srec.get("windows_set")
        keep |= {spath, f"{layout.DECODED}/{decode}"}
        for kind, path, rec in units:
            if rec is None:
                continue
            if kind == layout.WINDOWS and path.split("/")[1] == wset:
                keep.add(path)
            elif kind == layout.TRACKS and path.split("/")[1] == srec.get("tracks_set"):
                keep.add(path)  # incremental tracks name no decode (tasks.incremental): their set, as the stitch says
            elif kind in (layout.TRACKS, layout.NORMALS) and layout.decode_key(rec) == decode:
                keep.add(path)
            elif kind == layout.DECODE_REQUESTS and rec.get("decode") == decode:
                keep.add(path)
            elif kind in (layout.METRICS, layout.UPSAMPLED) and rec.get("stitched") == spath:
                keep.add(path)
    return keep


def plan_video(v: VideoGroup, policy: str) -> list[Removal]:
    """What ``policy`` removes from one video, results first."""
    if policy not in POLICIES:
        raise ValueError(f"prune policy {policy!r}: expected one of {', '.join(POLICIES)}")
    units = _units(v)
    keep = _kept_by_latest(units) if policy == "latest" else None
    out: list[Removal] = []
    sets: dict[str, list[tuple[str, Removal | None]]] = {}  # window / track set -> its members' fate
    for kind, path, rec in units:
        r = None
        if rec is None:
            r = Removal(v.video_id, path, "incomplete")
        elif keep is not None and path not in keep:
            r = Removal(v.video_id, path, "superseded")
        if kind in (layout.WINDOWS, layout.TRACKS):
            sets.setdefault("/".join(path.split("/")[:2]), []).append((path, r))
        elif r is not None:
            out.append(r)
    for set_path, members in sets.items():
        gone = [r for _, r in members if r is not None]
        if len(gone) == len(members):  # the whole set goes: one node
            why = "incomplete" if all(r.why == "incomplete" for r in gone) else "superseded"
            out.append(Removal(v.video_id, set_path, why))
        else:
            out.extend(gone)
    return sorted(out, key=lambda r: _ORDER.index(r.path.split("/")[0]))


#: a temporary file of Zarr's local store (``zarr.storage.LocalStore``'s atomic writes), left by a kill
_PARTIAL = re.compile(r".*\.[0-9a-f]{32}\.partial")


def _node_type(folder: str) -> str | None:
    try:
        with open(os.path.join(folder, "zarr.json"), "rb") as f:
            return json.load(f).get("node_type")
    except (OSError, ValueError, AttributeError):
        return None


def leftovers(store_url: str, video_id: str) -> list[tuple[str, int]]:
    """A killed writer's leftovers in ``video_id``'s folder of a local store, as ``(path relative to
    the video group, bytes)``: Zarr's ``*.partial`` temporaries anywhere, and folders inside a group
    without a ``zarr.json`` (whole; the chunk folders of an array are not nodes and are kept). Other
    stores: none (an object store has no temporaries or folders)."""
    if "://" in store_url:
        return []
    base = os.path.join(store_url, video_id)
    if _node_type(base) != "group":
        return []
    found: list[tuple[str, int]] = []
    in_array: set[str] = set()  # folders inside an array: chunk folders
    for folder, dirs, files in os.walk(base):
        arrayish = folder in in_array or _node_type(folder) == "array"
        for name in files:
            if _PARTIAL.fullmatch(name):
                p = os.path.join(folder, name)
                found.append((os.path.relpath(p, base), os.path.getsize(p)))
        for name in list(dirs):
            d = os.path.join(folder, name)
            if arrayish:
                in_array.add(d)
            elif _node_type(d) is None and not os.path.islink(d):
                dirs.remove(name)  # removed whole
                size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(d) for f in fs)
                found.append((os.path.relpath(d, base), size))
    return found


def remove_leftovers(store_url: str, video_id: str) -> list[tuple[str, int]]:
    """Remove :func:`leftovers` (the caller holds the video's lock: no writer has a temporary in
    flight); returns what was removed."""
    gone = leftovers(store_url, video_id)
    base = os.path.join(store_url, video_id)
    for rel, _ in gone:
        p = os.path.join(base, rel)
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p, ignore_errors=True)
        else:
            try:
                os.unlink(p)
            except FileNotFoundError:
                pass
    return gone


def _size(fs: Any, root: str, video: str, path: str) -> int | None:
    try:
        return int(fs.du(f"{root.rstrip('/')}/{video}/{path}", total=True))
    except Exception:  # a size is information, not a reason to stop
        return None


def prune(store_url: str, policy: str = "incomplete", videos: list[str] | None = None, apply: bool = False,
          log: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Plan (and with ``apply``, carry out) a prune of ``store_url``; returns ``{"removed"|"would_remove":
    [Removal...], "skipped": {video: why}, "bytes": total}``."""
    store = DepthStore.open(store_url, mode="r")  # a store that is not there is an error, not created
    if apply:
        store = DepthStore.open(store_url)
    ids = videos or store.video_ids()
    for vid in ids:
        store.video(vid)  # an unknown video: the store's one-line error
    import fsspec.core

    fs, root = fsspec.core.url_to_fs(store.url)  # for the sizes
    removals: list[Removal] = []
    skipped: dict[str, str] = {}
    for vid in ids:
        try:
            if apply:
                with store.lock_video(vid, timeout=0):
                    removals += _prune_video(store, vid, policy, apply, log, fs, root)
            else:
                lock = store.video_lock(vid)
                if lock is not None and lock.is_locked():
                    skipped[vid] = lock.describe(lock.holder())
                    continue
                removals += _prune_video(store, vid, policy, apply, log, fs, root)
        except VideoInUse as exc:
            skipped[vid] = str(exc)
    total = sum(r.bytes or 0 for r in removals)
    return {"removed" if apply else "would_remove": [dataclasses.asdict(r) for r in removals], "skipped": skipped,
            "bytes": total, "policy": policy, "store": redact_url(store.url)}


def _prune_video(store: DepthStore, vid: str, policy: str, apply: bool, log: Callable[[str], None], fs: Any,
                 root: str) -> list[Removal]:
    found = remove_leftovers(store.url, vid) if apply else leftovers(store.url, vid)
    left = [Removal(vid, rel, "leftover", size) for rel, size in found]
    for r in left if apply else ():
        log(f"removed {vid}/{r.path} ({r.why})")
    v = store.video(vid)
    with warnings.catch_warnings():  # a dry run walks past the leftovers it lists
        warnings.filterwarnings("ignore", message=".*is not recognized as a component of a Zarr hierarchy")
        plan = plan_video(v, policy)
    for r in plan:
        r.bytes = _size(fs, root, vid, r.path)
        if apply:
            v.delete(r.path)
            log(f"removed {vid}/{r.path} ({r.why})")
    return left + plan
