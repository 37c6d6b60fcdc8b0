"""Exact point tracks of a synthetic scene: grid points projected through its true depth and cameras,
occlusion-tested, optionally with Gaussian pixel noise. What an odometry or anchoring check feeds in
place of a tracker, to separate the tracker's error from the geometry's."""
from __future__ import annotations

import numpy as np


def exact_tracks(scene, start: int, length: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Tracks of frames ``start .. start+length`` of ``scene`` (``depth [T,H,W]``, camera-to-world
    ``poses [T,4,4]``, ``intrinsics [3,3]``, as ``render_walkthrough`` gives them).

    Points are seeded on an 8-pixel grid every 10 frames (lifted with that frame's
    true depth) and projected into every frame of the window; a point is visible where it lands inside
    the image, in front of the camera, within 3 % of the depth seen there. ``noise`` pixels of Gaussian
    noise (generator seeded with ``seed``) are added to every position. Returns ``points [N,L,2]``
    (x, y; 0 where not inside) and ``visible [N,L]``."""
    H, W = scene.depth.shape[1:]
    K = scene.intrinsics
    lifted = []
    for f in range(0, length, 10):
        g = np.stack(np.meshgrid(np.arange(4, W, 8), np.arange(4, H, 8)), -1).reshape(-1, 2).astype(float)
        z = scene.depth[start + f][g[:, 1].astype(int), g[:, 0].astype(int)]
        Xc = np.c_[g, np.ones(len(g))] @ np.linalg.inv(K).T * z[:, None]
        P = scene.poses[start + f]
        lifted.append(Xc @ P[:3, :3].T + P[:3, 3])
    Xw = np.concatenate(lifted)
    pts, vis = [], []
    for t in range(length):
        P = scene.poses[start + t]
        Xc = (Xw - P[:3, 3]) @ P[:3, :3]
        p = Xc @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            p = p[:, :2] / p[:, 2:]
        inside = (Xc[:, 2] > 0) & (p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1)
        px = np.clip(np.round(np.nan_to_num(p)).astype(int), 0, [W - 1, H - 1])
        seen = scene.depth[start + t][px[:, 1], px[:, 0]]
        vis.append(inside & (np.abs(Xc[:, 2] - seen) < 0.03 * seen))
        pts.append(np.where(inside[:, None], p, 0.0))
    points = np.stack(pts, 1)
    if noise > 0:
        points = points + np.random.default_rng(seed).normal(0.0, noise, points.shape)
    return points, np.stack(vis, 1)
