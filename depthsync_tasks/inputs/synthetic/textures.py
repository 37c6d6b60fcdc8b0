"""Procedural textures and materials of the synthetic scenes (value noise, fBm, checker, stripes,
wood, tiles, bricks, marble), evaluated on surface coordinates in metres.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TEXTURE_KINDS = ("plain", "checker", "stripes", "noise", "wood", "tiles", "bricks", "marble")


EPS = 1e-4


# ----------------------------------------------------------------------------------------------
# procedural textures
# ----------------------------------------------------------------------------------------------
def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> uniform [0,1) (a 32-bit integer hash, wrapping arithmetic)."""
    h = (ix.astype(np.uint32) * np.uint32(0x27D4EB2D)) ^ (iy.astype(np.uint32) * np.uint32(0x165667B1))
    h ^= np.uint32(seed & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return h.astype(np.float32) * np.float32(1.0 / 4294967296.0)


def _value_noise(u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    fu, fv = np.floor(u), np.floor(v)
    iu, iv = fu.astype(np.int64), fv.astype(np.int64)
    su, sv = u - fu, v - fv
    su = su * su * (3 - 2 * su)
    sv = sv * sv * (3 - 2 * sv)
    a = _hash01(iu, iv, seed)
    b = _hash01(iu + 1, iv, seed)
    c = _hash01(iu, iv + 1, seed)
    d = _hash01(iu + 1, iv + 1, seed)
    return a + (b - a) * su + (c - a) * sv + (a - b - c + d) * su * sv


def _fbm(u, v, freq: float, octaves: int, seed: int, fp) -> np.ndarray:
    """Fractal value noise in about [-1, 1]; octaves finer than the pixel footprint ``fp`` fade out."""
    total = np.zeros_like(u)
    norm, amp, f = 0.0, 1.0, freq
    for o in range(octaves):
        fade = np.clip(1.5 - 2.0 * fp * f, 0.0, 1.0)
        norm += amp
        if not fade.any():  # this and all finer octaves are below the pixel footprint
            break
        total += (amp * fade) * (2.0 * _value_noise(u * f, v * f, seed + 1013 * o) - 1.0)
        amp *= 0.5
        f *= 2.0
    return total * (1.6 / (2.0 - 2.0 ** (1 - octaves)))


def _square(x, fpx):
    """Anti-aliased square wave of period 1 in ``x``; ``fpx`` is the pixel footprint in periods."""
    fpx = np.maximum(fpx, 1e-6)
    s = np.sin(2 * np.pi * x)
    w = np.clip(s / (np.pi * fpx), -1.0, 1.0)
    return w * np.clip(2.0 - 4.0 * fpx, 0.0, 1.0)


@dataclass
class _Material:
    kind: str
    c0: np.ndarray
    c1: np.ndarray
    period: float
    angle: float
    detail: float
    seed: int

    def albedo(self, uv: np.ndarray, fp: np.ndarray) -> np.ndarray:
        """Surface coordinates ``uv [M,2]`` metres, footprint ``fp [M]`` metres/pixel -> linear albedo [M,3]."""
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        u = ca * uv[:, 0] - sa * uv[:, 1]
        v = sa * uv[:, 0] + ca * uv[:, 1]
        P = self.period
        k = self.kind
        if k == "plain":
            m = 0.5 + 0.25 * _fbm(u, v, 2.0 / P, 3, self.seed, fp)
        elif k == "checker":
            m = 0.5 + 0.5 * _square(u / P, fp / P) * _square(v / P, fp / P)
        elif k == "stripes":
            m = 0.5 + 0.5 * _square(u / P, fp / P)
        elif k == "noise":
            m = 0.5 + 0.5 * _fbm(u, v, 1.0 / P, 5, self.seed, fp)
        elif k == "wood":
            w = v / P + 0.8 * _fbm(u * 0.15, v, 1.0 / P, 3, self.seed, fp)
            ring = 0.5 + 0.5 * _square(w, fp / P)
            grain = _fbm(u * 0.1, v * 3.0, 4.0 / P, 3, self.seed + 7, fp)
            m = 0.8 * ring + 0.2 * (0.5 + 0.5 * grain)
        elif k in ("tiles", "bricks"):
            pw, ph = (P, P) if k == "tiles" else (P, 0.45 * P)
            row = np.floor(v / ph)
            uu = u / pw + (0.5 * (row % 2) if k == "bricks" else 0.0)
            col = np.floor(uu)
            du = np.minimum(uu - col, col + 1 - uu) * pw  # metres to the nearest vertical joint
            dv = np.minimum(v / ph - row, row + 1 - v / ph) * ph
            grout_w = 0.06 * ph
            dist = np.minimum(du, dv)
            joint = np.clip((grout_w - dist) / np.maximum(fp, 1e-6) + 0.5, 0.0, 1.0)
            joint *= np.clip(2.0 - 4.0 * fp / grout_w / 4.0, 0.0, 1.0)
            tile = 0.35 + 0.3 * _hash01(col.astype(np.int64), row.astype(np.int64), self.seed)
            tile += 0.1 * _fbm(u, v, 3.0 / P, 2, self.seed, fp)
            m = tile * (1 - joint) + 1.0 * joint
        elif k == "marble":
            m = 0.5 + 0.5 * _square(u / P + 0.9 * _fbm(u, v, 0.7 / P, 4, self.seed, fp), fp / P * 0.5)
            m = m**3
        else:  # pragma: no cover - kinds are validated in render_scene
            raise ValueError(f"unknown texture kind {k!r}")
        m = np.clip(m, 0.0, 1.0)[:, None]
        col = self.c0[None] * (1 - m) + self.c1[None] * m
        if self.detail > 0:
            col = col * (1.0 + self.detail * _fbm(u, v, 12.0, 3, self.seed + 99, fp))[:, None]
        return np.clip(col, 0.0, 1.0).astype(np.float32)


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    h = rng.uniform(0, 1)
    s = rng.choice([rng.uniform(0.0, 0.15), rng.uniform(0.15, 0.8)])
    val = rng.uniform(0.25, 0.95)
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = val * (1 - s), val * (1 - s * f), val * (1 - s * (1 - f))
    rgb = [(val, t, p), (q, val, p), (p, val, t), (p, q, val), (t, p, val), (val, p, q)][i]
    return np.asarray(rgb, dtype=np.float32) ** 2.2  # sRGB-ish -> linear albedo


def random_material(rng: np.random.Generator, kinds, scale: float = 1.0) -> _Material:
    kind = str(rng.choice(kinds))
    c0 = _random_colour(rng)
    if rng.uniform() < 0.5:
        c1 = _random_colour(rng)
    else:  # same hue, different brightness
        c1 = np.clip(c0 * rng.uniform(0.25, 0.6) if c0.mean() > 0.2 else c0 * rng.uniform(2.0, 4.0) + 0.05, 0, 1)
    period = float(np.exp(rng.uniform(np.log(0.06), np.log(0.6)))) * scale
    return _Material(
        kind=kind,
        c0=c0.astype(np.float32),
        c1=np.asarray(c1, dtype=np.float32),
        period=period,
        angle=float(rng.choice([0.0, np.pi / 2, rng.uniform(0, np.pi)])),
        detail=float(rng.uniform(0.0, 0.25)),
        seed=int(rng.integers(0, 2**31 - 1)),
    )
