"""Scene generation: a furnished room from a seed, and a smooth hand-held-like camera path through it.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from depthsync_tasks.inputs.synthetic.primitives import Box, Cylinder, Primitive, Sphere
from depthsync_tasks.inputs.synthetic.textures import TEXTURE_KINDS, random_material


# ----------------------------------------------------------------------------------------------
# scene generation
# ----------------------------------------------------------------------------------------------
def rotation_c2w(yaw, pitch, roll):
    """Camera-to-world rotations [T,3,3]: columns x right, y down, z forward (world z up)."""
    f = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
    r = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)  # f x up, normalised
    dn = np.cross(f, r)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r2 = cr * r + sr * dn
    d2 = -sr * r + cr * dn
    return np.stack([r2, d2, f], -1)


def smooth_signal(rng, times, amp, omega_range, n=3):
    """Sum of ``n`` sinusoids with total amplitude ``amp``: bounded, smooth, random."""
    w = rng.dirichlet(np.ones(n))
    out = np.zeros_like(times)
    for k in range(n):
        om = rng.uniform(*omega_range)
        out += amp * w[k] * np.sin(om * times + rng.uniform(0, 2 * np.pi))
    return out


def camera_path(rng, T, fps, region_lo, region_hi, motion_scale, jitter):
    t = np.arange(T) / fps
    centre = rng.uniform(region_lo, region_hi)
    half = 0.5 * (region_hi - region_lo)
    pos = np.zeros((T, 3))
    for a in range(3):
        room_left = np.minimum(centre[a] - region_lo[a], region_hi[a] - centre[a])
        amp = min(room_left, half[a]) * rng.uniform(0.5, 1.0)
        pos[:, a] = centre[a] + smooth_signal(rng, t, amp, (0.15 * motion_scale, 0.6 * motion_scale))
        pos[:, a] += smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    yaw = rng.uniform(-np.pi, np.pi) + smooth_signal(rng, t, rng.uniform(0.3, 0.9),
                                                     (0.1 * motion_scale, 0.5 * motion_scale))
    pitch = rng.uniform(-0.35, 0.1) + smooth_signal(rng, t, rng.uniform(0.05, 0.2),
                                                    (0.1 * motion_scale, 0.5 * motion_scale))
    roll = rng.uniform(-0.05, 0.05) + smooth_signal(rng, t, rng.uniform(0.0, 0.06), (0.1, 0.6))
    yaw = yaw + smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    pitch = pitch + smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, :3, :3] = rotation_c2w(yaw, pitch, roll)
    poses[:, :3, 3] = pos
    return poses


class SceneBuilder:
    def __init__(self, rng, kinds, room_lo, room_hi, cam_xy):
        self.rng, self.kinds = rng, kinds
        self.room_lo, self.room_hi = room_lo, room_hi
        self.cam_xy = cam_xy  # [T,2] camera positions (subsampled)
        self.groups: list[list[Primitive]] = []
        self.footprints: list[tuple[np.ndarray, float]] = []

    def mat(self, scale=1.0):
        return random_material(self.rng, self.kinds, scale)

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
                prims.append(Box(self._at(xy, yaw, [lx, ly, z + hs[2]]), hs, yaw + rng.uniform(-0.5, 0.5),
                                 self.mat(0.3)))
            elif kind == 1:
                r = rng.uniform(0.03, 0.08)
                p = self._at(xy, yaw, [lx, ly, 0])
                prims.append(Cylinder(p[:2], z, z + rng.uniform(0.06, 0.3), r, self.mat(0.3)))
            else:
                r = rng.uniform(0.04, 0.12)
                prims.append(Sphere(self._at(xy, yaw, [lx, ly, z + r]), r, self.mat(0.3)))

    def furniture(self, kind):
        rng = self.rng
        prims: list[Primitive] = []
        if kind == "table":
            w, dp, h = rng.uniform(0.7, 1.6), rng.uniform(0.5, 1.0), rng.uniform(0.65, 0.8)
            pl = self.place(w, dp, against_wall=rng.uniform() < 0.5)
            if pl is None:
                return
            xy, yaw = pl
            top = self.mat()
            prims.append(Box(self._at(xy, yaw, [0, 0, h - 0.02]), [w / 2, dp / 2, 0.02], yaw, top))
            leg = self.mat(0.5)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    c = self._at(xy, yaw, [sx * (w / 2 - 0.05), sy * (dp / 2 - 0.05), (h - 0.04) / 2])
                    if rng.uniform() < 0.5:
                        prims.append(Box(c, [0.025, 0.025, (h - 0.04) / 2], yaw, leg))
                    else:
                        prims.append(Cylinder(c[:2], 0.0, h - 0.04, 0.025, leg))
            self.add_clutter(prims, xy, yaw, w, dp, h)
        elif kind == "chair":
            w = rng.uniform(0.4, 0.55)
            h = rng.uniform(0.42, 0.5)
            pl = self.place(w, w, against_wall=rng.uniform() < 0.3)
            if pl is None:
                return
            xy, yaw = pl
            m = self.mat()
            prims.append(Box(self._at(xy, yaw, [0, 0, h]), [w / 2, w / 2, 0.025], yaw, m))
            bh = rng.uniform(0.35, 0.5)
            prims.append(Box(self._at(xy, yaw, [0, -w / 2 + 0.02, h + bh / 2]), [w / 2, 0.02, bh / 2], yaw, m))
            for sx in (-1, 1):
                for sy in (-1, 1):
                    c = self._at(xy, yaw, [sx * (w / 2 - 0.03), sy * (w / 2 - 0.03), h / 2])
                    prims.append(Box(c, [0.018, 0.018, h / 2], yaw, m))
        elif kind == "cabinet":
            w, dp, h = rng.uniform(0.5, 1.5), rng.uniform(0.35, 0.6), rng.uniform(0.6, 2.0)
            pl = self.place(w, dp)
            if pl is None:
                return
            xy, yaw = pl
            prims.append(Box(self._at(xy, yaw, [0, 0, h / 2]), [w / 2, dp / 2, h / 2], yaw, self.mat()))
            n = rng.integers(1, 4)
            front = self.mat(0.5)
            for k in range(n):  # drawer / door fronts protruding slightly
                zc = h * (k + 0.5) / n
                prims.append(Box(self._at(xy, yaw, [0, dp / 2 + 0.01, zc]),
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
                prims.append(Box(self._at(xy, yaw, [sx * (w / 2 - 0.015), 0, h / 2]), [0.015, dp / 2, h / 2], yaw, m))
            prims.append(Box(self._at(xy, yaw, [0, -dp / 2 + 0.005, h / 2]), [w / 2, 0.005, h / 2], yaw, self.mat()))
            n = rng.integers(3, 6)
            for k in range(n):
                z = h * k / (n - 1) if k < n - 1 else h - 0.015
                z = max(z, 0.015)
                prims.append(Box(self._at(xy, yaw, [0, 0, z]), [w / 2 - 0.03, dp / 2, 0.015], yaw, m))
                if k < n - 1:
                    nb = rng.integers(0, 6)
                    x = -w / 2 + 0.05
                    for _ in range(nb):  # books
                        bw = rng.uniform(0.02, 0.06)
                        bh = rng.uniform(0.5, 0.9) * (h / (n - 1) - 0.04)
                        if x + bw > w / 2 - 0.05:
                            break
                        prims.append(Box(self._at(xy, yaw, [x + bw / 2, 0, z + 0.015 + bh / 2]),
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
            prims.append(Box(self._at(xy, yaw, [0, 0.05, sh / 2]), [w / 2, dp / 2 - 0.05, sh / 2], yaw, m))
            bh = rng.uniform(0.7, 0.95)
            prims.append(Box(self._at(xy, yaw, [0, -dp / 2 + 0.1, bh / 2]), [w / 2, 0.1, bh / 2], yaw, m))
            for sx in (-1, 1):
                prims.append(Box(self._at(xy, yaw, [sx * (w / 2 - 0.08), 0.05, sh / 2 + 0.1]),
                                  [0.08, dp / 2 - 0.05, sh / 2 + 0.1], yaw, m))
            if rng.uniform() < 0.7:  # cushion
                prims.append(Sphere(self._at(xy, yaw, [rng.uniform(-w / 3, w / 3), -dp / 2 + 0.3, sh + 0.1]),
                                     0.12, self.mat(0.3)))
        elif kind == "lamp":
            pl = self.place(0.4, 0.4, against_wall=rng.uniform() < 0.6)
            if pl is None:
                return
            xy, _ = pl
            h = rng.uniform(1.2, 1.8)
            prims.append(Cylinder(xy, 0.0, 0.03, 0.15, self.mat(0.5)))
            prims.append(Cylinder(xy, 0.03, h, 0.015, self.mat(0.5)))
            if rng.uniform() < 0.5:
                prims.append(Sphere([xy[0], xy[1], h + 0.12], 0.15, self.mat()))
            else:
                prims.append(Cylinder(xy, h, h + 0.25, 0.18, self.mat()))
        elif kind == "bin":
            r = rng.uniform(0.1, 0.35)
            pl = self.place(2 * r, 2 * r, against_wall=rng.uniform() < 0.5)
            if pl is None:
                return
            xy, _ = pl
            prims.append(Cylinder(xy, 0.0, rng.uniform(0.3, 1.0), r, self.mat(), self.mat()))
        elif kind == "ball":
            r = rng.uniform(0.1, 0.35)
            pl = self.place(2 * r, 2 * r, against_wall=False)
            if pl is None:
                return
            xy, _ = pl
            prims.append(Sphere([xy[0], xy[1], r], r, self.mat()))
        elif kind == "box":
            hs = rng.uniform([0.1, 0.1, 0.1], [0.45, 0.45, 0.45])
            pl = self.place(2 * hs[0], 2 * hs[1], against_wall=rng.uniform() < 0.4)
            if pl is None:
                return
            xy, yaw = pl
            yaw = rng.uniform(-np.pi, np.pi) if rng.uniform() < 0.5 else yaw
            prims.append(Box([xy[0], xy[1], hs[2]], hs, yaw, self.mat()))
            if rng.uniform() < 0.5:  # stacked
                hs2 = hs * rng.uniform(0.4, 0.9, 3)
                prims.append(Box([xy[0], xy[1], 2 * hs[2] + hs2[2]], hs2, yaw + rng.uniform(-0.6, 0.6), self.mat()))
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
            self.groups.append([Box([x, y, zc], half, 0.0, self.mat(0.7))])


FURNITURE = ("table", "chair", "cabinet", "shelf", "sofa", "lamp", "bin", "ball", "box")


SCENE_DEFAULTS: dict[str, Any] = {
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
