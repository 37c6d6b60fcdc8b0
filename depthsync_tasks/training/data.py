"""Training data for the small models: the per-clip target, clip sampling with augmentation, and
the deterministic pool of synthetic scenes (the RGB-D readers are in ``readers``, re-exported here).

* the target: per-clip affine-normalised disparity (:func:`normalise_disparity`).
* :func:`sample_clip_from`: random clips from real sequences with augmentation (crop / scale,
  horizontal flip, temporal stride and reversal, colour jitter, noise);
  :class:`SyntheticPool`: a deterministic, growing pool of synthetic scenes
  (``depthsync_tasks.inputs.synthetic.render_scene``).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from depthsync_tasks.training.readers import RGBDSequence


# ============================================================================ targets and augmentation
def normalise_disparity(disparity: np.ndarray, valid: np.ndarray, lo_pct: float = 1.0,
                        hi_pct: float = 99.0) -> np.ndarray:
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
class PreparedSequence:
    """A sequence prepared for sampling: rgb uint8 [T,H,W,3], disparity float32 [T,H,W] with invalid
    pixels in-painted, valid bool [T,H,W]."""

    name: str
    rgb: np.ndarray
    disp: np.ndarray
    valid: np.ndarray
    dense: bool
    weight: float = 1.0



def prepare_sequence(seq: RGBDSequence, weight: float = 1.0) -> PreparedSequence:
    valid = seq.depth > 0
    disp = np.zeros(seq.depth.shape, np.float32)
    disp[valid] = 1.0 / seq.depth[valid]
    for t in range(len(seq)):
        bad = (~valid[t]).astype(np.uint8)
        if bad.any() and valid[t].any():
            disp[t] = cv2.inpaint(disp[t], bad, 3, cv2.INPAINT_TELEA)
        elif not valid[t].any():
            disp[t] = 1.0
    return PreparedSequence(seq.name, seq.rgb, disp, valid, seq.dense, weight)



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



def colour_jitter(rgb: np.ndarray, rng: np.random.Generator, a: AugmentConfig) -> np.ndarray:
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
    seq: PreparedSequence,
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
        rgb = colour_jitter(rgb, rng, aug)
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
    #: fraction of the pool's scenes that are walkthroughs through connected rooms
    #: (``render_walkthrough``; the benchmark's long-video regime) instead of ``render_scene`` rooms;
    #: which scenes are walkthroughs is decided by their seed
    walkthrough: float = 0.0
    walk_frames: int = 300
    walk_rooms: int = 2
    #: walkthrough ``i`` of the pool is rendered from seed ``walk_seed_offset + seed_offset + i``: far
    #: from the benchmark's held-out walkthroughs (``synthetic-walk=910001:...``) and the validation
    #: walkthroughs (``TrainConfig.val_walk_seed``)
    walk_seed_offset: int = 5_000_000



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



def _cached_prepared(path: Path | None, name: str, render) -> PreparedSequence:
    """A synthetic sequence from its ``.npz`` cache at ``path`` or, missing or truncated, from
    ``render() -> (rgb uint8 [T,H,W,3], disparity [T,H,W])``, then cached (disparity as float16,
    written under a temporary name and renamed)."""
    if path is not None and path.exists():
        try:
            z = np.load(path)
            return PreparedSequence(name, z["rgb"], z["disp"].astype(np.float32), np.ones(z["disp"].shape, bool), True)
        except Exception:  # a truncated cache file: render again
            pass
    rgb, disp = render()
    disp16 = np.asarray(disp).astype(np.float16)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, rgb=rgb, disp=disp16)
        os.replace(tmp, path)
    return PreparedSequence(name, rgb, disp16.astype(np.float32), np.ones(disp16.shape, bool), True)



def _render_room(seed: int, frames: int, height: int, width: int):
    """``render_scene`` of synthetic scene ``seed`` with its :func:`synthetic_scene_options`."""
    from depthsync_tasks.inputs.synthetic import render_scene

    opts = synthetic_scene_options(seed)
    movers = opts.pop("moving_objects")
    return render_scene(seed, num_frames=frames, height=height, width=width, moving_objects=movers, **opts)



def render_synthetic(seed: int, frames: int, height: int, width: int, cache_dir: str | None = None) -> PreparedSequence:
    """Synthetic scene ``seed`` as a prepared sequence (cached as .npz under ``cache_dir``)."""

    def render():
        scene = _render_room(seed, frames, height, width)
        return scene.rgb, (1.0 / np.maximum(scene.depth, 1e-3)).astype(np.float32)

    path = Path(cache_dir) / f"scene_{seed:07d}_{frames}x{height}x{width}.npz" if cache_dir else None
    return _cached_prepared(path, f"synthetic_{seed}", render)



def is_walkthrough(seed: int, fraction: float) -> bool:
    """Whether pool scene ``seed`` is a walkthrough when ``fraction`` of the scenes are."""
    return fraction > 0 and float(np.random.default_rng([7927, seed]).random()) < fraction



def render_synthetic_walk(seed: int, frames: int, rooms: int, height: int, width: int,
                          cache_dir: str | None = None) -> PreparedSequence:
    """Walkthrough ``seed`` (``render_walkthrough``, varied FOV, noise and blur) as a prepared sequence,
    cached like :func:`render_synthetic`'s scenes."""

    def render():
        from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough

        r = np.random.default_rng([7933, seed])
        opts = dict(
            fov_deg=float(r.uniform(50, 75)),
            noise=float(r.choice([0.0, 0.0, 0.01, 0.02])),
            blur=float(r.choice([0.0, 0.0, 0.5, 0.8])),
            look_around=float(r.uniform(0.4, 0.9)),
        )
        scene = render_walkthrough(seed, num_frames=frames, height=height, width=width, rooms=rooms, **opts)
        return scene.rgb, (1.0 / np.maximum(scene.depth, 1e-3)).astype(np.float32)

    path = Path(cache_dir) / f"walk_{seed:07d}_{frames}x{height}x{width}_r{rooms}.npz" if cache_dir else None
    return _cached_prepared(path, f"walk_{seed}", render)



class SyntheticPool:
    """Deterministic growing pool: at step ``n`` it holds scenes ``[max(0, m - max_in_memory), m)``
    with ``m = min(initial + n // every, max_scenes)``; scene ``i`` is rendered from seed
    ``seed_offset + i`` and always has the same content."""

    def __init__(self, cfg: SyntheticConfig):
        self.cfg = cfg
        self.scenes: dict[int, PreparedSequence] = {}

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
                self.scenes[i] = self.render(i)
        return lo, m

    def render(self, i: int) -> PreparedSequence:
        """Scene ``i`` of the pool: a walkthrough or a room, as its seed decides."""
        c = self.cfg
        seed = c.seed_offset + i
        if is_walkthrough(seed, c.walkthrough):
            return render_synthetic_walk(c.walk_seed_offset + seed, c.walk_frames, c.walk_rooms, c.height, c.width,
                                         c.cache_dir)
        return render_synthetic(seed, c.frames, c.height, c.width, c.cache_dir)



# ============================================================================ held-out synthetic validation
def validation_rooms(seed: int, n: int, frames: int, height: int,
                     width: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``n`` held-out synthetic rooms (seeds ``seed .. seed + n - 1``) as (name, rgb uint8, depth)."""
    out = []
    for sd in range(seed, seed + n):
        sc = _render_room(sd, frames, height, width)
        out.append((f"synthetic_{sd}", sc.rgb, sc.depth))
    return out


def validation_walks(seed: int, n: int, frames: int, rooms: int, height: int,
                     width: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``n`` held-out walkthroughs (seeds ``seed ..``) as (name, rgb uint8, depth)."""
    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough

    out = []
    for sd in range(seed, seed + n):
        sc = render_walkthrough(sd, num_frames=frames, height=height, width=width, rooms=rooms)
        out.append((f"walk_{sd}", sc.rgb, sc.depth))
    return out
