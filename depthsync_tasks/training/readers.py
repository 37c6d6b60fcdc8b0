"""Readers of the RGB-D training formats (``data/train/README.md``): Redwood / Augmented ICL-NUIM
(``image/``, ``depth/`` mm, ``trajectory.log``), 3DMatch / SUN3D and 7-Scenes
(``frame-XXXXXX.color.jpg/.depth.png/.pose.txt``, mm), TUM RGB-D (``associations.txt`` or
``rgb.txt`` + ``depth.txt``, value / 5000 m), and the generic folder format (:func:`read_generic_folder`,
through the pipeline's reader; aspect ratio kept). Every reader returns an :class:`RGBDSequence`
with depth in **metres** (0 = invalid); :func:`read_training_sets` reads the training split.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np


# ============================================================================ readers
@dataclass
class RGBDSequence:
    """One RGB-D sequence.

    rgb: uint8 ``[T,H,W,3]``; depth: float32 ``[T,H,W]`` metres (0 = invalid);
    intrinsics: float64 ``[3,3]`` at this resolution; poses: float64 ``[T,4,4]`` camera-to-world
    or None; dense: True for consecutive video frames (temporal stride augmentation allowed).
    """

    name: str
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    poses: np.ndarray | None = None
    dense: bool = True

    def __len__(self) -> int:
        return int(self.rgb.shape[0])



def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)



def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read colour image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)



def _read_depth(path: Path, units_per_metre: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16:
        raise ValueError(f"cannot read 16-bit depth image {path}")
    bad = np.isin(d, invalid)
    out = d.astype(np.float32) / float(units_per_metre)
    out[bad] = 0.0
    return out



def resize_rgbd(rgb: np.ndarray, depth: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize one frame (rgb ``[H,W,3]`` uint8, depth ``[H,W]`` metres, 0 invalid) to ``size=(h,w)``.

    Depth is averaged in disparity over valid pixels only (a pixel of the output is valid when at
    least half of its footprint is).
    """
    h, w = size
    if rgb.shape[:2] == (h, w):
        return rgb, depth
    rgb_s = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    valid = (depth > 0).astype(np.float32)
    disp = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-6), 0.0).astype(np.float32)
    disp_s = cv2.resize(disp, (w, h), interpolation=cv2.INTER_AREA)
    valid_s = cv2.resize(valid, (w, h), interpolation=cv2.INTER_AREA)
    ok = valid_s >= 0.5
    depth_s = np.zeros((h, w), np.float32)
    depth_s[ok] = valid_s[ok] / np.maximum(disp_s[ok], 1e-9)
    return rgb_s, depth_s



def _stack(frames: list[tuple[np.ndarray, np.ndarray]], size: tuple[int, int] | None):
    if size is not None:
        frames = [resize_rgbd(r, d, size) for r, d in frames]
    return np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames])



def _scale_K(K: np.ndarray, src_hw: tuple[int, int], size: tuple[int, int] | None) -> np.ndarray:
    if size is None:
        return K
    sy, sx = size[0] / src_hw[0], size[1] / src_hw[1]
    K = K.copy()
    K[0, 0] *= sx
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1] *= sy
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K



def read_redwood(root: str | Path, size: tuple[int, int] | None = None, max_frames: int | None = None) -> RGBDSequence:
    """Redwood / Augmented ICL-NUIM: ``image/NNNNN.jpg``, ``depth/NNNNN.png`` (mm), ``trajectory.log``."""
    root = Path(root)
    images = sorted((root / "image").glob("*.jpg")) or sorted((root / "image").glob("*.png"))
    if not images:
        raise ValueError(f"{root}: expected colour images in image/")
    images = images[:max_frames] if max_frames else images
    frames = []
    for p in images:
        dp = root / "depth" / (p.stem + ".png")
        frames.append((_read_rgb(p), _read_depth(dp, 1000.0)))
    src = frames[0][0].shape[:2]
    rgb, depth = _stack(frames, size)
    poses = None
    log = root / "trajectory.log"
    if log.exists():
        rows = [ln.split() for ln in log.read_text().splitlines() if ln.strip()]
        mats = []
        for i in range(0, len(rows) - 4, 5):
            mats.append(np.array([[float(v) for v in r] for r in rows[i + 1 : i + 5]], dtype=np.float64))
        poses = np.stack(mats)[: len(images)] if len(mats) >= len(images) else None
    K = _scale_K(_K(525.0, 525.0, 319.5, 239.5), src, size)
    return RGBDSequence(root.name, rgb, depth, K, poses, dense=True)


_FRAME_RE = re.compile(r"frame-(\d+)\.color\.(jpg|png)$")



def read_frames_folder(
    root: str | Path,
    size: tuple[int, int] | None = None,
    max_frames: int | None = None,
    intrinsics: np.ndarray | None = None,
) -> RGBDSequence:
    """3DMatch / SUN3D / 7-Scenes: ``frame-XXXXXX.color.jpg``, ``.depth.png`` (mm; 0 and 65535
    invalid), ``.pose.txt`` (4x4 camera-to-world); intrinsics from ``camera-intrinsics.txt`` here
    or in the parent folder (3x3 matrix or ``fx fy cx cy``) unless given."""
    root = Path(root)
    entries = sorted((int(m.group(1)), p) for p in root.iterdir() if (m := _FRAME_RE.search(p.name)))
    if not entries:
        raise ValueError(f"{root}: expected frame-XXXXXX.color.jpg files")
    entries = entries[:max_frames] if max_frames else entries
    frames, poses = [], []
    for idx, p in entries:
        stem = p.name.split(".color.")[0]
        frames.append((_read_rgb(p), _read_depth(root / f"{stem}.depth.png", 1000.0, (0, 65535))))
        pp = root / f"{stem}.pose.txt"
        poses.append(np.loadtxt(pp).reshape(4, 4) if pp.exists() else None)
    src = frames[0][0].shape[:2]
    rgb, depth = _stack(frames, size)
    if intrinsics is None:
        for cand in (root / "camera-intrinsics.txt", root.parent / "camera-intrinsics.txt"):
            if cand.exists():
                vals = np.array(cand.read_text().split(), dtype=np.float64)
                intrinsics = vals.reshape(3, 3) if vals.size == 9 else _K(*vals[:4])
                break
    if intrinsics is None:
        raise ValueError(f"{root}: no camera-intrinsics.txt and no intrinsics given")
    ids = [i for i, _ in entries]
    dense = all(b - a == 1 for a, b in zip(ids, ids[1:]))
    P = np.stack(poses) if all(p is not None for p in poses) else None
    return RGBDSequence(root.name, rgb, depth, _scale_K(np.asarray(intrinsics, np.float64), src, size), P, dense)



def _read_list(path: Path) -> list[list[str]]:
    return [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]



def _tum_pose(t: list[float]) -> np.ndarray:
    tx, ty, tz, qx, qy, qz, qw = t
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
    R = np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = [tx, ty, tz]
    return P



def read_tum(
    root: str | Path,
    size: tuple[int, int] | None = None,
    max_frames: int | None = None,
    intrinsics: tuple[float, float, float, float] | None = None,
) -> RGBDSequence:
    """TUM RGB-D: ``associations.txt`` (or ``rgb.txt`` + ``depth.txt`` paired in order), depth
    value / 5000 m, poses from ``groundtruth.txt`` (nearest in time) or ``truth_cam_poses.txt``
    (one per frame, in order). Intrinsics: given, else ``TUM3.yaml``'s, else freiburg1's."""
    root = Path(root)
    assoc = root / "associations.txt"
    if assoc.exists():
        rows = _read_list(assoc)
        pairs = [(float(r[0]), r[1], r[3]) for r in rows]
    else:
        rgbs, depths = _read_list(root / "rgb.txt"), _read_list(root / "depth.txt")
        if len(rgbs) != len(depths):
            raise ValueError(f"{root}: rgb.txt has {len(rgbs)} entries, depth.txt {len(depths)}")
        pairs = [(float(a[0]), a[1], b[1]) for a, b in zip(rgbs, depths)]
    pairs = pairs[:max_frames] if max_frames else pairs
    frames = [(_read_rgb(root / r), _read_depth(root / d, 5000.0)) for _, r, d in pairs]
    src = frames[0][0].shape[:2]
    rgb, depth = _stack(frames, size)
    poses = None
    gt, kf = root / "groundtruth.txt", root / "truth_cam_poses.txt"
    if gt.exists():
        g = np.array([[float(v) for v in r] for r in _read_list(gt)])
        idx = np.abs(g[:, 0][None, :] - np.array([p[0] for p in pairs])[:, None]).argmin(axis=1)
        poses = np.stack([_tum_pose(list(g[i, 1:8])) for i in idx])
    elif kf.exists():
        g = np.array([[float(v) for v in r] for r in _read_list(kf)])
        if len(g) >= len(pairs):
            poses = np.stack([_tum_pose(list(g[i, 1:8])) for i in range(len(pairs))])
    if intrinsics is None:
        yaml = root / "TUM3.yaml"
        if yaml.exists():
            txt = yaml.read_text()
            vals = [float(re.search(rf"Camera\.{k}:\s*([-0-9.eE+]+)", txt).group(1)) for k in ("fx", "fy", "cx", "cy")]
            intrinsics = tuple(vals)  # type: ignore[assignment]
        else:
            intrinsics = (517.3, 516.5, 318.6, 255.3)
    dense = assoc.exists()
    return RGBDSequence(root.name, rgb, depth, _scale_K(_K(*intrinsics), src, size), poses, dense)


#: the real sets in the generic folder format under ``data/train`` (``data/train/README.md``,
#: "Added later"), with whether they are consecutive video frames (temporal stride allowed)
GENERIC_TRAINING_SETS: dict[str, bool] = {
    "dttd_lab_scene002": True,  # every 2nd frame of a hand-held recording
    "realsense_office": True,
    "replica_office0_keyframes": False,  # every 10th frame: large motion between frames
}



def _fit_size(src_hw: tuple[int, int], size: tuple[int, int] | None) -> tuple[int, int] | None:
    """``size=(h, w)`` with the width changed to keep the source's aspect ratio (None: keep)."""
    if size is None:
        return None
    h = int(size[0])
    return h, max(1, int(round(h * src_hw[1] / src_hw[0])))



def read_generic_folder(root: str | Path, size: tuple[int, int] | None = None, max_frames: int | None = None,
                        dense: bool = True, keep_aspect: bool = True) -> RGBDSequence:
    """The generic folder format (``rgb/``, ``depth/`` uint16 PNG / ``meta.json``'s ``depth_scale``,
    ``intrinsics.txt`` ``fx fy cx cy``, optional ``poses.txt``), read by the pipeline's own reader
    (:func:`depthsync_tasks.inputs.open_input`). ``size=(h, w)``: with ``keep_aspect`` only the
    height is taken and the width follows the source's aspect ratio (a 320x180 set becomes 213x120
    for ``(120, 160)``), so the clip sampler's crops never stretch the image."""
    from depthsync_tasks.inputs.readers import open_input

    root = Path(root)
    vi = open_input(root, max_frames=max_frames)
    if vi.kind != "generic" or vi.gt_depth is None or vi.intrinsics is None:
        raise ValueError(f"{root}: expected a generic folder with depth/ and intrinsics.txt")
    src = tuple(vi.frames.shape[1:3])
    tgt = _fit_size(src, size) if keep_aspect else size
    rgb, depth = _stack(list(zip(vi.frames, vi.gt_depth.astype(np.float32))), tgt)
    K = _scale_K(np.asarray(vi.intrinsics, np.float64), src, tgt)
    poses = None if vi.gt_poses is None else np.asarray(vi.gt_poses, np.float64)
    return RGBDSequence(root.name, rgb, depth.astype(np.float32), K, poses, dense)



def read_training_sets(data_root: str | Path, size: tuple[int, int] | None = None, include_tum_rpy: bool = True,
                       generic: tuple[str, ...] | None = None) -> list[RGBDSequence]:
    """All real training sequences under ``data_root`` (the shared ``data/`` folder):
    ``train/redwood_livingroom1``, the three folders of ``train/sun3d_mit_76_studyroom``,
    ``train/tum_fr3_cabinet_keyframes``, (optionally) ``tum_fr1_rpy``, and the generic-format sets
    named in ``generic`` (default: all of :data:`GENERIC_TRAINING_SETS` that exist; ``()`` for
    none, the first generation's data). Never 7-Scenes."""
    root = Path(data_root)
    tr = root / "train"
    seqs = [read_redwood(tr / "redwood_livingroom1", size)]
    sun = tr / "sun3d_mit_76_studyroom"
    for sub in ("fragment-1-rgbd-frames", "fragment-2-rgbd-frames", "seq-01"):
        s = read_frames_folder(sun / sub, size)
        s.name = f"sun3d_{sub}"
        seqs.append(s)
    seqs.append(read_tum(tr / "tum_fr3_cabinet_keyframes", size))
    if include_tum_rpy and (root / "tum_fr1_rpy").exists():
        seqs.append(read_tum(root / "tum_fr1_rpy", size))
    names = tuple(n for n in GENERIC_TRAINING_SETS if (tr / n).is_dir()) if generic is None else tuple(generic)
    for n in names:
        if "7scenes" in n.lower():
            raise ValueError(f"{n}: 7-Scenes is for evaluation only")
        seqs.append(read_generic_folder(tr / n, size, dense=GENERIC_TRAINING_SETS.get(n, True)))
    return seqs
