"""Reading videos and RGB-D sequences into one in-memory form, :class:`VideoInput`.

``open_input(path, resolution=None, stride=1, max_frames=None)`` recognises, in this order:

1. **Video files** ``.mp4 .mov .avi .mkv .webm .m4v``: decoded with PyAV, falling back to OpenCV.
2. **TUM RGB-D folders** (also the Bonn RGB-D Dynamic format): ``rgb.txt`` (``timestamp filename``),
   optional ``depth.txt`` and ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world).
   Each colour frame takes the depth frame nearest in time and the pose interpolated between the two
   nearest ground-truth samples (linear in translation, slerp in rotation; nearest sample at the
   ends; no pose when the nearest sample is more than 0.1 s away). Depth is ``value / 5000`` metres.
   Intrinsics: ``intrinsics.txt`` if present, else TUM's calibration picked from the folder name
   (``fr1``/``freiburg1``: 517.3 516.5 318.6 255.3; ``fr2``: 520.9 521.0 325.1 249.7;
   ``fr3``: 535.4 539.2 320.1 247.6), else the ROS default 525 525 319.5 239.5.
3. **7-Scenes folders** (also SUN3D / 3DMatch ``seq-XX`` folders): ``frame-XXXXXX.color.jpg|png``,
   optional ``frame-XXXXXX.depth.png`` (uint16 millimetres, 0 and 65535 invalid) and
   ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world). Intrinsics from ``camera-intrinsics.txt``
   (3x3 matrix or ``fx fy cx cy``), else 585 585 320 240.
4. **The generic folder format** (written by ``synthetic.SyntheticScene.write_folder``)::

       folder/
         rgb/ or color/    colour frames, .png / .jpg / .jpeg, in sorted (natural) name order
         depth/            optional: one 16-bit PNG per colour frame, in the same order;
                           metres = value / depth_scale, 0 = invalid
         meta.json         optional: {"depth_scale": 1000.0, "fps": 30.0}; depth_scale defaults to
                           1000 (millimetres), fps to 30
         poses.txt         optional: one camera-to-world 4x4 matrix per line, row-major, 16 numbers,
                           one line per colour frame
         intrinsics.txt    optional: "fx fy cx cy" (or a 3x3 matrix) at the colour frames' resolution

   Camera axes: x right, y down, z forward; pixel centres at integer coordinates (OpenCV).
5. **Folders of images**: ``.png .jpg .jpeg`` at the top level, in natural name order, with an optional
   ``intrinsics.txt``.

``stride`` keeps every ``stride``-th frame and ``max_frames`` caps the count (after the stride);
only the kept frames are read. ``resolution`` is ``(H, W)`` or an int (the target width, aspect kept):
colour is resized with ``INTER_AREA``, depth with nearest neighbour, and the intrinsics are scaled
(``f' = f * s``, ``c' = (c + 0.5) * s - 0.5`` for pixel centres at integers). Invalid ground-truth depth
is 0. Bad input raises :class:`InputError` (a ``ValueError``) naming the path and what was expected.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch

__all__ = ["InputError", "VideoInput", "open_input", "VIDEO_SUFFIXES", "IMAGE_SUFFIXES"]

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


# ----------------------------------------------------------------------------------------------
# readers
# ----------------------------------------------------------------------------------------------
def _read_video(path: Path, stride: int, max_frames: int | None) -> tuple[np.ndarray, float]:
    keep = []
    fps = 30.0
    error = None
    try:
        import av

        with av.open(str(path)) as container:
            streams = container.streams.video
            if not streams:
                raise InputError(f"{path}: the file has no video stream; expected {_EXPECTED}")
            stream = streams[0]
            if stream.average_rate:
                fps = float(stream.average_rate)
            for k, frame in enumerate(container.decode(stream)):
                if k % stride == 0:
                    keep.append(frame.to_ndarray(format="rgb24"))
                    if max_frames is not None and len(keep) >= max_frames:
                        break
    except InputError:
        raise
    except Exception as exc:  # PyAV failed: try OpenCV's decoders
        error, keep = exc, []
    if not keep:
        cap = cv2.VideoCapture(str(path))
        try:
            if cap.isOpened():
                fps = float(cap.get(cv2.CAP_PROP_FPS) or fps) or fps
                k = 0
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        break
                    if k % stride == 0:
                        keep.append(frame[..., ::-1].copy())
                        if max_frames is not None and len(keep) >= max_frames:
                            break
                    k += 1
        finally:
            cap.release()
    if not keep:
        why = f" ({type(error).__name__}: {error})" if error is not None else " (no frames decoded)"
        raise InputError(f"{path}: unreadable, corrupt or empty video{why}; expected a video with at least one frame")
    return np.stack(keep), fps


def _open_video(path: Path, stride, max_frames) -> VideoInput:
    frames, fps = _read_video(path, stride, max_frames)
    return VideoInput(frames=frames, intrinsics=None, gt_depth=None, gt_poses=None, kind="video",
                      source=str(path), fps=fps / stride, files=[path])


def _read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    ts, names = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            ts.append(float(parts[0]))
            names.append(parts[1])
        except (ValueError, IndexError):
            raise InputError(f"{path}:{n}: expected 'timestamp filename', got {line!r}") from None
    return np.asarray(ts, np.float64), names


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Quaternions ``[N,4]`` (x, y, z, w) -> rotations ``[N,3,3]``."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    a = a[:, None]
    small = s < 1e-8
    w0 = np.where(small, 1 - a, np.sin((1 - a) * theta) / np.where(small, 1, s))
    w1 = np.where(small, a, np.sin(a * theta) / np.where(small, 1, s))
    return w0 * q0 + w1 * q1


def _tum_poses(gt_path: Path, times: np.ndarray) -> np.ndarray | None:
    rows = []
    for n, line in enumerate(gt_path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise InputError(f"{gt_path}:{n}: expected 'timestamp tx ty tz qx qy qz qw', got {line!r}") from None
        if len(vals) != 8:
            raise InputError(f"{gt_path}:{n}: expected 8 numbers 'timestamp tx ty tz qx qy qz qw', got {len(vals)}")
        rows.append(vals)
    if not rows:
        raise InputError(f"{gt_path}: no poses; expected lines 'timestamp tx ty tz qx qy qz qw'")
    gt = np.asarray(rows)
    gt = gt[np.argsort(gt[:, 0])]
    gts = gt[:, 0]
    nearest = np.abs(gts[np.clip(np.searchsorted(gts, times), 0, len(gts) - 1)] - times)
    nearest = np.minimum(nearest, np.abs(gts[np.clip(np.searchsorted(gts, times) - 1, 0, len(gts) - 1)] - times))
    if np.any(nearest > _TUM_MAX_POSE_DT):
        return None
    hi = np.clip(np.searchsorted(gts, times), 1, len(gts) - 1)
    lo = hi - 1
    span = gts[hi] - gts[lo]
    a = np.clip((times - gts[lo]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    t = gt[lo, 1:4] * (1 - a[:, None]) + gt[hi, 1:4] * a[:, None]
    q = _slerp(gt[lo, 4:8], gt[hi, 4:8], a)
    P = np.tile(np.eye(4), (len(times), 1, 1))
    P[:, :3, :3] = _quat_to_rot(q)
    P[:, :3, 3] = t
    return P


def _tum_default_intrinsics(folder: Path) -> np.ndarray:
    name = folder.resolve().name.lower()
    for key, full in (("fr1", "freiburg1"), ("fr2", "freiburg2"), ("fr3", "freiburg3")):
        if re.search(rf"(^|[^a-z0-9]){key}([^0-9]|$)", name) or full in name:
            return _K(*TUM_INTRINSICS[key])
    return _K(*ROS_DEFAULT_INTRINSICS)


def _open_tum(folder: Path, stride, max_frames) -> VideoInput:
    rgb_list = folder / "rgb.txt"
    times, names = _read_tum_list(rgb_list)
    if not names:
        raise InputError(f"{rgb_list}: lists no colour frames; expected lines 'timestamp rgb/file.png'")
    order = np.argsort(times, kind="stable")
    times, names = times[order], [names[k] for k in order]
    sel = _select(len(names), stride, max_frames)
    files = [folder / names[k] for k in sel]
    for p in files:
        if not p.is_file():
            raise InputError(f"{p}: listed in {rgb_list} but missing; expected the colour frame")
    frames = _stack_same([_read_rgb(p) for p in files], files, "colour frame")
    used = [rgb_list, *files]
    depth = None
    if (folder / "depth.txt").is_file():
        dts, dnames = _read_tum_list(folder / "depth.txt")
        if not dnames:
            raise InputError(f"{folder / 'depth.txt'}: lists no depth frames")
        dorder = np.argsort(dts)
        dts = dts[dorder]
        dnames = [dnames[k] for k in dorder]
        t_sel = times[sel]
        j = np.clip(np.searchsorted(dts, t_sel), 0, len(dts) - 1)  # nearest depth timestamp
        jm = np.clip(j - 1, 0, len(dts) - 1)
        j = np.where(np.abs(dts[jm] - t_sel) <= np.abs(dts[j] - t_sel), jm, j)
        dfiles = [folder / dnames[k] for k in j]
        for p in dfiles:
            if not p.is_file():
                raise InputError(f"{p}: listed in {folder / 'depth.txt'} but missing; expected the depth frame")
        depth = _stack_same([_read_depth_png(p) for p in dfiles], dfiles, "depth frame").astype(np.float32)
        depth /= TUM_DEPTH_SCALE
        used += [folder / "depth.txt", *dfiles]
    poses = None
    if (folder / "groundtruth.txt").is_file():
        poses = _tum_poses(folder / "groundtruth.txt", times[sel])
        used.append(folder / "groundtruth.txt")
    if (folder / "intrinsics.txt").is_file():
        K = _read_intrinsics(folder / "intrinsics.txt")
        used.append(folder / "intrinsics.txt")
    else:
        K = _tum_default_intrinsics(folder)
    dt = np.diff(times)
    fps = 1.0 / float(np.median(dt)) if len(dt) and np.median(dt) > 0 else 30.0
    return VideoInput(frames=frames, intrinsics=K, gt_depth=depth, gt_poses=poses, kind="tum", source=str(folder),
                      fps=fps / stride, timestamps=times[sel], files=used)


_SEVEN_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


def _open_7scenes(folder: Path, stride, max_frames) -> VideoInput:
    colour = sorted((p for p in folder.iterdir() if _SEVEN_RE.match(p.name)), key=_natural_key)
    sel = _select(len(colour), stride, max_frames)
    files = [colour[k] for k in sel]
    stems = [p.name.split(".color.")[0] for p in files]
    frames = _stack_same([_read_rgb(p) for p in files], files, "colour frame")
    used = list(files)
    n_depth = sum(1 for p in folder.iterdir() if p.name.endswith(".depth.png"))
    depth = None
    if n_depth:
        if n_depth != len(colour):
            raise InputError(f"{folder}: {n_depth} depth frames for {len(colour)} colour frames; "
                             "expected one frame-XXXXXX.depth.png per colour frame")
        dfiles = [folder / f"{s}.depth.png" for s in stems]
        for p in dfiles:
            if not p.is_file():
                raise InputError(f"{p}: missing; expected the depth frame of {p.name.split('.')[0]}")
        raw = _stack_same([_read_depth_png(p) for p in dfiles], dfiles, "depth frame")
        depth = np.where((raw == 0) | (raw == 65535), 0, raw).astype(np.float32) / 1000.0
        used += dfiles
    poses = None
    pfiles = [folder / f"{s}.pose.txt" for s in stems]
    have = [p.is_file() for p in pfiles]
    if any(have):
        if not all(have):
            missing = pfiles[have.index(False)]
            raise InputError(f"{missing}: missing; expected one frame-XXXXXX.pose.txt per colour frame")
        mats = []
        for p in pfiles:
            try:
                m = np.array(p.read_text().split(), dtype=np.float64)
            except ValueError:
                raise InputError(f"{p}: could not parse; expected a 4x4 camera-to-world matrix") from None
            if m.size != 16:
                raise InputError(f"{p}: {m.size} numbers; expected a 4x4 camera-to-world matrix (16 numbers)")
            mats.append(m.reshape(4, 4))
        poses = np.stack(mats)
        used += pfiles
    for name in ("camera-intrinsics.txt", "intrinsics.txt"):
        if (folder / name).is_file():
            K = _read_intrinsics(folder / name)
            used.append(folder / name)
            break
    else:
        K = _K(*SEVEN_SCENES_INTRINSICS)
    return VideoInput(frames=frames, intrinsics=K, gt_depth=depth, gt_poses=poses, kind="7scenes",
                      source=str(folder), fps=30.0 / stride, files=used)


def _open_generic(folder: Path, stride, max_frames) -> VideoInput:
    cdir = folder / "rgb" if (folder / "rgb").is_dir() else folder / "color"
    colour = _list_images(cdir)
    if not colour:
        raise InputError(f"{cdir}: no frames; expected .png/.jpg colour frames")
    meta: dict[str, Any] = {}
    used: list[Path] = []
    if (folder / "meta.json").is_file():
        try:
            meta = json.loads((folder / "meta.json").read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{folder / 'meta.json'}: invalid JSON ({exc}); expected e.g. {{\"depth_scale\": 1000}}") from None
        if not isinstance(meta, dict):
            raise InputError(f"{folder / 'meta.json'}: expected a JSON object such as {{\"depth_scale\": 1000}}")
        used.append(folder / "meta.json")
    sel = _select(len(colour), stride, max_frames)
    files = [colour[k] for k in sel]
    frames = _stack_same([_read_rgb(p) for p in files], files, "colour frame")
    used += files
    depth = None
    if (folder / "depth").is_dir():
        dall = sorted((p for p in (folder / "depth").iterdir() if p.suffix.lower() == ".png"), key=_natural_key)
        if len(dall) != len(colour):
            raise InputError(f"{folder / 'depth'}: {len(dall)} depth frames for {len(colour)} colour frames in "
                             f"{cdir}; expected one 16-bit PNG per colour frame")
        scale = float(meta.get("depth_scale", 1000.0))
        if not scale > 0:
            raise InputError(f"{folder / 'meta.json'}: depth_scale must be > 0, got {meta.get('depth_scale')!r}")
        dfiles = [dall[k] for k in sel]
        depth = _stack_same([_read_depth_png(p) for p in dfiles], dfiles, "depth frame").astype(np.float32) / scale
        used += dfiles
    poses = None
    if (folder / "poses.txt").is_file():
        pp = folder / "poses.txt"
        lines = [ln for ln in pp.read_text().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        try:
            rows = [np.array(ln.split(), dtype=np.float64) for ln in lines]
        except ValueError:
            raise InputError(f"{pp}: could not parse; expected one row-major 4x4 matrix (16 numbers) per line") from None
        if len(rows) != len(colour) or any(r.size != 16 for r in rows):
            raise InputError(f"{pp}: {len(rows)} lines for {len(colour)} colour frames; expected one line of "
                             "16 numbers (row-major 4x4 camera-to-world) per frame")
        poses = np.stack([rows[k].reshape(4, 4) for k in sel])
        used.append(pp)
    K = None
    if (folder / "intrinsics.txt").is_file():
        K = _read_intrinsics(folder / "intrinsics.txt")
        used.append(folder / "intrinsics.txt")
    fps = float(meta.get("fps", 30.0))
    return VideoInput(frames=frames, intrinsics=K, gt_depth=depth, gt_poses=poses, kind="generic",
                      source=str(folder), fps=fps / stride, files=used)


def _open_images(folder: Path, images: list[Path], stride, max_frames) -> VideoInput:
    sel = _select(len(images), stride, max_frames)
    files = [images[k] for k in sel]
    frames = _stack_same([_read_rgb(p) for p in files], files, "image")
    used = list(files)
    K = None
    if (folder / "intrinsics.txt").is_file():
        K = _read_intrinsics(folder / "intrinsics.txt")
        used.append(folder / "intrinsics.txt")
    return VideoInput(frames=frames, intrinsics=K, gt_depth=None, gt_poses=None, kind="images", source=str(folder),
                      fps=30.0 / stride, files=used)


def open_input(path, resolution=None, stride: int = 1, max_frames: int | None = None) -> VideoInput:
    """Read a video file or a frame folder (see the module docstring for the formats).

    Args:
        path: video file or folder.
        resolution: None (keep), an int (target width, aspect kept) or ``(H, W)``.
        stride: keep every ``stride``-th frame.
        max_frames: keep at most this many frames (after the stride).

    Returns:
        :class:`VideoInput` with frames ``[T,H,W,3]`` uint8 and what ground truth the format has.

    Raises:
        InputError: missing path, unknown kind of file, corrupt or empty video, folder without
            frames, inconsistent ground truth; the message names the path and what was expected.
    """
    p = Path(path).expanduser()
    _check_args(p, resolution, stride, max_frames)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder; expected {_EXPECTED}")
    if p.is_file():
        if p.suffix.lower() not in VIDEO_SUFFIXES:
            raise InputError(f"{p}: not a video file (suffix {p.suffix or 'none'!r}); expected {_EXPECTED}")
        vi = _open_video(p, stride, max_frames)
    elif (p / "rgb.txt").is_file():
        vi = _open_tum(p, stride, max_frames)
    elif any(_SEVEN_RE.match(q.name) for q in p.iterdir()):
        vi = _open_7scenes(p, stride, max_frames)
    elif (p / "rgb").is_dir() or (p / "color").is_dir():
        vi = _open_generic(p, stride, max_frames)
    else:
        images = _list_images(p)
        if not images:
            raise InputError(f"{p}: folder with no frames; expected {_EXPECTED}")
        vi = _open_images(p, images, stride, max_frames)
    vi.settings = {"resolution": list(resolution) if isinstance(resolution, (tuple, list)) else resolution,
                   "stride": int(stride), "max_frames": max_frames}
    if vi.gt_depth is not None and vi.gt_depth.shape != vi.frames.shape[:3]:
        raise InputError(f"{p}: depth frames of size {vi.gt_depth.shape[1:]} do not match colour frames of size "
                         f"{vi.frames.shape[1:3]}; expected registered depth at the colour resolution")
    return _resize(vi, resolution)
