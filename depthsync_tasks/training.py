"""Training of the small base model (pure torch / numpy / opencv).

Contents:

* readers of the RGB-D training formats (``data/train/README.md``): Redwood / Augmented ICL-NUIM
  (``image/``, ``depth/`` mm, ``trajectory.log``), 3DMatch / SUN3D and 7-Scenes
  (``frame-XXXXXX.color.jpg/.depth.png/.pose.txt``, mm), TUM RGB-D (``associations.txt`` or
  ``rgb.txt`` + ``depth.txt``, value / 5000 m). Every reader returns an :class:`RGBDSequence`
  with depth in **metres** (0 = invalid).
* :class:`ClipSampler`: random clips from real sequences and a deterministic, growing pool of
  synthetic scenes (``depthsync_tasks.synthetic.render_scene``), with augmentation (crop / scale,
  horizontal flip, temporal stride and reversal, colour jitter, noise).
* the target: per-clip affine-normalised disparity (:func:`normalise_disparity`).
* the loss (EDM-weighted denoising MSE + multi-scale gradient matching, both masked to valid depth).
* :func:`train`: the loop (AdamW, warm-up + cosine, EMA, validation with 5-step Euler sampling,
  best-on-validation weights, checkpoints every few minutes, exact resume).

Determinism: the data and noise of step ``n`` are drawn from generators seeded by ``(seed, n)``
only, so a run resumed from a checkpoint reproduces the uninterrupted run step for step.
"""
from __future__ import annotations

import json
import math
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from depthsync_tasks.small_model import SmallModelConfig, SmallVideoDepthNet, count_parameters, euler_sample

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


def read_training_sets(data_root: str | Path, size: tuple[int, int] | None = None, include_tum_rpy: bool = True) -> list[RGBDSequence]:
    """All real training sequences under ``data_root`` (the shared ``data/`` folder):
    ``train/redwood_livingroom1``, the three folders of ``train/sun3d_mit_76_studyroom``,
    ``train/tum_fr3_cabinet_keyframes`` and (optionally) ``tum_fr1_rpy``. Never 7-Scenes."""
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
    if aug is not None:
        frac = rng.uniform(aug.min_crop, 1.0)
        ar = math.exp(rng.uniform(-aug.aspect_jitter, aug.aspect_jitter))
        ch = int(round(min(H0, H0 * frac * math.sqrt(ar))))
        cw = int(round(min(W0, W0 * frac / math.sqrt(ar))))
        y0 = int(rng.integers(0, H0 - ch + 1))
        x0 = int(rng.integers(0, W0 - cw + 1))
        flip = rng.random() < aug.flip
    else:
        ch, cw, y0, x0, flip = H0, W0, 0, 0, False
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
    from depthsync_tasks.synthetic import render_scene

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


# ============================================================================ training configuration
@dataclass
class TrainConfig:
    """Everything a training run reads (stored beside the weights)."""

    out_dir: str = "train_runs/small"
    data_root: str = "../shared/data"
    seed: int = 0
    steps: int = 6000
    lr: float = 6e-4
    min_lr_frac: float = 0.05
    warmup: int = 200
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema: float = 0.999
    frames_per_batch: int = 24
    clip_lengths: tuple[int, ...] = (4, 6, 8, 12)
    height: int = 96
    width: int = 128
    real_fraction: float = 0.5
    #: read the real training sequences (False: synthetic scenes only)
    use_real: bool = True
    include_tum_rpy: bool = True
    real_base_size: tuple[int, int] = (120, 160)
    #: real sequences held out for validation (names as in read_training_sets)
    val_real: tuple[str, ...] = ("sun3d_fragment-1-rgbd-frames", "sun3d_fragment-2-rgbd-frames")
    val_synthetic: int = 4
    val_synthetic_seed: int = 9_000_000
    val_every: int = 250
    val_window: int = 24
    ckpt_minutes: float = 5.0
    log_every: int = 10
    grad_weight: float = 0.5
    #: weight of the scale-and-shift-invariant MSE (see diffusion_loss)
    ssi_weight: float = 0.0
    #: probability of training at exactly sigma_max (the sampler's first step)
    p_sigma_max: float = 0.25
    autocast: bool = True
    threads: int = 1
    model: dict[str, Any] = field(default_factory=lambda: SmallModelConfig(precond="x0").to_dict())
    #: warm start: a checkpoint (last.pt) or .safetensors whose network weights initialise this run
    init_from: str | None = None
    augment: dict[str, Any] = field(default_factory=lambda: asdict(AugmentConfig()))
    synthetic: dict[str, Any] = field(default_factory=lambda: asdict(SyntheticConfig()))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return json.loads(json.dumps(d))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        return config_from_dict(cls, d)


# ============================================================================ loss
def sample_sigmas(gen: torch.Generator, n: int, mcfg: SmallModelConfig, p_max: float) -> torch.Tensor:
    """Training noise levels ``[n]``: log-uniform on [sigma_min, sigma_max], with probability
    ``p_max`` exactly sigma_max (where the 5-step sampler starts)."""
    u = torch.rand(n, generator=gen)
    lo, hi = math.log(mcfg.sigma_min), math.log(mcfg.sigma_max)
    s = torch.exp(lo + u * (hi - lo))
    pick = torch.rand(n, generator=gen) < p_max
    return torch.where(pick, torch.full_like(s, mcfg.sigma_max), s)


def _grad_loss(diff: torch.Tensor, mask: torch.Tensor, scales: int = 3) -> torch.Tensor:
    """Multi-scale gradient matching of ``diff = pred - target`` ``[N,1,H,W]`` over valid ``mask``."""
    total = diff.new_zeros(())
    d, m = diff, mask
    for s in range(scales):
        if s > 0:
            d = F.avg_pool2d(d, 2)
            m = (F.avg_pool2d(m, 2) > 0.99).float()
        gx = (d[..., :, 1:] - d[..., :, :-1]).abs() * m[..., :, 1:] * m[..., :, :-1]
        gy = (d[..., 1:, :] - d[..., :-1, :]).abs() * m[..., 1:, :] * m[..., :-1, :]
        total = total + (gx.sum() + gy.sum()) / m.sum().clamp_min(1.0)
    return total / scales


def diffusion_loss(
    net: SmallVideoDepthNet,
    rgb: torch.Tensor,
    values: torch.Tensor,
    valid: torch.Tensor,
    sigma: torch.Tensor,
    noise: torch.Tensor,
    grad_weight: float = 0.5,
    autocast: bool = False,
    ssi_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """EDM loss of one batch.

    rgb ``[B,T,3,H,W]``, values ``[B,T,H,W]`` in [0,1], valid ``[B,T,H,W]`` bool, sigma ``[B]``,
    noise ``[B,T,C,h,w]``. ``lambda(sigma) |x0_hat - x0|^2`` (= unit-weighted F-target MSE) over
    valid pixels, plus ``grad_weight * min(lambda, lambda(sigma_data))`` times the gradient-matching loss,
    plus ``ssi_weight * sigma^2 / (sigma^2 + 1)`` times the scale-and-shift-invariant MSE (MiDaS): the
    prediction of each clip is aligned to the target by least squares (differentiably) before the
    MSE, so at high noise, where the normalisation of a clip cannot be guessed from RGB and plain MSE
    rewards low-contrast hedging, the loss rewards the relative structure that the evaluation measures.
    """
    cfg = net.cfg
    B, T, H, W = values.shape
    s = cfg.latent_scale
    x0 = F.pixel_unshuffle((values * 2 - 1).reshape(B * T, 1, H, W), s).view(B, T, s * s, H // s, W // s)
    z = x0 + sigma.view(B, 1, 1, 1, 1) * noise
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        x0_hat = net(z, sigma, rgb)
    pred = F.pixel_shuffle(x0_hat.float().reshape(B * T, s * s, H // s, W // s), s)  # [BT,1,H,W]
    tgt = (values * 2 - 1).reshape(B * T, 1, H, W)
    m = valid.reshape(B * T, 1, H, W).float()
    sd = cfg.sigma_data
    if cfg.precond == "x0":
        lam = torch.full_like(sigma, 1.0 / sd**2)  # [B] = 1 / c_out^2
    else:
        lam = (sigma**2 + sd**2) / (sigma * sd) ** 2  # [B] = 1 / c_out^2
    lam_t = lam.view(B, 1).expand(B, T).reshape(B * T, 1, 1, 1)
    se = (pred - tgt) ** 2 * m
    per = se.flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1.0)
    mse = (per * lam_t.flatten()).mean()
    gw = torch.clamp(lam_t, max=2.0 / sd**2)
    g = _grad_loss((pred - tgt) * gw.sqrt(), m) if grad_weight > 0 else pred.new_zeros(())
    loss = mse + grad_weight * g
    parts = {"mse": float(mse.detach()), "grad": float(g.detach()), "x0_mse": float(per.detach().mean())}
    if ssi_weight > 0:
        pc, tc, mc = pred.reshape(B, -1), tgt.reshape(B, -1), m.reshape(B, -1)
        n = mc.sum(1).clamp_min(1.0)
        mp, mt = (pc * mc).sum(1) / n, (tc * mc).sum(1) / n
        dp, dt = (pc - mp[:, None]) * mc, (tc - mt[:, None]) * mc
        scale = (dp * dt).sum(1) / (dp * dp).sum(1).clamp_min(1e-6)
        res = (scale[:, None] * dp - dt) * mc
        ssi = (res**2).sum(1) / n  # [B]
        w = sigma**2 / (sigma**2 + 1.0)
        ssi_loss = (w * ssi).mean()
        loss = loss + ssi_weight * ssi_loss
        parts["ssi"] = float(ssi_loss.detach())
    return loss, parts


# ============================================================================ metrics for validation
def aligned_depth_metrics(pred_disp: np.ndarray, gt_depth: np.ndarray, max_depth: float | None = None) -> dict[str, float]:
    """One least-squares scale + shift of predicted disparity ``[T,H,W]`` to ``1/gt`` over all valid
    pixels of the clip, then depth = 1 / aligned disparity clipped to [1e-3, max depth]; AbsRel, delta1."""
    valid = gt_depth > 0
    if valid.sum() < 16:
        return {"abs_rel": float("nan"), "delta1": float("nan")}
    p = pred_disp[valid].astype(np.float64)
    g = 1.0 / gt_depth[valid].astype(np.float64)
    A = np.stack([p, np.ones_like(p)], 1)
    (a, b), *_ = np.linalg.lstsq(A, g, rcond=None)
    md = float(gt_depth[valid].max()) if max_depth is None else max_depth
    aligned = a * p + b
    depth = np.clip(1.0 / np.maximum(aligned, 1e-8), 1e-3, md)
    gd = gt_depth[valid].astype(np.float64)
    abs_rel = float(np.mean(np.abs(depth - gd) / gd))
    ratio = np.maximum(depth / gd, gd / depth)
    return {"abs_rel": abs_rel, "delta1": float(np.mean(ratio < 1.25))}


# ============================================================================ the loop
def _lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (cfg.min_lr_frac + (1 - cfg.min_lr_frac) * 0.5 * (1 + math.cos(math.pi * t)))


def _step_generators(seed: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    rng = np.random.default_rng([seed, step])
    gen = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step) + 17)
    return rng, gen


@dataclass
class TrainState:
    net: SmallVideoDepthNet
    ema: SmallVideoDepthNet
    opt: torch.optim.Optimizer
    step: int = 0
    best: float = float("inf")
    best_step: int = -1
    history: list[dict[str, Any]] = field(default_factory=list)
    elapsed: float = 0.0


def build_state(cfg: TrainConfig) -> TrainState:
    torch.manual_seed(cfg.seed)
    mcfg = SmallModelConfig.from_dict(cfg.model)
    net = SmallVideoDepthNet(mcfg)
    ema = SmallVideoDepthNet(mcfg)
    ema.load_state_dict(net.state_dict())
    ema.requires_grad_(False)
    decay, no_decay = [], []
    for n, p in net.named_parameters():
        (no_decay if p.ndim <= 1 else decay).append(p)
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.lr,
        betas=(0.9, 0.99),
    )
    return TrainState(net, ema, opt)


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temporary name, then rename: a killed process never leaves a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def ema_update_(ema: nn.Module, net: nn.Module, step: int, max_decay: float) -> None:
    """In place: ``ema <- decay * ema + (1 - decay) * net`` with the warm-up decay
    ``min(max_decay, (1 + step) / (10 + step))``; buffers are copied."""
    decay = min(max_decay, (1 + step) / (10 + step))
    with torch.no_grad():
        for pe, pn in zip(ema.parameters(), net.parameters()):
            pe.lerp_(pn, 1 - decay)
        for be, bn in zip(ema.buffers(), net.buffers()):
            be.copy_(bn)


def sampling_probabilities(items: list[Any]) -> np.ndarray:
    """Probabilities proportional to each item's ``weight`` (an empty array for no items)."""
    w = np.array([x.weight for x in items], dtype=np.float64)
    return w / w.sum() if len(w) else w


def config_from_dict(cls, d: dict[str, Any]):
    """A config dataclass from its stored JSON form (lists back to tuples; unknown keys ignored)."""
    kw = {}
    for f in cls.__dataclass_fields__.values():
        if f.name in d:
            v = d[f.name]
            kw[f.name] = tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
    return cls(**kw)


def save_checkpoint(state: TrainState, cfg: TrainConfig, path: str | Path) -> None:
    atomic_torch_save(
        {
            "net": state.net.state_dict(),
            "ema": state.ema.state_dict(),
            "opt": state.opt.state_dict(),
            "step": state.step,
            "best": state.best,
            "best_step": state.best_step,
            "history": state.history,
            "elapsed": state.elapsed,
            "config": cfg.to_dict(),
        },
        path,
    )


def load_checkpoint(state: TrainState, path: str | Path) -> dict[str, Any]:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    state.net.load_state_dict(ck["net"])
    state.ema.load_state_dict(ck["ema"])
    state.opt.load_state_dict(ck["opt"])
    state.step = int(ck["step"])
    state.best = float(ck["best"])
    state.best_step = int(ck["best_step"])
    state.history = list(ck["history"])
    state.elapsed = float(ck.get("elapsed", 0.0))
    return ck["config"]


def export_weights(net: SmallVideoDepthNet, meta: dict[str, Any], stem: str | Path) -> None:
    """Write ``stem.safetensors`` (fp32 state dict) and ``stem.json`` (model config + ``meta``)."""
    from safetensors.torch import save_file

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().clone() for k, v in net.state_dict().items()}
    tmp = stem.with_name(stem.name + ".tmp.safetensors")
    save_file(tensors, str(tmp))
    os.replace(tmp, stem.with_suffix(".safetensors"))
    info = {"model": net.cfg.to_dict(), **meta}
    stem.with_suffix(".json").write_text(json.dumps(info, indent=2, sort_keys=True))


def init_weights(state: TrainState, path: str | Path) -> None:
    """Warm start: network (and EMA) weights from a ``last.pt`` checkpoint (its EMA) or a ``.safetensors``."""
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        sd = load_file(str(path))
    else:
        sd = torch.load(path, map_location="cpu", weights_only=False)["ema"]
    state.net.load_state_dict(sd)
    state.ema.load_state_dict(sd)


class Trainer:
    """Holds the data and the state; :meth:`run` trains until ``cfg.steps`` or ``stop_after``."""

    def __init__(
        self,
        cfg: TrainConfig,
        real: list[_Prepared] | None = None,
        val_real: list[tuple[str, np.ndarray, np.ndarray]] | None = None,
        log: Callable[[str], None] = print,
    ):
        self.cfg = cfg
        self.log = log
        self.mcfg = SmallModelConfig.from_dict(cfg.model)
        self.aug = AugmentConfig(**cfg.augment)
        self.syn_cfg = SyntheticConfig(**cfg.synthetic)
        self.pool = SyntheticPool(self.syn_cfg) if self.syn_cfg.enabled else None
        if not cfg.use_real:
            real = [] if real is None else real
            val_real = [] if val_real is None else val_real
        if real is None or val_real is None:
            real_seqs, val_seqs = self._load_real()
            real = real if real is not None else real_seqs
            val_real = val_real if val_real is not None else val_seqs
        self.real = real
        self._real_p = sampling_probabilities(real)
        self.val_real = val_real
        self.val_syn: list[tuple[str, np.ndarray, np.ndarray]] = []
        for i in range(cfg.val_synthetic):
            from depthsync_tasks.synthetic import render_scene

            sd = cfg.val_synthetic_seed + i
            opts = synthetic_scene_options(sd)
            movers = opts.pop("moving_objects")
            sc = render_scene(sd, num_frames=cfg.val_window, height=cfg.height, width=cfg.width, moving_objects=movers, **opts)
            self.val_syn.append((f"synthetic_{sd}", sc.rgb, sc.depth))
        self.state = build_state(cfg)

    def _load_real(self):
        cfg = self.cfg
        seqs = read_training_sets(cfg.data_root, size=tuple(cfg.real_base_size), include_tum_rpy=cfg.include_tum_rpy)
        train, val = [], []
        for s in seqs:
            if s.name in cfg.val_real:
                small = [resize_rgbd(r, d, (cfg.height, cfg.width)) for r, d in zip(s.rgb, s.depth)]
                val.append((s.name, np.stack([a for a, _ in small]), np.stack([b for _, b in small])))
            else:
                train.append(prepare_sequence(s, weight=float(np.sqrt(len(s)))))
        self.log("real training sequences: " + ", ".join(f"{p.name}({len(p.rgb)})" for p in train))
        self.log("real validation sequences: " + ", ".join(f"{n}({len(r)})" for n, r, _ in val))
        return train, val

    # ------------------------------------------------------------------ batches
    def batch(self, step: int):
        cfg = self.cfg
        rng, gen = _step_generators(cfg.seed, step)
        T = int(rng.choice(cfg.clip_lengths))
        B = max(1, cfg.frames_per_batch // T)
        syn_range = self.pool.advance(step) if self.pool is not None else (0, 0)
        rgbs, vals, valids = [], [], []
        for _ in range(B):
            use_real = self.real and (syn_range[1] <= syn_range[0] or rng.random() < cfg.real_fraction)
            if use_real:
                seq = self.real[int(rng.choice(len(self.real), p=self._real_p))]
            else:
                seq = self.pool.scenes[int(rng.integers(syn_range[0], syn_range[1]))]
            r, v, m = sample_clip_from(seq, rng, T, (cfg.height, cfg.width), self.aug)
            rgbs.append(r)
            vals.append(v)
            valids.append(m)
        rgb = torch.from_numpy(np.stack(rgbs))
        values = torch.from_numpy(np.stack(vals))
        valid = torch.from_numpy(np.stack(valids))
        sigma = sample_sigmas(gen, B, self.mcfg, cfg.p_sigma_max)
        s = self.mcfg.latent_scale
        noise = torch.randn((B, T, s * s, cfg.height // s, cfg.width // s), generator=gen)
        return rgb, values, valid, sigma, noise

    # ------------------------------------------------------------------ validation
    def validate(self, net: SmallVideoDepthNet) -> dict[str, float]:
        cfg = self.cfg
        net.eval()
        out: dict[str, float] = {}
        real_rel, syn_rel, d1 = [], [], []
        for kind, items in (("real", self.val_real), ("syn", self.val_syn)):
            for name, rgb_u8, depth in items:
                n = len(rgb_u8)
                preds = []
                for a in range(0, n, cfg.val_window):
                    b = min(n, a + cfg.val_window)
                    rgb = torch.from_numpy(rgb_u8[a:b]).permute(0, 3, 1, 2).float() / 255.0
                    g = torch.Generator().manual_seed(1234 + a)
                    preds.append(euler_sample(net, rgb, 5, generator=g, autocast=cfg.autocast).numpy())
                m = aligned_depth_metrics(np.concatenate(preds), depth)
                out[f"{name}/abs_rel"] = m["abs_rel"]
                (real_rel if kind == "real" else syn_rel).append(m["abs_rel"])
                d1.append(m["delta1"])
        out["real_abs_rel"] = float(np.mean(real_rel)) if real_rel else float("nan")
        out["syn_abs_rel"] = float(np.mean(syn_rel)) if syn_rel else float("nan")
        # selection score: real held-out sequences count as much as all synthetic ones together
        parts = [x for x in (out["real_abs_rel"], out["syn_abs_rel"]) if not math.isnan(x)]
        out["score"] = float(np.mean(parts)) if parts else float("nan")
        out["delta1"] = float(np.mean(d1)) if d1 else float("nan")
        return out

    # ------------------------------------------------------------------ loop
    def run(self, resume: bool = False, stop_after: int | None = None) -> TrainState:
        cfg = self.cfg
        torch.set_num_threads(cfg.threads)
        out = Path(cfg.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        ck = out / "last.pt"
        st = self.state
        if resume and ck.exists():
            load_checkpoint(st, ck)
            self.log(f"resumed from {ck} at step {st.step} (best score {st.best:.4f} at step {st.best_step})")
        elif cfg.init_from:
            init_weights(st, cfg.init_from)
            self.log(f"network initialised from {cfg.init_from}")
        (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        self.log(
            f"model: {count_parameters(st.net) / 1e6:.2f} M parameters; steps {st.step} -> {cfg.steps}; "
            f"{cfg.frames_per_batch} frames per batch at {cfg.height}x{cfg.width}"
        )
        last_ck = time.time()
        t_run = time.time()
        t_log = time.time()
        acc: dict[str, float] = {}
        nacc = 0
        end = cfg.steps if stop_after is None else min(cfg.steps, st.step + stop_after)
        while st.step < end:
            step = st.step
            rgb, values, valid, sigma, noise = self.batch(step)
            for g in st.opt.param_groups:
                g["lr"] = _lr_at(step, cfg)
            st.net.train()
            loss, parts = diffusion_loss(
                st.net, rgb, values, valid, sigma, noise, cfg.grad_weight, cfg.autocast, cfg.ssi_weight
            )
            st.opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(st.net.parameters(), cfg.grad_clip)
            if torch.isfinite(gn):
                st.opt.step()
            ema_update_(st.ema, st.net, step, cfg.ema)
            st.step += 1
            for k, v in {"loss": float(loss.detach()), **parts}.items():
                acc[k] = acc.get(k, 0.0) + v
            nacc += 1
            now = time.time()
            if st.step % cfg.log_every == 0 or st.step == end:
                dt = now - t_log
                t_log = now
                msg = " ".join(f"{k} {v / nacc:.4f}" for k, v in acc.items())
                self.log(
                    f"step {st.step}/{cfg.steps} {msg} lr {_lr_at(step, cfg):.2e} "
                    f"{dt / nacc:.2f} s/step elapsed {(st.elapsed + now - t_run) / 60:.1f} min"
                )
                acc, nacc = {}, 0
            if cfg.val_every and (st.step % cfg.val_every == 0 or st.step == cfg.steps):
                tv = time.time()
                metrics = self.validate(st.ema)
                rec = {"step": st.step, **metrics}
                st.history.append(rec)
                improved = metrics["score"] < st.best
                if improved:
                    st.best, st.best_step = metrics["score"], st.step
                    export_weights(
                        st.ema,
                        {"step": st.step, "validation": metrics, "train_config": cfg.to_dict()},
                        out / "best",
                    )
                (out / "history.json").write_text(json.dumps(st.history, indent=1))
                self.log(
                    f"val step {st.step}: real AbsRel {metrics['real_abs_rel']:.4f} synthetic AbsRel "
                    f"{metrics['syn_abs_rel']:.4f} delta1 {metrics['delta1']:.3f} score {metrics['score']:.4f}"
                    f"{' (best, saved)' if improved else ''} [{time.time() - tv:.0f} s]"
                )
            if time.time() - last_ck > cfg.ckpt_minutes * 60 or st.step == end:
                st.elapsed += time.time() - t_run
                t_run = time.time()
                save_checkpoint(st, cfg, ck)
                last_ck = time.time()
        return st
