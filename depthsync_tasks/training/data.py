"""Training data for the small models: RGB-D readers, the per-clip target, clip sampling with
augmentation, and the deterministic pool of synthetic scenes.

* readers of the RGB-D training formats (``data/train/README.md``): Redwood / Augmented ICL-NUIM
  (``image/``, ``depth/`` mm, ``trajectory.log``), 3DMatch / SUN3D and 7-Scenes
  (``frame-XXXXXX.color.jpg/.depth.png/.pose.txt``, mm), TUM RGB-D (``associations.txt`` or
  ``rgb.txt`` + ``depth.txt``, value / 5000 m), and the generic folder format (:func:`read_generic_folder`,
  through the pipeline's reader; aspect ratio kept). Every reader returns
  an :class:`RGBDSequence` with depth in **metres** (0 = invalid).
* the target: per-clip affine-normalised disparity (:func:`normalise_disparity`).
* :func:`sample_clip_from`: random clips from real sequences with augmentation (crop / scale,
  horizontal flip, temporal stride and reversal, colour jitter, noise);
  :class:`SyntheticPool`: a deterministic, growing pool of synthetic scenes
  (``depthsync_tasks.inputs.synthetic.render_scene``).
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


# ============================================================================ targets and augmentation
def normalise_disparity(disparity: np.ndarray, valid: np.ndarray, lo_pct: float = 1.0, hi_pct: float = 99.0) -> np.ndarray:
    """Per-clip affine normalisation: disparity ``[T,H,W]`` -> ``(d - p_lo) / (p_hi - p_lo)`` clipped
    to [0,1], percentiles over the clip's valid pixels (0.5 everywhere if degenerate)."""
    vals = disparity[valid]
    if vals.size < 16:
        return np.full(disparity.shape, 0.5, np.float32)
    lo, hi = np.percentile(vals, [lo_pct, hi_pct])
    if hi - lo < 1e-6 * max(abs(hi), 1e-6):
        return np.full(disparity.shape, 0.5, np.float32)
    return np.clip((disparity - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


@dataclass
class _Prepared:
    """A sequence prepared for sampling: rgb uint8 [T,H,W,3], disparity float32 [T,H,W] with invalid
    pixels in-painted, valid bool [T,H,W]."""

    name: str
    rgb: np.ndarray
    disp: np.ndarray
    valid: np.ndarray
    dense: bool
    weight: float = 1.0


def prepare_sequence(seq: RGBDSequence, weight: float = 1.0) -> _Prepared:
    valid = seq.depth > 0
    disp = np.zeros(seq.depth.shape, np.float32)
    disp[valid] = 1.0 / seq.depth[valid]
    for t in range(len(seq)):
        bad = (~valid[t]).astype(np.uint8)
        if bad.any() and valid[t].any():
            disp[t] = cv2.inpaint(disp[t], bad, 3, cv2.INPAINT_TELEA)
        elif not valid[t].any():
            disp[t] = 1.0
    return _Prepared(seq.name, seq.rgb, disp, valid, seq.dense, weight)


@dataclass
class AugmentConfig:
    min_crop: float = 0.6  # fraction of the side length
    aspect_jitter: float = 0.1
    flip: float = 0.5
    reverse: float = 0.3
    max_stride: int = 4
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    channel_gain: float = 0.1
    gamma: float = 0.25
    noise: float = 0.02
    grayscale: float = 0.05
    blur: float = 0.2  # probability of a small Gaussian blur


def _colour_jitter(rgb: np.ndarray, rng: np.random.Generator, a: AugmentConfig) -> np.ndarray:
    """rgb float32 [T,H,W,3] in [0,1] -> jittered (same parameters for the whole clip)."""
    x = rgb
    x = x ** math.exp(rng.uniform(-a.gamma, a.gamma))
    x = x * rng.uniform(1 - a.brightness, 1 + a.brightness)
    x = x * (1 + rng.uniform(-a.channel_gain, a.channel_gain, size=3)).astype(np.float32)
    m = x.mean(axis=(1, 2, 3), keepdims=True)
    x = (x - m) * rng.uniform(1 - a.contrast, 1 + a.contrast) + m
    g = x.mean(axis=3, keepdims=True)
    s = 0.0 if rng.random() < a.grayscale else rng.uniform(1 - a.saturation, 1 + a.saturation)
    x = (x - g) * s + g
    if a.noise > 0:
        x = x + rng.normal(0, rng.uniform(0, a.noise), size=x.shape).astype(np.float32)
    return np.clip(x, 0.0, 1.0).astype(np.float32)


def sample_clip_from(
    seq: _Prepared,
    rng: np.random.Generator,
    T: int,
    out_hw: tuple[int, int],
    aug: AugmentConfig | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random clip -> (rgb float32 [T,3,H,W] in [0,1], values float32 [T,H,W] in [0,1], valid bool [T,H,W])."""
    n = len(seq.rgb)
    stride = 1
    if aug is not None and seq.dense and aug.max_stride > 1:
        stride = int(rng.integers(1, aug.max_stride + 1))
        while stride > 1 and (T - 1) * stride + 1 > n:
            stride -= 1
    span = (T - 1) * stride + 1
    if span <= n:
        start = int(rng.integers(0, n - span + 1))
        idx = np.arange(start, start + span, stride)
    else:  # short sequence: ping-pong
        cyc = np.concatenate([np.arange(n), np.arange(n - 2, 0, -1)]) if n > 1 else np.zeros(1, int)
        start = int(rng.integers(0, len(cyc)))
        idx = cyc[(start + np.arange(T)) % len(cyc)]
    if aug is not None and rng.random() < aug.reverse:
        idx = idx[::-1]
    H0, W0 = seq.rgb.shape[1:3]
    h, w = out_hw
    # the largest crop of the output's aspect ratio (the whole frame when the aspects agree)
    Hf, Wf = (float(H0), float(W0)) if H0 * w == W0 * h else (min(float(H0), W0 * h / w), min(float(W0), H0 * w / h))
    if aug is not None:
        frac = rng.uniform(aug.min_crop, 1.0)
        ar = math.exp(rng.uniform(-aug.aspect_jitter, aug.aspect_jitter))
        ch = int(round(min(H0, Hf * frac * math.sqrt(ar))))
        cw = int(round(min(W0, Wf * frac / math.sqrt(ar))))
        y0 = int(rng.integers(0, H0 - ch + 1))
        x0 = int(rng.integers(0, W0 - cw + 1))
        flip = rng.random() < aug.flip
    else:
        ch, cw = int(round(Hf)), int(round(Wf))
        y0, x0, flip = (H0 - ch) // 2, (W0 - cw) // 2, False
    rgbs, disps, valids = [], [], []
    for t in idx:
        r = seq.rgb[t, y0 : y0 + ch, x0 : x0 + cw]
        d = seq.disp[t, y0 : y0 + ch, x0 : x0 + cw]
        v = seq.valid[t, y0 : y0 + ch, x0 : x0 + cw]
        if (ch, cw) != (h, w):
            interp = cv2.INTER_AREA if ch > h else cv2.INTER_LINEAR
            r = cv2.resize(r, (w, h), interpolation=interp)
            d = cv2.resize(d, (w, h), interpolation=interp)
            v = cv2.resize(v.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0.99
        rgbs.append(r)
        disps.append(d)
        valids.append(v)
    rgb = np.stack(rgbs).astype(np.float32) / 255.0
    disp = np.stack(disps)
    valid = np.stack(valids)
    if flip:
        rgb, disp, valid = rgb[:, :, ::-1], disp[:, :, ::-1], valid[:, :, ::-1]
    if aug is not None:
        rgb = _colour_jitter(rgb, rng, aug)
        if rng.random() < aug.blur:
            k = float(rng.uniform(0.4, 1.0))
            rgb = np.stack([cv2.GaussianBlur(f, (0, 0), k) for f in rgb])
    values = normalise_disparity(disp, valid)
    return (
        np.ascontiguousarray(rgb.transpose(0, 3, 1, 2)),
        np.ascontiguousarray(values),
        np.ascontiguousarray(valid),
    )


# ============================================================================ synthetic pool
@dataclass
class SyntheticConfig:
    enabled: bool = True
    frames: int = 16
    height: int = 120
    width: int = 160
    initial: int = 16  # scenes rendered before the first step
    every: int = 4  # one more scene every this many steps
    max_scenes: int = 2000
    max_in_memory: int = 500
    seed_offset: int = 0
    cache_dir: str | None = None


def synthetic_scene_options(seed: int) -> dict[str, Any]:
    """Render options of synthetic training scene ``seed`` (varied: speed, FOV, noise, blur, movers)."""
    r = np.random.default_rng([7919, seed])
    return dict(
        moving_objects=int(r.choice([0, 0, 1, 2])),
        fps=float(r.choice([7.5, 15.0, 30.0])),
        fov_deg=float(r.uniform(50, 75)),
        noise=float(r.choice([0.0, 0.0, 0.01, 0.02])),
        blur=float(r.choice([0.0, 0.0, 0.5, 0.8])),
        flicker=float(r.choice([0.0, 0.0, 0.03])),
        motion_scale=float(r.uniform(0.5, 2.0)),
    )


def render_synthetic(seed: int, frames: int, height: int, width: int, cache_dir: str | None = None) -> _Prepared:
    """Synthetic scene ``seed`` as a prepared sequence (cached as .npz under ``cache_dir``)."""
    path = Path(cache_dir) / f"scene_{seed:07d}_{frames}x{height}x{width}.npz" if cache_dir else None
    if path is not None and path.exists():
        try:
            z = np.load(path)
            return _Prepared(f"synthetic_{seed}", z["rgb"], z["disp"].astype(np.float32), np.ones(z["disp"].shape, bool), True)
        except Exception:  # a truncated cache file: render again
            pass
    from depthsync_tasks.inputs.synthetic import render_scene

    opts = synthetic_scene_options(seed)
    movers = opts.pop("moving_objects")
    scene = render_scene(seed, num_frames=frames, height=height, width=width, moving_objects=movers, **opts)
    disp = (1.0 / np.maximum(scene.depth, 1e-3)).astype(np.float32)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, rgb=scene.rgb, disp=disp.astype(np.float16))
        os.replace(tmp, path)
    return _Prepared(f"synthetic_{seed}", scene.rgb, disp.astype(np.float16).astype(np.float32), np.ones(disp.shape, bool), True)


class SyntheticPool:
    """Deterministic growing pool: at step ``n`` it holds scenes ``[max(0, m - max_in_memory), m)``
    with ``m = min(initial + n // every, max_scenes)``; scene ``i`` is rendered from seed
    ``seed_offset + i`` and always has the same content."""

    def __init__(self, cfg: SyntheticConfig):
        self.cfg = cfg
        self.scenes: dict[int, _Prepared] = {}

    def count_at(self, step: int) -> int:
        c = self.cfg
        return min(c.initial + step // max(c.every, 1), c.max_scenes)

    def advance(self, step: int) -> tuple[int, int]:
        """Make the pool hold what it holds at ``step``; returns (first index, end index)."""
        m = self.count_at(step)
        lo = max(0, m - self.cfg.max_in_memory)
        for i in list(self.scenes):
            if i < lo:
                del self.scenes[i]
        for i in range(lo, m):
            if i not in self.scenes:
                self.scenes[i] = render_synthetic(self.cfg.seed_offset + i, self.cfg.frames, self.cfg.height, self.cfg.width, self.cfg.cache_dir)
        return lo, m
