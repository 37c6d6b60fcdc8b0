"""Built-in camera estimators (the ``cameras`` plugin kind, ``--cameras NAME``).

* ``input``: the input's own poses (a dataset's, the generic folder format's ``poses.txt``), what
  ``known-cameras`` has always used; the flow reads them from the decode, so a run with it has the keys
  of a run from before camera estimators.
* ``file``: a reconstruction the user already has, ``path=`` a COLMAP model folder (text or binary), a TUM
  trajectory or a ``poses.txt`` (``depthsync_tasks.geometry.cameras_io``).
* ``colmap``: structure from motion with pycolmap (``plugins/builtin/colmap.py``).

The cameras from the tracks (``tracked-cameras``, ``post.anchor_cameras = "tracks"``) are not an estimator:
that odometry runs inside the anchoring, window after window, on the window's tracks and starting from the
cameras the previous window's anchoring gave its overlap (``depthsync_tasks.method.anchoring._odometry``),
so it is no function of the frames alone.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from depthsync_tasks.protocols import Cameras

INPUT_CAMERAS_VERSION = "1"
FILE_CAMERAS_VERSION = "1"


class InputCameras:
    """``input``: the poses the input came with (``poses``), the input's intrinsics (or, without them,
    the decode's default camera). The flow hands it the decoded poses itself (``reads_input``)."""

    name = "input"
    version = INPUT_CAMERAS_VERSION
    #: the flow reads the decode's poses for it and passes them as ``poses``
    reads_input = True

    def estimate(self, frames: np.ndarray, intrinsics: np.ndarray | None = None, workdir: str | None = None,
                 poses: np.ndarray | None = None) -> Cameras:
        T, H, W = (int(v) for v in frames.shape[:3])
        if poses is None:
            raise ValueError("camera estimator 'input': this input has no camera poses (the generic folder "
                             "format's poses.txt, a dataset's poses); expected --cameras colmap or --cameras file "
                             "path=...")
        c2w = np.array(poses, dtype=np.float64)
        if c2w.shape != (T, 4, 4):
            raise ValueError(f"camera estimator 'input': the input's poses have shape {c2w.shape}, expected "
                             f"({T}, 4, 4)")
        registered = np.isfinite(c2w).all(axis=(1, 2))
        if intrinsics is None:
            from depthsync_tasks.geometry import default_intrinsics

            K, source = default_intrinsics(H, W), "default"
        else:
            K, source = np.asarray(intrinsics, np.float64), "input"
        return Cameras(c2w, K, registered, {"source": "input", "intrinsics": source})


def file_version(path: Any = None, **_: Any) -> str:
    """``"<code version>+<sha256[:12] of the file(s)>"``: a cache key follows the file's content."""
    h = hashlib.sha256()
    p = Path(str(path)) if path is not None else None
    if p is None or not p.exists():
        return f"{FILE_CAMERAS_VERSION}+nofile"
    files = sorted(f for f in p.iterdir() if f.is_file()) if p.is_dir() else [p]
    for f in files:
        if p.is_dir() and f.name not in ("cameras.txt", "images.txt", "cameras.bin", "images.bin"):
            continue
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return f"{FILE_CAMERAS_VERSION}+{h.hexdigest()[:12]}"


class FileCameras:
    """``file``: options ``path`` (a COLMAP model folder, text or binary; a TUM trajectory, ``.txt`` lines of
    8 numbers; or a ``poses.txt``, lines of 16), ``first`` and ``step`` (which entry frame 0 is and how many
    entries one frame advances, as the run's ``--stride``: for a COLMAP model, image numbers in the file
    names, ``first`` defaulting to the smallest; for a trajectory, line numbers from 0), ``format``
    (``auto``, ``colmap``, ``tum``, ``poses``)."""

    name = "file"

    def __init__(self, path: str | None = None, first: int | None = None, step: int = 1, format: str = "auto"):
        if path is None:
            raise ValueError("file: expected the option path=PATH (a COLMAP model folder, a TUM trajectory or a "
                             "poses.txt)")
        if not os.path.exists(str(path)):
            raise FileNotFoundError(f"file: path {str(path)!r} does not exist")
        if format not in ("auto", "colmap", "tum", "poses"):
            raise ValueError(f"file: format must be auto, colmap, tum or poses, got {format!r}")
        if not isinstance(step, int) or isinstance(step, bool) or step < 1:
            raise ValueError(f"file: step must be an integer >= 1, got {step!r}")
        if first is not None and (not isinstance(first, int) or isinstance(first, bool) or first < 0):
            raise ValueError(f"file: first must be an integer >= 0, got {first!r}")
        self.path, self.first, self.step, self.format = Path(str(path)), first, step, format
        self.version = file_version(path)

    def _format(self) -> str:
        if self.format != "auto":
            return self.format
        if self.path.is_dir():
            return "colmap"
        for line in self.path.read_text().splitlines():
            if line.strip() and not line.lstrip().startswith("#"):
                n = len(line.split())
                if n == 8:
                    return "tum"
                if n == 16:
                    return "poses"
                break
        from depthsync_tasks.geometry.cameras_io import CameraFileError

        raise CameraFileError(f"{self.path}: not a COLMAP model folder, a TUM trajectory (8 numbers a line) or a "
                              "poses.txt (16 numbers a line)")

    def estimate(self, frames: np.ndarray, intrinsics: np.ndarray | None = None,
                 workdir: str | None = None) -> Cameras:
        from depthsync_tasks.geometry import cameras_io

        T, H, W = (int(v) for v in frames.shape[:3])
        fmt = self._format()
        info: dict[str, Any] = {"source": str(self.path), "format": fmt}
        if fmt == "colmap":
            poses, K, reg, more = cameras_io.colmap_cameras(self.path, T, (H, W), self.first, self.step)
            info.update(more)
            info["intrinsics"] = "file"
            if intrinsics is not None:  # the input's own camera wins over the model's
                K, info["intrinsics"] = np.asarray(intrinsics, np.float64), "input"
        else:
            c2w = cameras_io.read_tum(self.path)[1] if fmt == "tum" else cameras_io.read_poses_txt(self.path)
            poses, reg = cameras_io.sequence_cameras(c2w, T, self.first or 0, self.step)
            info["entries"] = len(c2w)
            if intrinsics is None:
                from depthsync_tasks.geometry import default_intrinsics

                K, info["intrinsics"] = default_intrinsics(H, W), "default"
            else:
                K, info["intrinsics"] = np.asarray(intrinsics, np.float64), "input"
        if not reg.any():
            info["why"] = f"{self.path}: no pose for any of the {T} frames"
        return Cameras(poses, K, reg, info)
