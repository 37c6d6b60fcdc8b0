"""Camera files other tools write, read into per-frame cameras (the ``file`` camera estimator).

* A COLMAP model, text (``cameras.txt``, ``images.txt``) or binary (``cameras.bin``, ``images.bin``):
  each image's world-to-camera rotation as a unit quaternion ``qw qx qy qz`` and translation
  ``tx ty tz`` (``x_cam = R x_world + t``), its camera's model and parameters at the model's image size,
  principal point in COLMAP's pixel convention (the top-left pixel's centre at ``(0.5, 0.5)``).
* A TUM RGB-D trajectory: ``timestamp tx ty tz qx qy qz qw`` per line, camera-to-world, ``#`` comments.
* A ``poses.txt``: one camera-to-world 4x4 matrix per line, 16 numbers row-major (the generic folder
  format's file).

Everything here returns camera-to-world ``[T,4,4]`` in the project's axes (x right, y down, z forward,
which COLMAP and TUM share) with a ``registered [T]`` mask, and intrinsics at the frames' resolution with
pixel centres at integer coordinates. Which image is which frame: :func:`frame_indices`.
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: COLMAP camera model id -> (name, number of parameters); the first of the parameters are
#: f (or fx, fy) and cx, cy for every model named here
COLMAP_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
}
_NPARAMS = {name: n for name, n in COLMAP_MODELS.values()}
#: models whose parameters start with one focal length (the others start fx, fy)
_ONE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "FOV"}


class CameraFileError(ValueError):
    """A camera file that cannot be read; the message names the file, the line and what was expected."""


def quat_to_rot(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """The rotation ``[3,3]`` of a (normalised) Hamilton quaternion ``w + xi + yj + zk``."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has no direction")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def c2w_from_w2c(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera-to-world ``[4,4]`` of a world-to-camera rotation and translation."""
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ np.asarray(t, dtype=np.float64)
    return out


@dataclass
class ColmapCamera:
    model: str
    width: int
    height: int
    params: np.ndarray

    def intrinsics(self, hw: tuple[int, int] | None = None) -> np.ndarray:
        """The pinhole part ``[3,3]`` at ``hw = (H, W)`` (default the model's own size), pixel centres
        at integer coordinates (COLMAP's principal point less half a pixel, then scaled)."""
        p = self.params
        fx, fy = (p[0], p[0]) if self.model in _ONE_FOCAL else (p[0], p[1])
        cx, cy = (p[1], p[2]) if self.model in _ONE_FOCAL else (p[2], p[3])
        H, W = hw if hw is not None else (self.height, self.width)
        sx, sy = W / self.width, H / self.height
        return np.array([[fx * sx, 0.0, cx * sx - 0.5], [0.0, fy * sy, cy * sy - 0.5], [0.0, 0.0, 1.0]])


@dataclass
class ColmapImage:
    name: str
    camera_id: int
    c2w: np.ndarray


def _read_text_model(folder: Path) -> tuple[dict[int, ColmapCamera], list[ColmapImage]]:
    cams: dict[int, ColmapCamera] = {}
    path = folder / "cameras.txt"
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        f = line.split()
        try:
            model = f[1]
            cams[int(f[0])] = ColmapCamera(model, int(f[2]), int(f[3]), np.array(f[4:], dtype=np.float64))
        except (IndexError, ValueError):
            raise CameraFileError(f"{path}:{n}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...") from None
        if model not in _NPARAMS or len(f) - 4 != _NPARAMS[model]:
            raise CameraFileError(f"{path}:{n}: camera model {model!r} with {len(f) - 4} parameters; expected one of "
                                  f"{', '.join(f'{k} ({v})' for k, v in _NPARAMS.items())}")
    images: list[ColmapImage] = []
    path = folder / "images.txt"
    lines = [(n, ln) for n, ln in enumerate(path.read_text().splitlines(), 1) if not ln.lstrip().startswith("#")]
    # two lines per image: the pose line, then its 2D points (which may be empty)
    i = 0
    while i < len(lines):
        n, line = lines[i]
        if not line.strip():  # a blank pose line is not possible: skip stray blank lines between images
            i += 1
            continue
        f = line.split()
        try:
            qw, qx, qy, qz, tx, ty, tz = (float(v) for v in f[1:8])
            images.append(ColmapImage(" ".join(f[9:]), int(f[8]), c2w_from_w2c(quat_to_rot(qw, qx, qy, qz),
                                                                                  np.array([tx, ty, tz]))))
        except (IndexError, ValueError):
            raise CameraFileError(f"{path}:{n}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME") from None
        i += 2
    return cams, images


def _read_binary_model(folder: Path) -> tuple[dict[int, ColmapCamera], list[ColmapImage]]:
    cams: dict[int, ColmapCamera] = {}
    path = folder / "cameras.bin"
    data = path.read_bytes()
    try:
        (num,), o = struct.unpack_from("<Q", data, 0), 8
        for _ in range(num):
            cid, mid, w, h = struct.unpack_from("<iiQQ", data, o)
            o += 24
            if mid not in COLMAP_MODELS:
                raise CameraFileError(f"{path}: camera {cid} has model id {mid}; expected one of 0-10")
            name, k = COLMAP_MODELS[mid]
            cams[cid] = ColmapCamera(name, int(w), int(h), np.array(struct.unpack_from(f"<{k}d", data, o)))
            o += 8 * k
    except struct.error:
        raise CameraFileError(f"{path}: truncated (not a COLMAP cameras.bin?)") from None
    images: list[ColmapImage] = []
    path = folder / "images.bin"
    data = path.read_bytes()
    try:
        (num,), o = struct.unpack_from("<Q", data, 0), 8
        for _ in range(num):
            _iid, qw, qx, qy, qz, tx, ty, tz, cid = struct.unpack_from("<i7di", data, o)
            o += 64
            end = data.index(b"\0", o)
            name = data[o:end].decode()
            o = end + 1
            (npts,) = struct.unpack_from("<Q", data, o)
            o += 8 + 24 * npts
            images.append(ColmapImage(name, cid, c2w_from_w2c(quat_to_rot(qw, qx, qy, qz), np.array([tx, ty, tz]))))
    except (struct.error, ValueError):
        raise CameraFileError(f"{path}: truncated (not a COLMAP images.bin?)") from None
    return cams, images


def read_colmap_model(folder: str | Path) -> tuple[dict[int, ColmapCamera], list[ColmapImage]]:
    """The cameras and registered images of a COLMAP model folder, text or binary (text when both)."""
    folder = Path(folder)
    if (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
        return _read_text_model(folder)
    if (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file():
        return _read_binary_model(folder)
    raise CameraFileError(f"{folder}: not a COLMAP model; expected cameras.txt and images.txt, or cameras.bin and "
                          "images.bin")


def image_number(name: str) -> int | None:
    """The last run of digits in an image's file name (``frame_000123.png`` -> 123), or None."""
    found = re.findall(r"\d+", Path(name).name)
    return int(found[-1]) if found else None


def frame_indices(names: list[str], num_frames: int, first: int | None = None, step: int = 1) -> list[int | None]:
    """Which frame each image is: frame ``t`` is the image numbered ``first + t * step`` (the last number
    in its file name; ``first`` defaults to the smallest number, ``step`` to 1, as for a video's frames
    ``0001.png, 0002.png ...`` decoded with ``--stride step``). Names without numbers are taken in
    sorted order. None for an image that is no frame of the run."""
    nums = [image_number(n) for n in names]
    if any(v is None for v in nums):
        order = sorted(range(len(names)), key=lambda i: names[i])
        out: list[int | None] = [None] * len(names)
        for t, i in enumerate(order):
            out[i] = t if t < num_frames else None
        return out
    base = min(nums) if first is None else int(first)  # type: ignore[type-var]
    out = []
    for v in nums:
        d = v - base  # type: ignore[operator]
        out.append(d // step if d >= 0 and d % step == 0 and d // step < num_frames else None)
    return out


def _placed(num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(np.full((4, 4), np.nan), (num_frames, 1, 1)), np.zeros(num_frames, dtype=bool)


def colmap_cameras(folder: str | Path, num_frames: int, hw: tuple[int, int], first: int | None = None,
                   step: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """``(c2w [T,4,4], K [3,3] at hw, registered [T], info)`` of a COLMAP model: the frames its images
    are (:func:`frame_indices`), K of the camera most images use, scaled from its size to ``hw``."""
    cams, images = read_colmap_model(folder)
    poses, reg = _placed(num_frames)
    idx = frame_indices([im.name for im in images], num_frames, first, step)
    used: dict[int, int] = {}
    for im, t in zip(images, idx):
        if t is None:
            continue
        poses[t], reg[t] = im.c2w, True
        used[im.camera_id] = used.get(im.camera_id, 0) + 1
    if not used:
        raise CameraFileError(f"{folder}: none of its {len(images)} images is a frame of this run ({num_frames} "
                              "frames); expected names numbered like the frames (option first=, step=)")
    cid = max(used, key=used.get)  # type: ignore[arg-type]
    if cid not in cams:
        raise CameraFileError(f"{folder}: images name camera {cid}, which cameras.txt/.bin does not hold")
    cam = cams[cid]
    info = {"format": "colmap", "images": len(images), "camera_model": cam.model,
            "camera_size": [cam.height, cam.width], "cameras": len(used)}
    return poses, cam.intrinsics(hw), reg, info


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(timestamps [N], c2w [N,4,4])`` of a TUM trajectory file."""
    path = Path(path)
    ts, out = [], []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            t, tx, ty, tz, qx, qy, qz, qw = (float(v) for v in line.split()[:8])
            if len(line.split()) != 8:
                raise ValueError
            c2w = np.eye(4)
            c2w[:3, :3] = quat_to_rot(qw, qx, qy, qz)
        except ValueError:
            raise CameraFileError(f"{path}:{n}: expected 'timestamp tx ty tz qx qy qz qw' (8 numbers)") from None
        c2w[:3, 3] = (tx, ty, tz)
        ts.append(t)
        out.append(c2w)
    if not out:
        raise CameraFileError(f"{path}: no poses")
    return np.array(ts), np.stack(out)


def read_poses_txt(path: str | Path) -> np.ndarray:
    """``c2w [N,4,4]`` of a poses.txt (16 numbers a line, row-major)."""
    path = Path(path)
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            row = np.array(line.split(), dtype=np.float64)
        except ValueError:
            row = np.zeros(0)
        if row.shape != (16,):
            raise CameraFileError(f"{path}:{n}: expected one row-major 4x4 camera-to-world matrix (16 numbers)")
        out.append(row.reshape(4, 4))
    if not out:
        raise CameraFileError(f"{path}: no poses")
    return np.stack(out)


def sequence_cameras(c2w: np.ndarray, num_frames: int, first: int = 0,
                     step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A trajectory's poses in order as the run's frames: frame ``t`` is pose ``first + t * step``; frames
    past its end, and poses that are not finite or not rigid, are unregistered."""
    poses, reg = _placed(num_frames)
    for t in range(num_frames):
        i = first + t * step
        if i >= len(c2w):
            break
        P = c2w[i]
        if np.isfinite(P).all() and abs(np.linalg.det(P[:3, :3]) - 1) < 1e-3:
            poses[t], reg[t] = P, True
    return poses, reg

