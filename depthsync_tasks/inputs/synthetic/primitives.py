"""Analytic primitives of the synthetic scenes and their ray casting, one frame at a time, on rays
in structure-of-arrays form:

* ``intersect(o, d, inv, frame) -> t [R]``: ``o`` 3 scalars or ``[R]`` arrays, ``d`` / ``inv`` 3 ``[R]``
  arrays (``t`` is the ray parameter; inf = miss; with camera rays ``d`` has camera z = 1, so ``t``
  is z-depth);
* ``surface(p [M,3], frame) -> (normal world [M,3], uv [M,2] metres, face [M] int)``.

``World`` holds the primitives and lights and traces a frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from depthsync_tasks.inputs.synthetic.textures import EPS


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


class Primitive:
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


class Box(Primitive):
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
        return np.where((tf >= tn) & (tn > EPS), tn, np.inf)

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


class Room(Primitive):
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


class Sphere(Primitive):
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
        return np.where((disc > 0) & (t > EPS), t, np.inf)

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


class Cylinder(Primitive):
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
        best = np.where((disc > 0) & (ts > EPS) & (zs >= self.z0) & (zs <= self.z1), ts, np.inf)
        for zc in (self.z0, self.z1):
            tc = (zc - o[2]) * inv[2]
            x, y = qx + tc * d[0], qy + tc * d[1]
            ok = (tc > EPS) & (x * x + y * y <= self.radius**2)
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
class Light:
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
class World:
    room: Room
    groups: list  # [(lo, hi, [prims])]: static prims under one bounding box
    moving: list  # moving prims
    prims: list  # all prims, index = pid
    light: Light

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
