"""Procedural, textured indoor scenes with exact ground truth.

``render_scene(seed, ...)`` builds a room (floor, four walls, ceiling) furnished with tables, chairs,
cabinets, shelves, sofas, lamps, bins, pictures and small clutter made of analytic primitives
(axis-aligned and yaw-rotated boxes, vertical capped cylinders, spheres), optionally with moving
objects, and renders it along a smooth hand-held-like camera path by vectorised ray casting.
Everything is decided by ``seed``: the same seed gives the same bytes.

Ground truth, per frame (conventions of ``DESIGN.md`` §4):

* ``rgb`` uint8 ``[T,H,W,3]`` (storage boundary), ``rgb_float()`` torch ``[T,3,H,W]`` in ``[0,1]``.
* ``depth`` float32 ``[T,H,W]``: exact z-depth in metres (distance along the optical axis), always > 0.
* ``normals`` float32 ``[T,3,H,W]``: unit, camera axes x right, y down, z forward, oriented toward
  the camera (``n . ray < 0``).
* ``poses`` float64 ``[T,4,4]`` camera-to-world; ``intrinsics`` float64 ``[3,3]``.
* ``motion_mask`` bool ``[T,H,W]``: pixels whose visible surface belongs to a moving object.

Pixel convention: pixel ``(x, y)`` (column, row) has its centre at integer coordinates, as in OpenCV;
the ray of pixel ``(x, y)`` is ``K^-1 [x, y, 1]``. World axes: z up, floor at z = 0.

``true_correspondences(scene, i, j, pixels)`` re-casts rays against the analytic scene (not the
rasterised depth), moves points on moving objects with their objects, and checks occlusion in frame
``j``: it is exact up to float precision, for tracker evaluation.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["SyntheticScene", "render_scene", "true_correspondences", "TEXTURE_KINDS"]

TEXTURE_KINDS = ("plain", "checker", "stripes", "noise", "wood", "tiles", "bricks", "marble")

_EPS = 1e-4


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


def _random_material(rng: np.random.Generator, kinds, scale: float = 1.0) -> _Material:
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


# ----------------------------------------------------------------------------------------------
# primitives, on rays in structure-of-arrays form, one frame at a time:
#   intersect(o, d, inv, frame) -> t [R]   o: 3 scalars or [R] arrays, d / inv: 3 [R] arrays
#       (t is the ray parameter; inf = miss; with camera rays d has camera z = 1, so t is z-depth)
#   surface(p [M,3], frame) -> (normal world [M,3], uv [M,2] metres, face [M] int)
# ----------------------------------------------------------------------------------------------
def _safe_inv(d: np.ndarray) -> np.ndarray:
    return 1.0 / np.where(np.abs(d) < 1e-12, np.float32(1e-12), d)


def _slab(o, inv, lo, hi):
    """Entry / exit ray parameters of the axis-aligned box [lo, hi]."""
    tn = tf = None
    for a in range(3):
        t1 = (float(lo[a]) - o[a]) * inv[a]
        t2 = (float(hi[a]) - o[a]) * inv[a]
        if tn is None:
            tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
        else:
            np.maximum(tn, np.minimum(t1, t2), out=tn)
            np.minimum(tf, np.maximum(t1, t2), out=tf)
    return tn, tf


class _Prim:
    materials: list
    moving: bool = False
    pid: int = -1
    centre: np.ndarray
    yaw: float = 0.0

    def set_path(self, centres, yaws) -> None:
        """Make the object move: its centre [T,3] and yaw [T] at every frame."""
        self.moving = True
        self.centres = np.asarray(centres, np.float64)
        self.yaws = np.asarray(yaws, np.float64)

    def motion_at(self, frame: int):
        """(centre (3,), yaw) of the object at ``frame``."""
        if self.moving:
            return self.centres[frame], float(self.yaws[frame])
        return self.centre, self.yaw

    def to_local(self, x: np.ndarray, frame: int) -> np.ndarray:
        """World points [M,3] -> object coordinates [M,3]."""
        c, yaw = self.motion_at(frame)
        q = x - c
        cy, sy = math.cos(yaw), math.sin(yaw)
        return np.stack([cy * q[:, 0] + sy * q[:, 1], -sy * q[:, 0] + cy * q[:, 1], q[:, 2]], -1)

    def rot_world(self, n: np.ndarray, frame: int) -> np.ndarray:
        """Object-axis vectors [M,3] -> world axes."""
        _, yaw = self.motion_at(frame)
        cy, sy = math.cos(yaw), math.sin(yaw)
        return np.stack([cy * n[:, 0] - sy * n[:, 1], sy * n[:, 0] + cy * n[:, 1], n[:, 2]], -1)


class _Box(_Prim):
    """A box turned by ``yaw`` about the vertical axis (moving if ``centres`` / ``yaws`` given)."""

    def __init__(self, centre, half, yaw, material, centres=None, yaws=None):
        self.centre = np.asarray(centre, np.float64)
        self.half = np.asarray(half, np.float64)
        self.yaw = float(yaw)
        self.materials = [material]
        if centres is not None:
            self.set_path(centres, yaws)
        # boxes turned by a multiple of 90 degrees are intersected as axis-aligned boxes
        q = self.yaw / (np.pi / 2)
        self.axis_aligned = not self.moving and abs(q - round(q)) < 1e-9

    def intersect(self, o, d, inv, frame):
        c, yaw = self.motion_at(frame)
        if self.axis_aligned:
            lo, hi = self.aabb()
            tn, tf = _slab(o, inv, lo, hi)
        else:
            cy, sy = math.cos(yaw), math.sin(yaw)
            qx, qy, qz = o[0] - float(c[0]), o[1] - float(c[1]), o[2] - float(c[2])
            ol = (cy * qx + sy * qy, -sy * qx + cy * qy, qz)
            dl = (cy * d[0] + sy * d[1], -sy * d[0] + cy * d[1], d[2])
            tn, tf = _slab(ol, tuple(_safe_inv(x) for x in dl), -self.half, self.half)
        return np.where((tf >= tn) & (tn > _EPS), tn, np.inf)

    def surface(self, p, frame):
        q = self.to_local(p, frame)
        axis = (np.abs(q) / self.half).argmax(-1)
        rows = np.arange(len(q))
        nl = np.zeros_like(q)
        nl[rows, axis] = np.sign(q[rows, axis])
        others = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        uv = np.stack([q[rows, others[:, 0]], q[rows, others[:, 1]]], -1) + 3.7 * axis[:, None]
        return self.rot_world(nl, frame), uv, np.zeros(len(q), np.int64)

    def aabb(self, frame: int = 0):
        c, yaw = self.motion_at(frame)
        cs, sn = abs(math.cos(yaw)), abs(math.sin(yaw))
        ext = np.array([cs * self.half[0] + sn * self.half[1], sn * self.half[0] + cs * self.half[1], self.half[2]])
        return c - ext, c + ext


class _Room(_Prim):
    """The inside of an axis-aligned box; faces: 0 floor, 1 ceiling, 2..5 walls."""

    def __init__(self, lo, hi, materials):
        self.lo, self.hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        self.materials = materials
        self.centre = 0.5 * (self.lo + self.hi)
        self.half = 0.5 * (self.hi - self.lo)

    def intersect(self, o, d, inv, frame):
        _, tf = _slab(o, inv, self.lo, self.hi)
        return tf

    def surface(self, p, frame):
        q = p - self.centre
        axis = (np.abs(q) / self.half).argmax(-1)
        rows = np.arange(len(q))
        sgn = np.sign(q[rows, axis])
        n = np.zeros_like(q)
        n[rows, axis] = -sgn
        others = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        uv = np.stack([p[rows, others[:, 0]], p[rows, others[:, 1]]], -1)
        face = np.where(axis == 2, (sgn > 0).astype(np.int64), 2 + 2 * axis + (sgn > 0))
        return n, uv, face


class _Sphere(_Prim):
    def __init__(self, centre, radius, material, centres=None):
        self.centre = np.asarray(centre, np.float64)
        self.radius = float(radius)
        self.materials = [material]
        if centres is not None:
            self.set_path(centres, np.zeros(len(centres)))

    def intersect(self, o, d, inv, frame):
        c, _ = self.motion_at(frame)
        q = [o[a] - float(c[a]) for a in range(3)]
        a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        b = q[0] * d[0] + q[1] * d[1] + q[2] * d[2]
        cc = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] - self.radius**2
        disc = b * b - a * cc
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        return np.where((disc > 0) & (t > _EPS), t, np.inf)

    def surface(self, p, frame):
        c, _ = self.motion_at(frame)
        q = p - c
        n = q / np.linalg.norm(q, axis=-1, keepdims=True)
        r = self.radius
        uv = np.stack([r * np.arctan2(n[:, 1], n[:, 0]), r * np.arccos(np.clip(n[:, 2], -1, 1))], -1)
        return n, uv, np.zeros(len(q), np.int64)

    def aabb(self, frame: int = 0):
        c, _ = self.motion_at(frame)
        return c - self.radius, c + self.radius


class _Cylinder(_Prim):
    """Vertical capped cylinder: axis through ``centre_xy``, from z0 to z1; faces 0 side, 1 caps."""

    def __init__(self, centre_xy, z0, z1, radius, material, cap_material=None):
        self.centre = np.array([centre_xy[0], centre_xy[1], 0.5 * (z0 + z1)], np.float64)
        self.z0, self.z1, self.radius = float(z0), float(z1), float(radius)
        self.materials = [material, cap_material or material]

    def intersect(self, o, d, inv, frame):
        qx, qy = o[0] - float(self.centre[0]), o[1] - float(self.centre[1])
        a = d[0] * d[0] + d[1] * d[1]
        b = qx * d[0] + qy * d[1]
        cc = qx * qx + qy * qy - self.radius**2
        disc = b * b - a * cc
        ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12)
        zs = o[2] + ts * d[2]
        best = np.where((disc > 0) & (ts > _EPS) & (zs >= self.z0) & (zs <= self.z1), ts, np.inf)
        for zc in (self.z0, self.z1):
            tc = (zc - o[2]) * inv[2]
            x, y = qx + tc * d[0], qy + tc * d[1]
            ok = (tc > _EPS) & (x * x + y * y <= self.radius**2)
            best = np.minimum(best, np.where(ok, tc, np.inf))
        return best

    def surface(self, p, frame):
        q = p - self.centre
        rr = np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2)
        hz = 0.5 * (self.z1 - self.z0)
        cap = np.abs(q[:, 2]) / hz > rr / self.radius
        n = np.zeros_like(q)
        n[:, 0] = np.where(cap, 0.0, q[:, 0] / np.maximum(rr, 1e-12))
        n[:, 1] = np.where(cap, 0.0, q[:, 1] / np.maximum(rr, 1e-12))
        n[:, 2] = np.where(cap, np.sign(q[:, 2]), 0.0)
        ang = self.radius * np.arctan2(q[:, 1], q[:, 0])
        uv = np.where(cap[:, None], q[:, :2], np.stack([ang, p[:, 2]], -1))
        return n, uv, cap.astype(np.int64)

    def aabb(self, frame: int = 0):
        r = self.radius
        return (np.array([self.centre[0] - r, self.centre[1] - r, self.z0]),
                np.array([self.centre[0] + r, self.centre[1] + r, self.z1]))


# ----------------------------------------------------------------------------------------------
# scene description and tracing
# ----------------------------------------------------------------------------------------------
@dataclass
class _Light:
    position: np.ndarray
    colour: np.ndarray
    intensity: float
    falloff: float
    fill_dir: np.ndarray
    fill: np.ndarray
    ambient: np.ndarray


def _box_corners(lo, hi):
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


@dataclass
class _World:
    room: _Room
    groups: list  # [(lo, hi, [prims])]: static prims under one bounding box
    moving: list  # moving prims
    prims: list  # all prims, index = pid
    light: _Light

    def trace(self, o, d, frame, include_room=True, camera=None):
        """Closest hit of rays ``o`` (3 scalars or [R] arrays), ``d`` (3 [R] arrays) at ``frame``.

        ``camera``: optional (K, c2w pose, H, W) when the rays are the full pixel grid of that camera,
        row-major; groups are then culled to the image rectangle their bounding box projects to.
        Returns (t [R], primitive id [R]); id 0 is the room, -1 a miss (only without the room)."""
        R = len(d[0])
        inv = tuple(_safe_inv(x) for x in d)
        if include_room:
            best = self.room.intersect(o, d, inv, frame)
            pid = np.zeros(R, np.int64)
        else:
            best = np.full(R, np.inf, dtype=d[0].dtype)
            pid = np.full(R, -1, np.int64)
        entries = [(lo, hi, prims) for lo, hi, prims in self.groups]
        entries += [(*p.aabb(frame), [p]) for p in self.moving]
        for lo, hi, prims in entries:
            idx = None
            if camera is not None:
                idx = _project_rect(lo, hi, *camera)
                if idx is not None and idx.size == 0:
                    continue
            if idx is None:
                tn, tf = _slab(o, inv, lo, hi)
                cand = np.nonzero((tf >= np.maximum(tn, 0.0)) & (tn < best))[0]
            else:
                sub = lambda v: v[idx] if isinstance(v, np.ndarray) else v  # noqa: E731
                tn, tf = _slab(tuple(sub(v) for v in o), tuple(v[idx] for v in inv), lo, hi)
                cand = idx[(tf >= np.maximum(tn, 0.0)) & (tn < best[idx])]
            if cand.size == 0:
                continue
            os_ = tuple(v[cand] if isinstance(v, np.ndarray) else v for v in o)
            ds_ = tuple(v[cand] for v in d)
            is_ = tuple(v[cand] for v in inv)
            bs, ps = best[cand], pid[cand]
            for prim in prims:
                t = prim.intersect(os_, ds_, is_, frame)
                m = t < bs
                bs = np.where(m, t, bs)
                ps = np.where(m, prim.pid, ps)
            best[cand], pid[cand] = bs, ps
        return best, pid


def _project_rect(lo, hi, K, pose, H, W):
    """Flat pixel indices of the image rectangle covering the projection of box [lo, hi]; None when
    the box reaches behind the camera (no culling), an empty array when it is out of view."""
    X = (_box_corners(lo, hi) - pose[:3, 3]) @ pose[:3, :3]
    z = X[:, 2]
    if np.all(z <= 0):
        return np.zeros(0, np.int64)
    if np.any(z <= 1e-3):
        return None
    x = K[0, 0] * X[:, 0] / z + K[0, 2]
    y = K[1, 1] * X[:, 1] / z + K[1, 2]
    x0, x1 = max(int(math.floor(x.min())) - 1, 0), min(int(math.ceil(x.max())) + 2, W)
    y0, y1 = max(int(math.floor(y.min())) - 1, 0), min(int(math.ceil(y.max())) + 2, H)
    if x0 >= x1 or y0 >= y1:
        return np.zeros(0, np.int64)
    if (x1 - x0) * (y1 - y0) > 0.7 * H * W:
        return None
    return (np.arange(y0, y1)[:, None] * W + np.arange(x0, x1)[None, :]).ravel()


@dataclass
class SyntheticScene:
    """A rendered synthetic sequence with exact ground truth (see the module docstring for units)."""

    rgb: np.ndarray  # uint8 [T,H,W,3]
    depth: np.ndarray  # float32 [T,H,W] metres, z-depth
    normals: np.ndarray  # float32 [T,3,H,W] camera axes, toward the camera
    poses: np.ndarray  # float64 [T,4,4] camera-to-world
    intrinsics: np.ndarray  # float64 [3,3]
    motion_mask: np.ndarray  # bool [T,H,W]
    fps: float = 15.0
    seed: int = 0
    settings: dict = field(default_factory=dict)
    _world: Any = field(default=None, repr=False)

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    def rgb_float(self) -> torch.Tensor:
        """RGB as torch float32 ``[T,3,H,W]`` in ``[0,1]``."""
        return torch.from_numpy(self.rgb).permute(0, 3, 1, 2).float().div_(255.0).contiguous()

    def write_folder(self, path) -> Path:
        """Write the generic folder format read by ``depthsync_tasks.inputs`` (see its docstring):
        ``rgb/000000.png``..., ``depth/000000.png`` (uint16 millimetres), ``poses.txt``,
        ``intrinsics.txt``, ``meta.json``. Returns the folder."""
        import cv2

        path = Path(path)
        (path / "rgb").mkdir(parents=True, exist_ok=True)
        (path / "depth").mkdir(parents=True, exist_ok=True)
        depth_scale = 1000.0
        for t in range(self.num_frames):
            cv2.imwrite(str(path / "rgb" / f"{t:06d}.png"), self.rgb[t][..., ::-1])
            mm = np.clip(np.round(self.depth[t] * depth_scale), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(path / "depth" / f"{t:06d}.png"), mm)
        with open(path / "poses.txt", "w") as f:
            for P in self.poses:
                f.write(" ".join(f"{v:.10g}" for v in P.reshape(-1)) + "\n")
        K = self.intrinsics
        (path / "intrinsics.txt").write_text(f"{K[0, 0]:.10g} {K[1, 1]:.10g} {K[0, 2]:.10g} {K[1, 2]:.10g}\n")
        meta = {
            "depth_scale": depth_scale,
            "fps": self.fps,
            "source": "depthsync_tasks.synthetic.render_scene",
            "seed": self.seed,
            "settings": self.settings,
        }
        (path / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
        return path

    def write_video(self, path, fps: float | None = None) -> Path:
        """Write the RGB frames as an mp4 (H.264 via PyAV)."""
        from .visualize import write_video

        return write_video(self.rgb, path, fps=self.fps if fps is None else fps)

    def cast(self, frame: int, pixels: np.ndarray):
        """Cast rays through ``pixels [M,2]`` (x, y) of camera ``frame`` against the analytic scene.

        Returns (z-depth [M] float64, world points [M,3], primitive id [M])."""
        pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
        K, P = self.intrinsics, self.poses[frame]
        dc = np.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1],
                       np.ones(len(pixels))], -1)
        d = dc @ P[:3, :3].T
        o = tuple(float(v) for v in P[:3, 3])
        t, pid = self._world.trace(o, tuple(np.ascontiguousarray(d[:, a]) for a in range(3)), frame)
        return t, P[:3, 3][None] + t[:, None] * d, pid


# ----------------------------------------------------------------------------------------------
# scene generation
# ----------------------------------------------------------------------------------------------
def _rotation_c2w(yaw, pitch, roll):
    """Camera-to-world rotations [T,3,3]: columns x right, y down, z forward (world z up)."""
    f = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
    r = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)  # f x up, normalised
    dn = np.cross(f, r)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r2 = cr * r + sr * dn
    d2 = -sr * r + cr * dn
    return np.stack([r2, d2, f], -1)


def _smooth_signal(rng, times, amp, omega_range, n=3):
    """Sum of ``n`` sinusoids with total amplitude ``amp``: bounded, smooth, random."""
    w = rng.dirichlet(np.ones(n))
    out = np.zeros_like(times)
    for k in range(n):
        om = rng.uniform(*omega_range)
        out += amp * w[k] * np.sin(om * times + rng.uniform(0, 2 * np.pi))
    return out


def _camera_path(rng, T, fps, region_lo, region_hi, motion_scale, jitter):
    t = np.arange(T) / fps
    centre = rng.uniform(region_lo, region_hi)
    half = 0.5 * (region_hi - region_lo)
    pos = np.zeros((T, 3))
    for a in range(3):
        room_left = np.minimum(centre[a] - region_lo[a], region_hi[a] - centre[a])
        amp = min(room_left, half[a]) * rng.uniform(0.5, 1.0)
        pos[:, a] = centre[a] + _smooth_signal(rng, t, amp, (0.15 * motion_scale, 0.6 * motion_scale))
        pos[:, a] += _smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    yaw = rng.uniform(-np.pi, np.pi) + _smooth_signal(rng, t, rng.uniform(0.3, 0.9), (0.1 * motion_scale, 0.5 * motion_scale))
    pitch = rng.uniform(-0.35, 0.1) + _smooth_signal(rng, t, rng.uniform(0.05, 0.2), (0.1 * motion_scale, 0.5 * motion_scale))
    roll = rng.uniform(-0.05, 0.05) + _smooth_signal(rng, t, rng.uniform(0.0, 0.06), (0.1, 0.6))
    yaw = yaw + _smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    pitch = pitch + _smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, :3, :3] = _rotation_c2w(yaw, pitch, roll)
    poses[:, :3, 3] = pos
    return poses


class _Builder:
    def __init__(self, rng, kinds, room_lo, room_hi, cam_xy):
        self.rng, self.kinds = rng, kinds
        self.room_lo, self.room_hi = room_lo, room_hi
        self.cam_xy = cam_xy  # [T,2] camera positions (subsampled)
        self.groups: list[list[_Prim]] = []
        self.footprints: list[tuple[np.ndarray, float]] = []

    def mat(self, scale=1.0):
        return _random_material(self.rng, self.kinds, scale)

    def free(self, xy, radius, clearance=0.4):
        if np.min(np.linalg.norm(self.cam_xy - xy, axis=1)) < radius + clearance:
            return False
        for c, r in self.footprints:
            if np.linalg.norm(c - xy) < 0.85 * (r + radius):
                return False
        return True

    def place(self, w, dp, against_wall=True):
        """Choose (centre_xy, yaw) for a footprint ``w x dp`` or None."""
        rng = self.rng
        lo, hi = self.room_lo, self.room_hi
        radius = 0.5 * math.hypot(w, dp)
        for _ in range(20):
            if against_wall:
                wall = rng.integers(4)
                gap = rng.uniform(0.0, 0.08) + dp / 2
                if wall == 0:
                    xy, yaw = np.array([rng.uniform(lo[0] + w / 2, hi[0] - w / 2), lo[1] + gap]), 0.0
                elif wall == 1:
                    xy, yaw = np.array([rng.uniform(lo[0] + w / 2, hi[0] - w / 2), hi[1] - gap]), np.pi
                elif wall == 2:
                    xy, yaw = np.array([lo[0] + gap, rng.uniform(lo[1] + w / 2, hi[1] - w / 2)]), -np.pi / 2
                else:
                    xy, yaw = np.array([hi[0] - gap, rng.uniform(lo[1] + w / 2, hi[1] - w / 2)]), np.pi / 2
                yaw += rng.uniform(-0.12, 0.12) if rng.uniform() < 0.3 else 0.0
            else:
                xy = rng.uniform(lo[:2] + radius, hi[:2] - radius)
                yaw = rng.uniform(-np.pi, np.pi)
            if self.free(xy, radius):
                self.footprints.append((xy, radius))
                return xy, yaw
        return None

    @staticmethod
    def _at(xy, yaw, local):
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([xy[0] + c * local[0] - s * local[1], xy[1] + s * local[0] + c * local[1], local[2]])

    def add_clutter(self, prims, xy, yaw, w, dp, z):
        rng = self.rng
        for _ in range(rng.integers(0, 4)):
            lx, ly = rng.uniform(-0.4 * w, 0.4 * w), rng.uniform(-0.35 * dp, 0.35 * dp)
            kind = rng.integers(3)
            if kind == 0:
                hs = rng.uniform([0.04, 0.04, 0.02], [0.15, 0.12, 0.12])
                prims.append(_Box(self._at(xy, yaw, [lx, ly, z + hs[2]]), hs, yaw + rng.uniform(-0.5, 0.5), self.mat(0.3)))
            elif kind == 1:
                r = rng.uniform(0.03, 0.08)
                p = self._at(xy, yaw, [lx, ly, 0])
                prims.append(_Cylinder(p[:2], z, z + rng.uniform(0.06, 0.3), r, self.mat(0.3)))
            else:
                r = rng.uniform(0.04, 0.12)
                prims.append(_Sphere(self._at(xy, yaw, [lx, ly, z + r]), r, self.mat(0.3)))

    def furniture(self, kind):
        rng = self.rng
        prims: list[_Prim] = []
        if kind == "table":
            w, dp, h = rng.uniform(0.7, 1.6), rng.uniform(0.5, 1.0), rng.uniform(0.65, 0.8)
            pl = self.place(w, dp, against_wall=rng.uniform() < 0.5)
            if pl is None:
                return
            xy, yaw = pl
            top = self.mat()
            prims.append(_Box(self._at(xy, yaw, [0, 0, h - 0.02]), [w / 2, dp / 2, 0.02], yaw, top))
            leg = self.mat(0.5)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    c = self._at(xy, yaw, [sx * (w / 2 - 0.05), sy * (dp / 2 - 0.05), (h - 0.04) / 2])
                    if rng.uniform() < 0.5:
                        prims.append(_Box(c, [0.025, 0.025, (h - 0.04) / 2], yaw, leg))
                    else:
                        prims.append(_Cylinder(c[:2], 0.0, h - 0.04, 0.025, leg))
            self.add_clutter(prims, xy, yaw, w, dp, h)
        elif kind == "chair":
            w = rng.uniform(0.4, 0.55)
            h = rng.uniform(0.42, 0.5)
            pl = self.place(w, w, against_wall=rng.uniform() < 0.3)
            if pl is None:
                return
            xy, yaw = pl
            m = self.mat()
            prims.append(_Box(self._at(xy, yaw, [0, 0, h]), [w / 2, w / 2, 0.025], yaw, m))
            bh = rng.uniform(0.35, 0.5)
            prims.append(_Box(self._at(xy, yaw, [0, -w / 2 + 0.02, h + bh / 2]), [w / 2, 0.02, bh / 2], yaw, m))
            for sx in (-1, 1):
                for sy in (-1, 1):
                    c = self._at(xy, yaw, [sx * (w / 2 - 0.03), sy * (w / 2 - 0.03), h / 2])
                    prims.append(_Box(c, [0.018, 0.018, h / 2], yaw, m))
        elif kind == "cabinet":
            w, dp, h = rng.uniform(0.5, 1.5), rng.uniform(0.35, 0.6), rng.uniform(0.6, 2.0)
            pl = self.place(w, dp)
            if pl is None:
                return
            xy, yaw = pl
            prims.append(_Box(self._at(xy, yaw, [0, 0, h / 2]), [w / 2, dp / 2, h / 2], yaw, self.mat()))
            n = rng.integers(1, 4)
            front = self.mat(0.5)
            for k in range(n):  # drawer / door fronts protruding slightly
                zc = h * (k + 0.5) / n
                prims.append(_Box(self._at(xy, yaw, [0, dp / 2 + 0.01, zc]),
                                  [w / 2 - 0.03, 0.01, h / (2 * n) - 0.03], yaw, front))
            if h < 1.2:
                self.add_clutter(prims, xy, yaw, w, dp, h)
        elif kind == "shelf":
            w, dp, h = rng.uniform(0.6, 1.4), rng.uniform(0.25, 0.4), rng.uniform(1.0, 2.2)
            pl = self.place(w, dp)
            if pl is None:
                return
            xy, yaw = pl
            m = self.mat()
            for sx in (-1, 1):
                prims.append(_Box(self._at(xy, yaw, [sx * (w / 2 - 0.015), 0, h / 2]), [0.015, dp / 2, h / 2], yaw, m))
            prims.append(_Box(self._at(xy, yaw, [0, -dp / 2 + 0.005, h / 2]), [w / 2, 0.005, h / 2], yaw, self.mat()))
            n = rng.integers(3, 6)
            for k in range(n):
                z = h * k / (n - 1) if k < n - 1 else h - 0.015
                z = max(z, 0.015)
                prims.append(_Box(self._at(xy, yaw, [0, 0, z]), [w / 2 - 0.03, dp / 2, 0.015], yaw, m))
                if k < n - 1:
                    nb = rng.integers(0, 6)
                    x = -w / 2 + 0.05
                    for _ in range(nb):  # books
                        bw = rng.uniform(0.02, 0.06)
                        bh = rng.uniform(0.5, 0.9) * (h / (n - 1) - 0.04)
                        if x + bw > w / 2 - 0.05:
                            break
                        prims.append(_Box(self._at(xy, yaw, [x + bw / 2, 0, z + 0.015 + bh / 2]),
                                          [bw / 2, dp / 2 - 0.03, bh / 2], yaw, self.mat(0.3)))
                        x += bw + rng.uniform(0.0, 0.05)
        elif kind == "sofa":
            w, dp = rng.uniform(1.2, 2.2), rng.uniform(0.7, 1.0)
            pl = self.place(w, dp)
            if pl is None:
                return
            xy, yaw = pl
            m = self.mat()
            sh = rng.uniform(0.35, 0.5)
            prims.append(_Box(self._at(xy, yaw, [0, 0.05, sh / 2]), [w / 2, dp / 2 - 0.05, sh / 2], yaw, m))
            bh = rng.uniform(0.7, 0.95)
            prims.append(_Box(self._at(xy, yaw, [0, -dp / 2 + 0.1, bh / 2]), [w / 2, 0.1, bh / 2], yaw, m))
            for sx in (-1, 1):
                prims.append(_Box(self._at(xy, yaw, [sx * (w / 2 - 0.08), 0.05, sh / 2 + 0.1]),
                                  [0.08, dp / 2 - 0.05, sh / 2 + 0.1], yaw, m))
            if rng.uniform() < 0.7:  # cushion
                prims.append(_Sphere(self._at(xy, yaw, [rng.uniform(-w / 3, w / 3), -dp / 2 + 0.3, sh + 0.1]),
                                     0.12, self.mat(0.3)))
        elif kind == "lamp":
            pl = self.place(0.4, 0.4, against_wall=rng.uniform() < 0.6)
            if pl is None:
                return
            xy, _ = pl
            h = rng.uniform(1.2, 1.8)
            prims.append(_Cylinder(xy, 0.0, 0.03, 0.15, self.mat(0.5)))
            prims.append(_Cylinder(xy, 0.03, h, 0.015, self.mat(0.5)))
            if rng.uniform() < 0.5:
                prims.append(_Sphere([xy[0], xy[1], h + 0.12], 0.15, self.mat()))
            else:
                prims.append(_Cylinder(xy, h, h + 0.25, 0.18, self.mat()))
        elif kind == "bin":
            r = rng.uniform(0.1, 0.35)
            pl = self.place(2 * r, 2 * r, against_wall=rng.uniform() < 0.5)
            if pl is None:
                return
            xy, _ = pl
            prims.append(_Cylinder(xy, 0.0, rng.uniform(0.3, 1.0), r, self.mat(), self.mat()))
        elif kind == "ball":
            r = rng.uniform(0.1, 0.35)
            pl = self.place(2 * r, 2 * r, against_wall=False)
            if pl is None:
                return
            xy, _ = pl
            prims.append(_Sphere([xy[0], xy[1], r], r, self.mat()))
        elif kind == "box":
            hs = rng.uniform([0.1, 0.1, 0.1], [0.45, 0.45, 0.45])
            pl = self.place(2 * hs[0], 2 * hs[1], against_wall=rng.uniform() < 0.4)
            if pl is None:
                return
            xy, yaw = pl
            yaw = rng.uniform(-np.pi, np.pi) if rng.uniform() < 0.5 else yaw
            prims.append(_Box([xy[0], xy[1], hs[2]], hs, yaw, self.mat()))
            if rng.uniform() < 0.5:  # stacked
                hs2 = hs * rng.uniform(0.4, 0.9, 3)
                prims.append(_Box([xy[0], xy[1], 2 * hs[2] + hs2[2]], hs2, yaw + rng.uniform(-0.6, 0.6), self.mat()))
        if prims:
            self.groups.append(prims)

    def wall_decor(self):
        """Pictures, doors, panels: thin boxes on the walls (not subject to the camera clearance)."""
        rng = self.rng
        lo, hi = self.room_lo, self.room_hi
        for _ in range(rng.integers(1, 6)):
            wall = rng.integers(4)
            door = rng.uniform() < 0.2
            w = rng.uniform(0.8, 1.0) if door else rng.uniform(0.3, 1.3)
            h = rng.uniform(1.9, 2.1) if door else rng.uniform(0.25, 1.0)
            zc = h / 2 if door else rng.uniform(1.0, min(2.1, hi[2] - 0.3))
            th = rng.uniform(0.01, 0.05)
            if wall < 2:
                x = rng.uniform(lo[0] + w / 2 + 0.05, hi[0] - w / 2 - 0.05)
                y = lo[1] + th if wall == 0 else hi[1] - th
                half = [w / 2, th, h / 2]
            else:
                y = rng.uniform(lo[1] + w / 2 + 0.05, hi[1] - w / 2 - 0.05)
                x = lo[0] + th if wall == 2 else hi[0] - th
                half = [th, w / 2, h / 2]
            self.groups.append([_Box([x, y, zc], half, 0.0, self.mat(0.7))])


_FURNITURE = ("table", "chair", "cabinet", "shelf", "sofa", "lamp", "bin", "ball", "box")

_DEFAULTS: dict[str, Any] = {
    "fps": 15.0,
    "fov_deg": None,  # horizontal field of view; None -> random in [55, 80]
    "num_objects": None,  # furniture groups; None -> random in [4, 10)
    "textures": TEXTURE_KINDS,
    "shadows": True,
    "motion_scale": 1.0,  # speed of the camera's smooth motion
    "jitter": 1.0,  # hand-held tremor amplitude (x 3 mm / 0.17 deg)
    "noise": 0.0,  # std of additive Gaussian sensor noise on [0,1] RGB
    "blur": 0.0,  # Gaussian blur sigma in pixels (optical blur)
    "flicker": 0.0,  # relative per-frame light intensity variation
    "object_speed": 1.0,  # speed of moving objects
}


def render_scene(
    seed: int,
    num_frames: int = 48,
    height: int = 96,
    width: int = 128,
    moving_objects: int = 0,
    **kw: Any,
) -> SyntheticScene:
    """Render a procedural indoor scene along a hand-held-like camera path.

    Args:
        seed: decides everything (room, furniture, textures, lights, camera path, moving objects).
        num_frames, height, width: ``T``, ``H``, ``W``.
        moving_objects: number of independently moving spheres / boxes (rigid, translating,
            boxes also turning), placed in front of the camera's mean view.
        **kw: ``fps`` (15; the camera path is defined in seconds), ``fov_deg`` (horizontal FOV,
            default random 55-80), ``num_objects`` (furniture groups), ``textures`` (subset of
            ``TEXTURE_KINDS``), ``shadows`` (True), ``motion_scale`` (1), ``jitter`` (1),
            ``noise`` (0), ``blur`` (0), ``flicker`` (0), ``object_speed`` (1).

    Returns:
        :class:`SyntheticScene` (rgb uint8 ``[T,H,W,3]``, depth ``[T,H,W]`` metres, normals
        ``[T,3,H,W]``, poses ``[T,4,4]`` c2w, intrinsics ``[3,3]``, motion_mask ``[T,H,W]``).
    """
    unknown = set(kw) - set(_DEFAULTS)
    if unknown:
        raise TypeError(f"render_scene() got unknown options {sorted(unknown)}; allowed: {sorted(_DEFAULTS)}")
    opt = {**_DEFAULTS, **kw}
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if height < 8 or width < 8:
        raise ValueError(f"height and width must be >= 8, got {height}x{width}")
    if moving_objects < 0:
        raise ValueError(f"moving_objects must be >= 0, got {moving_objects}")
    kinds = tuple(opt["textures"])
    bad = [k for k in kinds if k not in TEXTURE_KINDS]
    if not kinds or bad:
        raise ValueError(f"textures must be a non-empty subset of {TEXTURE_KINDS}, got {kinds}")
    if opt["fps"] <= 0:
        raise ValueError(f"fps must be > 0, got {opt['fps']}")

    rng = np.random.default_rng(seed)
    T, H, W = int(num_frames), int(height), int(width)

    # 1. room and camera
    size = np.array([rng.uniform(3.5, 7.0), rng.uniform(3.5, 8.0), rng.uniform(2.4, 3.2)])
    room_lo = np.array([-size[0] / 2, -size[1] / 2, 0.0])
    room_hi = np.array([size[0] / 2, size[1] / 2, size[2]])
    margin = 1.1
    region_lo = np.array([room_lo[0] + margin, room_lo[1] + margin, 1.0])
    region_hi = np.array([room_hi[0] - margin, room_hi[1] - margin, min(1.8, size[2] - 0.5)])
    poses = _camera_path(rng, T, float(opt["fps"]), region_lo, region_hi, float(opt["motion_scale"]), float(opt["jitter"]))
    fov = math.radians(opt["fov_deg"] if opt["fov_deg"] is not None else rng.uniform(55, 80))
    f = (W / 2) / math.tan(fov / 2)
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=np.float64)

    # 2. materials and furniture
    floor_kinds = [k for k in kinds if k in ("wood", "tiles", "checker", "marble", "noise")] or list(kinds)
    wall_kinds = [k for k in kinds if k in ("plain", "noise", "stripes", "bricks", "tiles", "marble")] or list(kinds)
    room_mats = [_random_material(rng, floor_kinds, 1.5), _random_material(rng, wall_kinds, 2.0)]
    room_mats += [_random_material(rng, wall_kinds, 2.0) for _ in range(4)] if rng.uniform() < 0.4 else \
        [_random_material(rng, wall_kinds, 2.0)] * 4
    for m in room_mats[2:]:
        m.detail = max(m.detail, 0.15)
    room = _Room(room_lo, room_hi, room_mats)
    builder = _Builder(rng, kinds, room_lo, room_hi, poses[:: max(1, T // 200), :2, 3])
    n_obj = int(opt["num_objects"]) if opt["num_objects"] is not None else int(rng.integers(4, 10))
    for _ in range(n_obj):
        builder.furniture(str(rng.choice(_FURNITURE)))
    builder.wall_decor()

    # 3. moving objects, in front of the mean view
    times = np.arange(T) / float(opt["fps"])
    moving: list[_Prim] = []
    fwd = poses[:, :3, 2].mean(0)
    fwd[2] = 0.0
    fwd /= max(np.linalg.norm(fwd), 1e-9)
    cam_mean = poses[:, :3, 3].mean(0)
    for k in range(moving_objects):
        r = rng.uniform(0.12, 0.3)
        for _ in range(30):
            anchor = cam_mean + fwd * rng.uniform(1.2, 2.5) + rng.uniform(-0.6, 0.6, 3) * [1, 1, 0]
            anchor[2] = rng.uniform(r + 0.05, 1.6)
            path = np.stack([anchor[a] + _smooth_signal(rng, times, amp, (0.6 * opt["object_speed"], 1.6 * opt["object_speed"]), n=2)
                             for a, amp in enumerate([rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.6), rng.uniform(0.0, 0.2)])], -1)
            path = np.clip(path, room_lo + r + 0.02, room_hi - r - 0.02)
            if np.min(np.linalg.norm(path - poses[:, :3, 3], axis=1)) > r * 1.8 + 0.3:
                break
        if rng.uniform() < 0.5:
            moving.append(_Sphere(path[0], r, _random_material(rng, kinds, 0.4), centres=path))
        else:
            yaws = rng.uniform(-np.pi, np.pi) + rng.uniform(-1.0, 1.0) * opt["object_speed"] * times
            hs = rng.uniform(0.6, 1.0, 3) * r
            moving.append(_Box(path[0], hs, yaws[0], _random_material(rng, kinds, 0.4), centres=path, yaws=yaws))

    # 4. light
    lpos = np.array([rng.uniform(room_lo[0] + 0.5, room_hi[0] - 0.5), rng.uniform(room_lo[1] + 0.5, room_hi[1] - 0.5),
                     size[2] - rng.uniform(0.2, 0.6)])
    warm = rng.uniform(-1, 1)
    lcol = np.array([1.0 + 0.15 * warm, 1.0, 1.0 - 0.15 * warm])
    fill_dir = rng.normal(size=3)
    fill_dir[2] = abs(fill_dir[2]) + 0.5
    fill_dir /= np.linalg.norm(fill_dir)
    light = _Light(position=lpos, colour=lcol, intensity=rng.uniform(1.0, 2.5), falloff=rng.uniform(2.0, 5.0),
                   fill_dir=fill_dir, fill=np.full(3, rng.uniform(0.05, 0.3)), ambient=np.full(3, rng.uniform(0.08, 0.3)))

    prims: list[_Prim] = [room]
    groups = []
    for g in builder.groups:
        los, his = zip(*(p.aabb() for p in g))
        groups.append((np.min(los, 0) - 1e-3, np.max(his, 0) + 1e-3, g))
        prims.extend(g)
    prims.extend(moving)
    for i, p in enumerate(prims):
        p.pid = i
    world = _World(room=room, groups=groups, moving=moving, prims=prims, light=light)
    moving_ids = np.array([p.pid for p in moving], np.int64)

    # 5. render frame by frame
    flicker = 1.0 + float(opt["flicker"]) * rng.uniform(0.5, 1.0) * np.sin(times * rng.uniform(3, 9) + rng.uniform(0, 6))
    ys, xs = np.mgrid[0:H, 0:W]
    dcam = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones((H, W))], -1).reshape(-1, 3)
    rgb = np.empty((T, H, W, 3), np.uint8)
    depth = np.empty((T, H, W), np.float32)
    normals = np.empty((T, 3, H, W), np.float32)
    mmask = np.zeros((T, H, W), bool)
    exposure = None
    noise_rng = np.random.default_rng([seed, 1])
    lpos = light.position.astype(np.float32)
    fill_dir = light.fill_dir.astype(np.float32)
    for fr in range(T):
        P = poses[fr]
        dw = (dcam @ P[:3, :3].T).astype(np.float32)
        d = tuple(np.ascontiguousarray(dw[:, a]) for a in range(3))
        o = tuple(float(v) for v in P[:3, 3])
        t, pid = world.trace(o, d, fr, camera=(K, P, H, W))
        p = dw * t[:, None] + P[:3, 3].astype(np.float32)[None]
        n_world = np.zeros_like(p)
        albedo = np.zeros_like(p)
        dn = np.sqrt(dcam[:, 0] ** 2 + dcam[:, 1] ** 2 + 1.0).astype(np.float32)
        for i in np.unique(pid):
            sel = np.nonzero(pid == i)[0]
            prim = prims[i]
            n_i, uv, face = prim.surface(p[sel].astype(np.float64), fr)
            n_world[sel] = n_i
            cosang = np.abs(np.einsum("ij,ij->i", n_i, dw[sel])) / dn[sel]
            fp = (t[sel] * dn[sel] / f / np.maximum(cosang, 0.2)).astype(np.float32)
            uv = uv.astype(np.float32)
            if len(prim.materials) == 1:
                albedo[sel] = prim.materials[0].albedo(uv, fp)
            else:
                for fc in np.unique(face):
                    ss = face == fc
                    albedo[sel[ss]] = prim.materials[int(fc)].albedo(uv[ss], fp[ss])
        flip = np.einsum("ij,ij->i", n_world, dw) > 0  # orient toward the camera
        n_world[flip] *= -1
        # lighting: point light (with shadows), directional fill, hemispherical ambient
        Lv = lpos[None] - p
        dist2 = np.einsum("ij,ij->i", Lv, Lv)
        lam = np.maximum(np.einsum("ij,ij->i", n_world, Lv) / np.sqrt(dist2), 0.0)
        if opt["shadows"]:
            lit = np.nonzero(lam > 0)[0]
            so = p[lit] + 2e-3 * n_world[lit]
            ts, _ = world.trace(tuple(np.ascontiguousarray(so[:, a]) for a in range(3)),
                                tuple(np.ascontiguousarray(Lv[lit, a]) for a in range(3)), fr, include_room=False)
            lam[lit[ts < 1.0]] *= 0.15
        diffuse = (light.intensity * flicker[fr] * lam / (1.0 + dist2 / light.falloff**2))[:, None] * light.colour[None]
        fillv = np.maximum(n_world @ fill_dir, 0.0)[:, None] * light.fill[None]
        amb = light.ambient[None] * (0.8 + 0.2 * n_world[:, 2:3])
        lin = (albedo * (diffuse + fillv + amb)).reshape(H, W, 3)
        if exposure is None:
            exposure = 0.8 / max(float(np.percentile(lin.mean(-1), 95)), 1e-3)
        rgb[fr] = _to_uint8(lin, exposure, opt, noise_rng)
        depth[fr] = t.reshape(H, W)
        normals[fr] = (n_world @ P[:3, :3].astype(np.float32)).reshape(H, W, 3).transpose(2, 0, 1)  # R^T n
        if len(moving_ids):
            mmask[fr] = np.isin(pid, moving_ids).reshape(H, W)
    nn = np.linalg.norm(normals, axis=1, keepdims=True)
    normals /= np.maximum(nn, 1e-12)
    settings = {"seed": seed, "num_frames": T, "height": H, "width": W, "moving_objects": moving_objects,
                **{k: (list(v) if isinstance(v, tuple) else v) for k, v in opt.items()}}
    return SyntheticScene(rgb=rgb, depth=depth, normals=normals, poses=poses, intrinsics=K, motion_mask=mmask,
                          fps=float(opt["fps"]), seed=seed, settings=settings, _world=world)


def _to_uint8(lin: np.ndarray, exposure: float, opt: dict, rng: np.random.Generator) -> np.ndarray:
    img = np.clip(lin * exposure, 0.0, 1.0) ** (1 / 2.2)
    if opt["blur"] > 0:
        import cv2

        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), float(opt["blur"]))
    if opt["noise"] > 0:
        img = img + rng.normal(0.0, float(opt["noise"]), img.shape).astype(np.float32)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def true_correspondences(scene: SyntheticScene, i: int, j: int, pixels: np.ndarray):
    """Where ``pixels [M,2]`` (x, y) of frame ``i`` land in frame ``j``.

    Casts the rays of frame ``i`` against the analytic scene, moves points on moving objects with
    their object, projects into camera ``j`` and casts again there to test occlusion.

    Returns:
        (points_j [M,2] float64 (x, y), visible [M] bool): visible is False where the point is behind
        camera ``j``, outside its image, or occluded there.
    """
    T = scene.num_frames
    if not (0 <= i < T and 0 <= j < T):
        raise IndexError(f"frames i={i}, j={j} out of range for a scene of {T} frames")
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    world = scene._world
    if world is None:
        raise ValueError("true_correspondences needs a scene returned by render_scene (it re-casts rays)")
    _, X, pid = scene.cast(i, pixels)
    for prim in world.moving:
        sel = pid == prim.pid
        if np.any(sel):
            X[sel] = prim.rot_world(prim.to_local(X[sel], i), j) + prim.centres[j]
    P = scene.poses[j]
    Xc = (X - P[:3, 3]) @ P[:3, :3]
    K = scene.intrinsics
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], -1)
    H, W = scene.depth.shape[1:]
    inside = (z > 1e-6) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    visible = np.zeros(len(pixels), bool)
    if np.any(inside):
        zj, _, _ = scene.cast(j, uv[inside])
        visible[inside] = np.abs(zj - z[inside]) <= 1e-3 * z[inside] + 1e-4
    uv[~np.isfinite(uv)] = np.nan
    return uv, visible
