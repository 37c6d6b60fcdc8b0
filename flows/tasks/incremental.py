"""Keys that follow a video as it grows: per-frame digests and the prefix keys made of them.

A decode written by this code stores, beside its frames, one digest per decoded frame
(``decoded/<key>/frame_digests``: the first 16 bytes of the sha256 of the frame's uint8 pixels at
processing resolution) and, when the input has camera poses, one per pose (``pose_digests``). Its
reference then carries ``static``: the key of what every frame shares (processing size and
intrinsics). From these, :class:`FrameKeys` gives

- ``prefix(t)``: a key of frames ``0..t-1`` (a hash chain over the digests), so that a key made of it
  depends on the frames up to ``t`` and on nothing after;
- ``span(a, b)``: a key of frames ``a..b-1`` only.

With such a decode (:func:`is_incremental`) the tracks of a window are keyed by the frames it covers,
a window by the frames up to its end and the window before it, and neither key names the whole
input or the window plan (``tracks.tracks_key``, ``windows.windows_key``). So when an input gains
frames (a folder a capture tool keeps writing, a TUM list that grows, a video re-encoded longer)
every window that ends before the old last frame keeps its key and is answered from the store; the
new windows, the last window of before (re-planned: it was cut at the old end) and the stitch from
the first window that changed are computed. An edited frame changes the prefix from that frame on:
the windows that end after it are computed again, and only they.

A window's group stays ``windows/<set>/w###``: a window that is computed again (re-planned, or an
edited frame) replaces the one of before at its path; the stitched results of before are kept.

What is not incremental (the keys of before, whole-input): a decode made before digests (a store
from before this module: its keys are found again as they were; the first growth of such an input
computes everything once), tracks at another resolution (``--track-resolution``: the tracker reads the
input's own pixels, which the digests do not cover) and estimated cameras (``--cameras`` other than
``input``: one estimate over the whole video). The decode itself reads the whole input again when
its files change (its key is the input's fingerprint); the normals and the stitch copy the frames
that cannot have changed from their results of before (:func:`normals_reuse`, :func:`stitch_reuse`).
"""
from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from depthsync_storage import VideoGroup, layout

#: the decode's per-frame digests, beside its frames
FRAME_DIGESTS = "frame_digests"
POSE_DIGESTS = "pose_digests"
#: bytes kept of each frame's sha256
DIGEST_BYTES = 16
#: the version of the incremental keys (a change gives every incremental key a new value)
SCHEME = "1"


def digests(frames: np.ndarray) -> np.ndarray:
    """One digest per frame of ``frames`` (``[n, ...]``, any dtype): uint8 ``[n, DIGEST_BYTES]``, the
    first bytes of the sha256 of the frame's C-contiguous bytes, its shape and dtype."""
    a = np.ascontiguousarray(frames)
    head = f"{a.dtype.str}{a.shape[1:]}".encode()
    out = np.empty((a.shape[0], DIGEST_BYTES), np.uint8)
    for i in range(a.shape[0]):
        out[i] = np.frombuffer(hashlib.sha256(head + a[i].tobytes()).digest()[:DIGEST_BYTES], np.uint8)
    return out


def static_key(height: int, width: int, intrinsics: np.ndarray) -> str:
    """The key of what every frame of a decode shares: its size and intrinsics (exact bytes)."""
    k = np.ascontiguousarray(np.asarray(intrinsics, np.float64))
    return hashlib.sha256(f"static:{SCHEME}:{int(height)}x{int(width)}:".encode() + k.tobytes()).hexdigest()[:16]


def is_incremental(frames_ref: dict[str, Any]) -> bool:
    """Whether a decode's reference carries per-frame digests (one written by this code)."""
    return bool(frames_ref.get("static")) and bool(frames_ref.get("path"))


def tracks_incremental(settings: Any, frames_ref: dict[str, Any]) -> bool:
    """Whether the tracks of a run (``RunSettings``) are keyed window by window on the frames they cover: a
    decode with frame digests, tracked on the decoded frames (not at another resolution)."""
    return is_incremental(frames_ref) and settings.track_resolution is None


def chain(d: np.ndarray) -> list[str]:
    """The prefix keys of digests ``d`` (``[T, n]`` uint8): ``T + 1`` keys, the ``t``-th of rows ``0..t-1``."""
    out = [""]
    h = ""
    for row in np.asarray(d, np.uint8):
        h = hashlib.sha256(h.encode() + row.tobytes()).hexdigest()[:16]
        out.append(h)
    return out


def first_difference(a: np.ndarray, b: np.ndarray) -> int:
    """The first frame whose digest differs between ``a`` and ``b`` (``min(len)`` when one is a prefix of
    the other)."""
    n = min(len(a), len(b))
    if n == 0:
        return 0
    same = (np.asarray(a[:n]) == np.asarray(b[:n])).all(axis=1)
    bad = np.flatnonzero(~same)
    return int(bad[0]) if len(bad) else n


class FrameKeys:
    """The prefix and span keys of one incremental decode (read once from the store)."""

    def __init__(self, frame_digests: np.ndarray, pose_digests: np.ndarray | None = None):
        self.frames = np.asarray(frame_digests, np.uint8)
        self._prefix = chain(self.frames)
        self._poses = chain(pose_digests) if pose_digests is not None else None

    @classmethod
    def read(cls, v: VideoGroup, frames_ref: dict[str, Any]) -> "FrameKeys":
        base = frames_ref["path"]
        poses = v.read(f"{base}/{POSE_DIGESTS}") if v.node(f"{base}/{POSE_DIGESTS}") is not None else None
        return cls(v.read(f"{base}/{FRAME_DIGESTS}"), poses)

    def prefix(self, t: int) -> str:
        return self._prefix[int(t)]

    def pose_prefix(self, t: int) -> str | None:
        return None if self._poses is None else self._poses[int(t)]

    def span(self, a: int, b: int) -> str:
        return hashlib.sha256(b"span" + self.frames[int(a):int(b)].tobytes()).hexdigest()[:16]

    def window(self, end: int, with_poses: bool) -> str:
        """What a window ending at ``end`` is made of: the frames up to ``end`` (and their poses when the
        window reads them: ``post.anchor`` with the input's cameras)."""
        p = self.pose_prefix(end) if with_poses else None
        return self.prefix(end) if p is None else f"{self.prefix(end)}+{p}"


def window_content(v: VideoGroup, frames_ref: dict[str, Any], cfg: Any, end: int, estimated_cameras: bool) -> str:
    """What the window task keys a window ending at ``end`` on when its caller did not say (the flow does:
    :meth:`RunReuse.window`, the same value)."""
    with_poses = bool(cfg.post.anchor and cfg.post.anchor_cameras == "input" and not estimated_cameras)
    return FrameKeys.read(v, frames_ref).window(end, with_poses)


def read_digests(v: VideoGroup, decode_path: str | None) -> np.ndarray | None:
    """The frame digests of the decode at ``decode_path`` when they are there, else None."""
    if not decode_path or v.record(f"{decode_path}/{FRAME_DIGESTS}") is None:
        return None
    return v.read(f"{decode_path}/{FRAME_DIGESTS}")


# ---------------------------------------------------------------------- reuse of frame-wise results
def normals_reuse(v: VideoGroup, frames_ref: dict[str, Any], identity: str, batch: int
                  ) -> tuple[str, int, int] | None:
    """An earlier normals array of the same estimator on an earlier decode of this video whose first
    frames are this decode's: ``(path, frames to copy, first differing frame)``, the most frames first;
    the frames to copy end on a multiple of ``batch`` (the estimator's batches are those of a one-shot
    run: the same values), None when there is none."""
    mine = read_digests(v, frames_ref.get("path"))
    if mine is None:
        return None
    best = None
    for name in v.children(layout.NORMALS):
        path = f"{layout.NORMALS}/{name}"
        rec = v.record(path)
        inc = (rec or {}).get("incremental") or {}
        if not rec or not rec.get("available") or inc.get("identity") != identity \
                or inc.get("static") != frames_ref.get("static"):
            continue
        theirs = read_digests(v, inc.get("decode"))
        if theirs is None:
            continue
        same = first_difference(mine, theirs)
        n = min(same, int(v.shape(path)[0])) // batch * batch
        if n > 0 and (best is None or n > best[1]):
            best = (path, n, same)
    return best


def stitch_reuse(v: VideoGroup, windows_set: str, window_keys: list[str], windows: list[tuple[int, int]],
                 granule: int) -> tuple[str, int, int] | None:
    """An earlier stitched result of the same window set whose first frames are final for this one:
    ``(path, frames to copy, first window that differs)`` with the most frames, or None.

    The frames ``[0, D)`` are copied: the windows before the first one that differs (``j``) are those
    of before, and ``D`` ends a piece of this stitch's schedule (``stitching.iter_stitched``), lies
    before window ``j``'s first frame, and on a granule boundary that the earlier stitch decoded
    whole (``D <= its frames // granule * granule``), so its decoder saw the same latents in the same
    chunks."""
    best = None
    for name in v.children(layout.STITCHED):
        path = f"{layout.STITCHED}/{name}"
        rec = v.record(path)
        if not rec or rec.get("windows_set") != windows_set or not rec.get("window_keys") \
                or rec.get("scale_fusion"):
            continue
        old_keys = list(rec["window_keys"])
        j = 0
        while j < min(len(old_keys), len(window_keys)) and old_keys[j] == window_keys[j]:
            j += 1
        if j == 0 or j >= len(window_keys):
            continue
        T_old = int(rec["windows"][-1][1])
        cap = min(int(windows[j][0]), T_old // granule * granule)
        d = max([0] + [b for b in piece_ends(windows, granule) if b <= cap])
        if d > 0 and (best is None or d > best[1]):
            best = (path, d, j)
    return best


def piece_ends(windows: list[tuple[int, int]], granule: int) -> list[int]:
    """Where ``stitching.iter_stitched`` ends its pieces for ``windows`` (the same rule)."""
    T = windows[-1][1]
    out, done = [], 0
    for k in range(len(windows)):
        final = windows[k + 1][0] if k + 1 < len(windows) else T
        end = final if final == T else final // granule * granule
        if end > done:
            out.append(end)
            done = end
    return out


def copy_frames(v: VideoGroup, src: str, dst, n: int, chunk: int = 32) -> float | None:
    """Frames ``[0, n)`` of array ``src`` into the open array ``dst``; the maximum of what was copied
    (NaN when any value is NaN: the stitch's running maximum), None when ``n`` is 0."""
    vmax = None
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        block = v.read(src, slice(a, b))
        dst[a:b] = block
        m = float(np.max(block))
        vmax = m if vmax is None or m != m or m > vmax else vmax
    return vmax


# ---------------------------------------------------------------------- what the summary says
def reuse_reason(rec: dict[str, Any] | None, window: tuple[int, int], content: str | None, prev_key: str | None,
                 prev_computed: bool) -> str:
    """Why window ``window`` is computed, from the record at its path before the run (``rec``)."""
    if rec is None:
        return "not in the store"
    if [int(rec.get("start", -1)), int(rec.get("end", -1))] != [int(window[0]), int(window[1])]:
        return "re-planned"
    if content is not None and rec.get("content") not in (None, content):
        return "frames changed"
    if prev_computed or rec.get("prev_key") != prev_key:
        return "previous window recomputed"
    return "settings changed"


def reuse_line(reused: int, reasons: dict[str, int]) -> str:
    """``windows: 7 reused, 3 computed (2 new, 1 re-planned)``."""
    computed = sum(reasons.values())
    why = ", ".join(f"{n} {r}" for r, n in sorted(reasons.items(), key=lambda kv: -kv[1]))
    return f"windows: {reused} reused, {computed} computed" + (f" ({why})" if why else "")


class RunReuse:
    """One run's incremental keys and its tally of reused windows (the flow's side of this module).

    ``span(w)`` / ``window(w)``: the ``content`` of window ``w``'s tracks and denoise calls (None without
    incremental keys: the calls' keys are those of before); ``before(i, w, prev_key)``, called before
    window ``i`` runs, reads what its path held; ``after(i, cached)`` counts it; ``line()`` says it all.
    """

    def __init__(self, v: VideoGroup | None, frames_ref: dict[str, Any], tracks: bool, with_poses: bool,
                 why_not: str | None = None):
        self.v = v
        self.keys = FrameKeys.read(v, frames_ref) if v is not None and is_incremental(frames_ref) else None
        self.tracks = tracks and self.keys is not None
        self.with_poses = with_poses
        self.why_not = why_not if self.keys is not None else (
            why_not or "its decode holds no frame digests (made before incremental keys): keys of the whole input")
        # an earlier decode of this video without digests: its windows were keyed on the whole input
        self.legacy = self.keys is not None and any(
            v.record(f"{layout.DECODED}/{k}/{layout.FRAMES}") is not None
            and v.node(f"{layout.DECODED}/{k}/{FRAME_DIGESTS}") is None for k in v.children(layout.DECODED))
        self.reused = 0
        self.reasons: dict[str, int] = {}
        self._pending: str | None = None
        self._prev_computed = False

    def span(self, w: tuple[int, int]) -> str | None:
        return self.keys.span(w[0], w[1]) if self.tracks else None

    def window(self, w: tuple[int, int]) -> str | None:
        return self.keys.window(w[1], self.with_poses) if self.keys is not None else None

    def before(self, windows_set: str, index: int, w: tuple[int, int], prev_key: str | None) -> None:
        path = f"{layout.WINDOWS}/{windows_set}/{layout.window_name(index)}"
        rec = self.v.record(path) if self.v is not None else None
        if index == 0 and self.legacy:  # the old decode's reason holds only for a set this run starts
            self.legacy = not self.v.children(f"{layout.WINDOWS}/{windows_set}")
        self._pending = reuse_reason(rec, w, self.window(w), prev_key, self._prev_computed)
        if rec is None and self.legacy:
            self._pending = "earlier results keyed on the whole input (made before incremental keys)"

    def after(self, cached: bool) -> None:
        if cached:
            self.reused += 1
        else:
            why = self._pending or "not in the store"
            self.reasons[why] = self.reasons.get(why, 0) + 1
        self._prev_computed = not cached
        self._pending = None

    def line(self) -> str:
        return summary_line(self.summary())

    def summary(self) -> dict[str, Any]:
        return {"reused": self.reused, "computed": dict(self.reasons), "incremental": self.keys is not None
                and not self.why_not, **({"why_not": self.why_not} if self.why_not else {})}


def summary_line(summary: dict[str, Any]) -> str:
    """A run's ``windows_reused`` (:meth:`RunReuse.summary`) in one line."""
    out = reuse_line(int(summary.get("reused", 0)), dict(summary.get("computed") or {}))
    return out if not summary.get("why_not") else f"{out}; not incremental: {summary['why_not']}"


def why_not_incremental(settings: Any, frames_ref: dict[str, Any], estimated_cameras: bool) -> str | None:
    """Why a run's windows are keyed on the whole input although its decode has digests, or None."""
    cfg = settings.method()
    geo = bool(cfg.geometry.enabled or cfg.post.geometry or cfg.post.anchor)
    if geo and not tracks_incremental(settings, frames_ref):
        return "tracks at another resolution (--track-resolution) read the input's own pixels"
    if estimated_cameras:
        return "estimated cameras (--cameras) are one estimate over the whole video"
    return None


def run_reuse(settings: Any, video_id: str, frames_ref: dict[str, Any], estimated_cameras: bool) -> RunReuse:
    """The :class:`RunReuse` of one run of ``video_id`` (``settings``: its ``RunSettings``)."""
    from depthsync_storage import DepthStore

    cfg = settings.method()
    v = DepthStore.open(settings.store).video(video_id) if is_incremental(frames_ref) else None
    with_poses = bool(cfg.post.anchor and cfg.post.anchor_cameras == "input" and not estimated_cameras)  # as above
    return RunReuse(v, frames_ref, tracks_incremental(settings, frames_ref), with_poses,
                    why_not_incremental(settings, frames_ref, estimated_cameras))
