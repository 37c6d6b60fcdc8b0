"""The in-memory form of an input (:class:`VideoInput`), the input error, and the helpers every
reader shares: natural frame order, frame selection, intrinsics files, image and depth PNG reading,
resizing with the intrinsics scaled.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


TUM_INTRINSICS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}


ROS_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)


SEVEN_SCENES_INTRINSICS = (585.0, 585.0, 320.0, 240.0)


TUM_DEPTH_SCALE = 5000.0


_TUM_MAX_POSE_DT = 0.1


_EXPECTED = ("a video file (" + ", ".join(VIDEO_SUFFIXES) + ") or a folder of frames "
             "(images, TUM RGB-D, 7-Scenes, or the generic rgb/ + depth/ format)")


class InputError(ValueError):
    """An input video or folder that cannot be read; the message names the path and what was expected."""


@dataclass
class VideoInput:
    """Frames and optional ground truth of one video.

    frames: uint8 ``[T,H,W,3]`` RGB (storage boundary). intrinsics: float64 ``[3,3]`` at the output
    resolution, or None. gt_depth: float32 ``[T,H,W]`` metres, 0 = invalid, or None. gt_poses:
    float64 ``[T,4,4]`` camera-to-world, or None. kind: ``video``, ``tum``, ``7scenes``, ``generic``
    or ``images``. source: the path. fps: frames per second of the returned (strided) sequence.
    """

    frames: np.ndarray
    intrinsics: np.ndarray | None
    gt_depth: np.ndarray | None
    gt_poses: np.ndarray | None
    kind: str
    source: str
    fps: float
    settings: dict = field(default_factory=dict)
    timestamps: np.ndarray | None = None
    files: list = field(default_factory=list, repr=False)
    _hash: str | None = field(default=None, repr=False)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def rgb_float(self) -> torch.Tensor:
        """Frames as torch float32 ``[T,3,H,W]`` in ``[0,1]``."""
        return torch.from_numpy(self.frames).permute(0, 3, 1, 2).float().div_(255.0).contiguous()

    def content_hash(self) -> str:
        """sha256 (hex) over the bytes of the files read (frames, depth, poses, calibration; for a
        video, the video file) and the reading settings. Computed on first use, then cached."""
        if self._hash is None:
            h = hashlib.sha256()
            h.update(json.dumps({"kind": self.kind, **self.settings}, sort_keys=True, default=str).encode())
            for f in self.files:
                p = Path(f)
                h.update(p.name.encode() + b"\0")
                with open(p, "rb") as fh:
                    for block in iter(lambda: fh.read(1 << 20), b""):
                        h.update(block)
            self._hash = h.hexdigest()
        return self._hash


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _natural_key(p: Path):
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def _list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                   and not p.name.startswith(".")), key=_natural_key)


def _select(n: int, stride: int, max_frames: int | None) -> list[int]:
    idx = list(range(0, n, stride))
    return idx[:max_frames] if max_frames is not None else idx


def _K(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _read_intrinsics(path: Path) -> np.ndarray:
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: could not parse intrinsics; expected 'fx fy cx cy' or a 3x3 matrix") from None
    if vals.size == 4:
        return _K(*vals)
    if vals.size == 9:
        return vals.reshape(3, 3)
    raise InputError(f"{path}: expected 4 numbers (fx fy cx cy) or 9 (a 3x3 matrix), found {vals.size}")


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: unreadable image; expected a PNG or JPEG colour frame")
    return img[..., ::-1]


def _read_depth_png(path: Path) -> np.ndarray:
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise InputError(f"{path}: unreadable depth image; expected a 16-bit PNG")
    if d.ndim != 2 or d.dtype != np.uint16:
        raise InputError(f"{path}: depth must be a single-channel 16-bit PNG, got {d.dtype} with shape {d.shape}")
    return d


def _stack_same(frames: list[np.ndarray], files: Sequence[Path], what: str) -> np.ndarray:
    shape0 = frames[0].shape
    for f, p in zip(frames, files):
        if f.shape != shape0:
            raise InputError(f"{p}: {what} of shape {f.shape[:2]}, expected {shape0[:2]} like {files[0].name}")
    return np.stack(frames)


def _target_size(resolution, H: int, W: int) -> tuple[int, int]:
    if resolution is None:
        return H, W
    if isinstance(resolution, (int, np.integer)) and not isinstance(resolution, bool):
        w = int(resolution)
        return max(1, int(round(H * w / W))), w
    h, w = resolution
    return int(h), int(w)


def _resize(vi: VideoInput, resolution) -> VideoInput:
    T, H, W, _ = vi.frames.shape
    h, w = _target_size(resolution, H, W)
    if (h, w) == (H, W):
        return vi
    vi.frames = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in vi.frames])
    if vi.gt_depth is not None:
        vi.gt_depth = np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) for d in vi.gt_depth])
    if vi.intrinsics is not None:
        sx, sy = w / W, h / H
        K = vi.intrinsics.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        vi.intrinsics = K
    return vi


def _check_args(path, resolution, stride, max_frames) -> None:
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise InputError(f"{path}: stride must be an integer >= 1, got {stride!r}")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer))
                                   or max_frames < 1):
        raise InputError(f"{path}: max_frames must be None or an integer >= 1, got {max_frames!r}")
    if resolution is not None:
        ok = False
        if isinstance(resolution, (int, np.integer)) and not isinstance(resolution, bool):
            ok = resolution >= 8
        elif isinstance(resolution, (tuple, list)) and len(resolution) == 2:
            ok = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 8 for v in resolution)
        if not ok:
            raise InputError(f"{path}: resolution must be None, a width >= 8 or (height, width) >= 8, got {resolution!r}")
