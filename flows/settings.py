"""Run settings (what to run, where) beside the method configuration (how), and the cache keys.

Cache keys are short hashes of exactly what a task reads:

====================  ==========================================================================
task                  key made of
====================  ==========================================================================
decode                the input's fingerprint (path, sizes, mtimes), resolution request, stride,
                      max frames; it records the input's content hash (``VideoInput.content_hash``)
normals               content hash, processing size, normal estimator name + version + options
cameras               content hash, size, camera estimator name + version + options, and whether the
                      input's intrinsics were handed to it (only with ``--cameras`` other than ``input``)
tracks (window k)     content hash, size, window plan, tracker name + version + options, k
window k              content hash, size, model name + version + options, the configuration the
                      sampler reads (``Config.window_hash`` and ``post``), the tracks and normals
                      keys when geometry is used, the cameras key when estimated, and window k-1's key
stitch                the last window's key and the disparity -> depth conversion
evaluate              the stitch key and the metrics' version
====================  ==========================================================================

So swapping the tracker recomputes tracks and what reads them (windows, stitch, metrics), and
changing the preset recomputes windows and after, never decode, normals or tracks.
"""
from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import asdict, dataclass, field
from typing import Any

from depthsync_flows.components import ComponentSpec

from depthsync_tasks.method.config import Config
from depthsync_tasks.method.hashing import stable_hash

#: bump when what a task writes changes, so old results are recomputed
#: "decode" 2: videos read upright (their display rotation applied), so no decode made sideways is reused, and
#: a store's earlier decode requests resolve again (a wide input's default keeps its aspect ratio)
TASK_VERSIONS = {"decode": "2", "normals": "1", "tracks": "1", "window": "1", "stitch": "1", "evaluate": "2",
                 "cameras": "1"}


@dataclass
class RunSettings:
    """Everything a video run needs apart from the input path; JSON-able (``to_dict``)."""

    store: str
    config: dict[str, Any] = field(default_factory=lambda: Config().to_dict())
    model: dict[str, Any] = field(default_factory=lambda: {"kind": "model", "name": "toy-svd", "options": {}})
    tracker: dict[str, Any] = field(default_factory=lambda: {"kind": "tracker", "name": "lk", "options": {}})
    normals: dict[str, Any] = field(default_factory=lambda: {"kind": "normals", "name": "none", "options": {}})
    #: the camera estimator of the configurations that use cameras (``post.anchor``); None: the input's poses
    #: (``input``, read from the decode with no camera task, the keys of before camera estimators)
    cameras: dict[str, Any] | None = None
    #: with ``cameras`` None, the estimator for an input without poses (the command line's ``colmap`` when
    #: pycolmap is installed); None: such a run is refused, as before camera estimators
    default_cameras: str | None = None
    #: ``[H, W]``, ``[None, W]`` (height from the aspect ratio) or None (the model's default)
    resolution: list[int | None] | None = None
    #: the resolution the tracker sees: None (the processing resolution, the decoded frames),
    #: ``"native"`` (the input's own), ``"xN"`` (N times the processing resolution) or ``[H, W]`` /
    #: ``[None, W]``; the tracks are stored in
    #: processing-resolution pixels whatever it is
    track_resolution: str | list[int | None] | None = None
    stride: int = 1
    max_frames: int | None = None

    def method(self) -> Config:
        """The method configuration; with estimated cameras (``estimated_cameras``) and the anchoring on
        them, with the gates of estimated cameras for the ones it leaves off (``presets.with_camera_gates``)."""
        cfg = Config.from_dict(self.config)
        if self.estimated_cameras() and cfg.post.anchor and cfg.post.anchor_cameras == "input":
            from depthsync_tasks.method.presets import with_camera_gates

            return with_camera_gates(cfg)
        return cfg

    def spec(self, kind: str) -> ComponentSpec:
        cameras = self.cameras or {"kind": "cameras", "name": "input", "options": {}}
        return ComponentSpec.from_dict({"model": self.model, "tracker": self.tracker, "normals": self.normals,
                                        "cameras": cameras}[kind])

    def estimated_cameras(self) -> bool:
        """Whether the cameras come from a camera task (an estimator other than ``input``)."""
        return self.cameras is not None and self.cameras.get("name") != "input"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunSettings":
        return cls(**d)


def key(*parts: Any) -> str:
    """A 16-hex-digit cache key of ``parts`` (canonical JSON)."""
    return stable_hash(list(parts))


#: the most files an input folder's fingerprint stats (about a second of ``stat`` calls); past it the
#: fingerprint cannot vouch for every file, so it is made unique to the call (decoded again, said once)
FINGERPRINT_MAX_FILES = 2_000_000
_fingerprint_warned: set[str] = set()


def fingerprint(path: str, max_entries: int | None = None) -> str:
    """A cheap identity of an input on disk: resolved path, and size + mtime of every file in it.

    It decides whether decoding can be skipped; everything downstream is keyed on the decoded
    content's hash, so touching a file re-decodes it but recomputes nothing else. A folder of more
    than ``max_entries`` files (default :data:`FINGERPRINT_MAX_FILES`) gets a fingerprint that
    matches nothing, so that an edit to a file it did not see can never reuse a stale decode; a
    warning on the ``depthsync.inputs`` logger says so, once per folder.
    """
    limit = FINGERPRINT_MAX_FILES if max_entries is None else max_entries
    p = os.path.realpath(path)
    h = hashlib.sha256(p.encode())
    if os.path.isfile(p):
        st = os.stat(p)
        h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
    else:
        n = 0
        for root, dirs, files in os.walk(p):
            dirs.sort()
            for f in sorted(files):
                fp = os.path.join(root, f)
                try:
                    st = os.stat(fp)
                except OSError:
                    continue
                h.update(f"{os.path.relpath(fp, p)}:{st.st_size}:{st.st_mtime_ns};".encode())
                n += 1
                if n > limit:
                    if p not in _fingerprint_warned:
                        _fingerprint_warned.add(p)
                        logging.getLogger("depthsync.inputs").warning(
                            "%s: more than %d files, too many for the input fingerprint to follow; its decode is "
                            "never reused (each run decodes it again; what follows the decode stays cached)", p, limit)
                    return os.urandom(8).hex()
    return h.hexdigest()[:16]
