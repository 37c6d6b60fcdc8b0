"""The in-memory form of an input (:class:`VideoInput`), the input error, and the helpers every
reader shares: natural frame order, frame selection, intrinsics files, image and depth PNG reading,
resizing with the intrinsics scaled.
"""
from __future__ import annotations

import contextlib
import contextvars
import hashlib
import json
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:  # OpenCV and torch are imported where frames are read or made tensors: opening an input
    import torch  # (its kind, its files, a fingerprint) needs neither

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


TUM_MAX_POSE_DT = 0.1


EXPECTED_INPUT = ("a video file (" + ", ".join(VIDEO_SUFFIXES) + ") or a folder of frames "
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
        import torch

        return torch.from_numpy(np.asarray(self.frames)).permute(0, 3, 1, 2).float().div_(255.0).contiguous()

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
def natural_key(p: Path):
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                   and not p.name.startswith(".")), key=natural_key)


def select_frames(n: int, stride: int, max_frames: int | None) -> list[int]:
    idx = list(range(0, n, stride))
    return idx[:max_frames] if max_frames is not None else idx


def intrinsics_matrix(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def read_intrinsics(path: Path) -> np.ndarray:
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise InputError(f"{path}: could not parse intrinsics; expected 'fx fy cx cy' or a 3x3 matrix") from None
    if not np.isfinite(vals).all():
        raise InputError(f"{path}: non-finite intrinsics; expected finite 'fx fy cx cy' or a 3x3 matrix")
    if vals.size == 4:
        K = intrinsics_matrix(*vals)
    elif vals.size == 9:
        K = vals.reshape(3, 3)
    else:
        raise InputError(f"{path}: expected 4 numbers (fx fy cx cy) or 9 (a 3x3 matrix), found {vals.size}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):  # a zero or negative focal length projects nothing sensible
        raise InputError(f"{path}: focal lengths fx={K[0, 0]:g} fy={K[1, 1]:g}; expected both > 0 (in pixels)")
    return K


# ----------------------------------------------------------------------------------------------
# headers only: the cheap up-front check (``readers.check_input``) runs the readers on image headers
# ----------------------------------------------------------------------------------------------
#: set inside :func:`headers_only`: path -> (H, W) of every image seen, and (what -> shape)
_HEADERS: contextvars.ContextVar[dict | None] = contextvars.ContextVar("depthsync_headers_only", default=None)
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


@contextlib.contextmanager
def headers_only():
    """Within this context the image readers read only headers (PNG IHDR and its IEND trailer,
    JPEG SOF) and return tiny placeholder arrays; sizes are compared as in a full read. Yields
    the record ``{"shapes": {path: (H, W)}, "what": {what: (H, W)}}``."""
    state: dict = {"shapes": {}, "what": {}}
    token = _HEADERS.set(state)
    try:
        yield state
    finally:
        _HEADERS.reset(token)


#: the most pixels a frame may have (128 Mpx, e.g. 16384x8192; 8K video is 33 Mpx): a PNG or JPEG
#: header stating more is refused by the header check, before anything decodes it
MAX_FRAME_PIXELS = 1 << 27


class FrameTooLarge(InputError):
    """A frame whose header states more pixels than :data:`MAX_FRAME_PIXELS` (or none)."""


def _bounded(path: Path, info: dict) -> dict:
    h, w = int(info["height"]), int(info["width"])
    if h < 1 or w < 1 or h * w > MAX_FRAME_PIXELS:
        raise FrameTooLarge(f"{path}: its header states a {w}x{h} frame ({h * w / 1e6:.0f} Mpx); expected at least "
                         f"1x1 and at most {MAX_FRAME_PIXELS / 2**20:.0f} Mpx (MAX_FRAME_PIXELS)")
    return info


def image_header(path: Path) -> dict:
    """``{"format", "height", "width", "bit_depth", "channels"}`` from a PNG or JPEG header;
    :class:`InputError` for anything else or a PNG cut short (no IEND trailer)."""
    try:
        with open(path, "rb") as f:
            head = f.read(65536)
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 12))
            tail = f.read(12)
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror}); expected a PNG or JPEG image") from None
    if head.startswith(_PNG_SIG) and len(head) >= 29 and head[12:16] == b"IHDR":
        w, h, depth, colour = struct.unpack(">IIBB", head[16:26])
        if tail != _PNG_END:
            raise InputError(f"{path}: truncated or corrupt PNG (no IEND trailer after {size} bytes); "
                             "expected a complete image")
        channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(colour, 0)
        return _bounded(path, {"format": "png", "height": h, "width": w, "bit_depth": depth, "channels": channels})
    if head.startswith(b"\xff\xd8"):
        i = 2
        while i + 9 < len(head):
            if head[i] != 0xFF:
                i += 1
                continue
            marker = head[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7 or marker == 0xFF:
                i += 1 if marker == 0xFF else 2
                continue
            seg = struct.unpack(">H", head[i + 2:i + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                depth, h, w, channels = struct.unpack(">BHHB", head[i + 4:i + 10])
                return _bounded(path, {"format": "jpeg", "height": h, "width": w, "bit_depth": depth,
                                       "channels": channels})
            i += 2 + seg
        raise InputError(f"{path}: corrupt JPEG (no frame header); expected a PNG or JPEG image")
    raise InputError(f"{path}: not a PNG or JPEG image (unknown header); expected a PNG or JPEG colour frame")


def read_rgb(path: Path) -> np.ndarray:
    state = _HEADERS.get()
    if state is not None:
        info = image_header(path)
        state["shapes"][str(path)] = (info["height"], info["width"])
        return np.zeros((1, 1, 3), np.uint8)
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: unreadable image; expected a PNG or JPEG colour frame")
    return img[..., ::-1]


def read_depth_png(path: Path) -> np.ndarray:
    state = _HEADERS.get()
    if state is not None:
        info = image_header(path)
        if info["format"] != "png" or info["bit_depth"] != 16 or info["channels"] != 1:
            raise InputError(f"{path}: depth must be a single-channel 16-bit PNG, got a {info['format']} with "
                             f"{info['channels']} channel(s) of {info['bit_depth']} bits")
        state["shapes"][str(path)] = (info["height"], info["width"])
        return np.zeros((1, 1), np.uint16)
    import cv2

    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        raise InputError(f"{path}: unreadable depth image; expected a 16-bit PNG")
    if d.ndim != 2 or d.dtype != np.uint16:
        raise InputError(f"{path}: depth must be a single-channel 16-bit PNG, got {d.dtype} with shape {d.shape}")
    return d


def _stack_same(frames: list[np.ndarray], files: Sequence[Path], what: str) -> np.ndarray:
    state = _HEADERS.get()
    if state is not None:
        shapes = [state["shapes"][str(p)] for p in files]
        for shp, p in zip(shapes, files):
            if shp != shapes[0]:
                raise InputError(f"{p}: {what} of shape {shp}, expected {shapes[0]} like {files[0].name}")
        state["what"][what] = shapes[0]
        return np.zeros((len(frames),) + frames[0].shape, frames[0].dtype)
    shape0 = frames[0].shape
    for f, p in zip(frames, files):
        if f.shape != shape0:
            raise InputError(f"{p}: {what} of shape {f.shape[:2]}, expected {shape0[:2]} like {files[0].name}")
    return np.stack(frames)


#: set inside :func:`resize_on_read`: the target resolution and, per kind of frame (``what``), the
#: native ``(H, W)`` of the frames read
_RESIZE: contextvars.ContextVar[dict | None] = contextvars.ContextVar("depthsync_resize_on_read", default=None)


@contextlib.contextmanager
def resize_on_read(resolution):
    """Within this context :func:`read_frames` resizes every frame to ``resolution`` as it is read
    (colour ``INTER_AREA``, depth nearest neighbour, as :func:`resize_input`), so that only one
    native-size frame is held at a time. Yields ``{"native": {what: (H, W)}}``: the frames' own size,
    which :func:`resize_input` then scales the intrinsics from."""
    state: dict = {"resolution": resolution, "native": {}}
    token = _RESIZE.set(state if resolution is not None else None)
    try:
        yield state
    finally:
        _RESIZE.reset(token)


def _sized_reader(reader, what: str, files: Sequence[Path]):
    """``reader`` resizing each frame as it is read (inside :func:`resize_on_read`), after checking
    that its native size is the first frame's; ``reader`` itself outside."""
    state = _RESIZE.get()
    if state is None or _HEADERS.get() is not None:
        return reader

    def read(p: Path) -> np.ndarray:
        f = reader(p)
        native = state["native"].setdefault(what, tuple(f.shape[:2]))
        if tuple(f.shape[:2]) != native:
            raise InputError(f"{p}: {what} of shape {f.shape[:2]}, expected {native} like {files[0].name}")
        h, w = _target_size(state["resolution"], *native)
        if (h, w) == native:
            return f
        import cv2

        interp = cv2.INTER_NEAREST if f.ndim == 2 else cv2.INTER_AREA  # depth: nearest, as resize_input
        return cv2.resize(f, (w, h), interpolation=interp)

    return read


def read_frames(files: Sequence[Path], reader, what: str):
    """The frames of ``files`` (one ``reader(path)`` each) stacked, checked to share one size; inside
    ``lazy.lazy_reading()`` a :class:`~depthsync_tasks.inputs.lazy.LazyFrames` that reads a range of
    them when asked (the same check on each read); inside :func:`resize_on_read` each frame resized
    as it is read."""
    from depthsync_tasks.inputs.lazy import LazyFrames, is_lazy

    files = list(files)
    reader = _sized_reader(reader, what, files)
    if not is_lazy() or _HEADERS.get() is not None:
        return _stack_same([reader(p) for p in files], files, what)
    first = reader(files[0])

    def read(a: int, b: int) -> np.ndarray:
        out = [first if k == 0 else reader(files[k]) for k in range(a, b)]
        for f, p in zip(out, files[a:b]):
            if f.shape != first.shape:
                raise InputError(f"{p}: {what} of shape {f.shape[:2]}, expected {first.shape[:2]} like {files[0].name}")
        return np.stack(out)

    return LazyFrames(len(files), first.shape, first.dtype, read)


def map_frames(frames, fn, frame_shape=None, dtype=None):
    """``fn(frames)`` for an array; for lazy frames, ``fn`` applied on read (``frame_shape`` and
    ``dtype`` of the result when known, else ``LazyFrames.map`` reads the first frame for them)."""
    from depthsync_tasks.inputs.lazy import LazyFrames

    return frames.map(fn, frame_shape, dtype) if isinstance(frames, LazyFrames) else fn(frames)


def _target_size(resolution, H: int, W: int) -> tuple[int, int]:
    if resolution is None:
        return H, W
    if isinstance(resolution, (int, np.integer)) and not isinstance(resolution, bool):
        w = int(resolution)
        return max(1, int(round(H * w / W))), w
    h, w = resolution
    return int(h), int(w)


def resize_input(vi: VideoInput, resolution, native: tuple[int, int] | None = None) -> VideoInput:
    """``vi`` at ``resolution`` with its intrinsics scaled; ``native``: the frames' own ``(H, W)``
    when the reader already resized them as it read (:func:`resize_on_read`): only the intrinsics
    are scaled then."""
    T, H, W, _ = vi.frames.shape
    h, w = _target_size(resolution, H, W)
    if native is not None and tuple(native) != (H, W):
        (H, W), (h, w) = tuple(native), (H, W)
        return _scale_intrinsics(vi, H, W, h, w)
    if (h, w) == (H, W):
        return vi
    import cv2

    vi.frames = map_frames(vi.frames,
                           lambda x: np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in x]),
                           (h, w) + tuple(vi.frames.shape[3:]), vi.frames.dtype)
    if vi.gt_depth is not None:
        vi.gt_depth = map_frames(vi.gt_depth,
                             lambda x: np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) for d in x]),
                             (h, w), vi.gt_depth.dtype)
    return _scale_intrinsics(vi, H, W, h, w)


def _scale_intrinsics(vi: VideoInput, H: int, W: int, h: int, w: int) -> VideoInput:
    if vi.intrinsics is not None:
        sx, sy = w / W, h / H
        K = vi.intrinsics.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        vi.intrinsics = K
    return vi


def check_args(path, resolution, stride, max_frames) -> None:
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
            raise InputError(f"{path}: resolution must be None, a width >= 8 or (height, width) >= 8, "
                             f"got {resolution!r}")
