"""The analytic box-room scene shared by the geometry, metrics and loss tests: a camera walking
inside a closed axis-aligned room (no occlusion from inside), exact ray casting, rendered z-depth
and normals, and point tracks of world points."""
import cv2
import numpy as np

from depthsync_tasks.protocols import Tracks

BOX = np.array([2.0, 1.5, 3.0])  # half extents of a closed room: no occlusion from inside


def _rot(rvec):
    """Rotation matrix [3,3] of a Rodrigues vector."""
    return cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]


def camera_path(T, seed=0, step=0.08, turn=0.03):
    """c2w [T,4,4]: a random walk of position and rotation inside the room."""
    rng = np.random.default_rng(seed)
    poses, c, r = [], np.zeros(3), np.zeros(3)
    for _ in range(T):
        P = np.eye(4)
        P[:3, :3], P[:3, 3] = _rot(r), c
        poses.append(P)
        c, r = c + rng.normal(0, step, 3), r + rng.normal(0, turn, 3)
    return np.stack(poses)


def cast(c2w, K, uv):
    """Ray-cast pixels uv [M,2] of camera c2w into the box room
    -> (z-depth [M], world points [M,3], camera-frame normals [M,3])."""
    rc = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T
    d, o = rc @ c2w[:3, :3].T, c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(np.abs(d) > 1e-12, (np.sign(d) * BOX - o) / d, np.inf)
    a = t.argmin(-1)
    tt = t[np.arange(len(a)), a]
    normal_w = -np.sign(d[np.arange(len(a)), a])[:, None] * np.eye(3)[a]
    return tt, o + tt[:, None] * d, normal_w @ c2w[:3, :3]


def render_box(c2w, K, H, W):
    """Exact z-depth [T,H,W] and camera-frame normals [T,3,H,W] of the box room."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    uv = np.stack([u, v], -1).reshape(-1, 2)
    depth, normals = [], []
    for P in c2w:
        z, _, n = cast(P, K, uv)
        depth.append(z.reshape(H, W))
        normals.append(n.T.reshape(3, H, W))
    return np.stack(depth), np.stack(normals)


def tracks_from_world(c2w, K, Xw, H, W):
    """Tracks of world points Xw [N,3] in cameras c2w [T,4,4]: visible where in front and inside the image."""
    pts, vis = [], []
    for P in c2w:
        Xc = (Xw - P[:3, 3]) @ P[:3, :3]
        p = Xc @ K.T
        p = p[:, :2] / p[:, 2:]
        pts.append(p)
        vis.append((Xc[:, 2] > 0) & (p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1))
    return Tracks(np.stack(pts, 1).astype(np.float32), np.stack(vis, 1))


def box_tracks(c2w, K, H, W, n=300, seed=1):
    """Tracks of the room points seen at n random pixels of frame 0."""
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)], -1)
    Xw = cast(c2w[0], K, uv)[1]
    return tracks_from_world(c2w, K, Xw, H, W)


def scene_tracks(scene, n, seed=0):
    """Tracks of the points seen at n random pixels (2 px off the border) of frame 0 of a
    ``synthetic.render_scene`` scene."""
    H, W = scene.depth.shape[1:]
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(2, W - 3, n), rng.uniform(2, H - 3, n)], -1)
    _, Xw, _ = scene.cast(0, uv)
    return tracks_from_world(scene.poses, scene.intrinsics, Xw, H, W)


def turning_camera(turn_deg_per_frame, step, H, W, n=16, seed=3):
    """Cameras that turn about their y axis by ``turn_deg_per_frame`` and move ``step`` along x each frame,
    and exact tracks of points 2-3 units in front of them: translation parallax / rotation is about
    ``step / 2.5 / radians(turn_deg_per_frame)``."""
    import torch

    from depthsync_tasks.geometry import default_intrinsics

    K = np.asarray(default_intrinsics(H, W), dtype=np.float64)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    for t in range(n):
        a = np.radians(turn_deg_per_frame * (t - n / 2))
        c2w[t, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        c2w[t, 0, 3] = step * t
    rng = np.random.default_rng(seed)
    z = rng.uniform(2.0, 3.0, 3000)
    ang = rng.uniform(-0.8, 0.8, 3000)
    Xw = np.stack([z * np.sin(ang), rng.uniform(-0.6, 0.6, 3000) * z, z * np.cos(ang)], -1)
    tr = tracks_from_world(c2w, K, Xw, H, W)
    # the true disparity at every pixel, from the nearest visible point
    xy = np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).reshape(-1, 1, 2)
    disp = []
    for t in range(n):
        v = tr.visible[:, t]
        inv = 1 / ((Xw[v] - c2w[t, :3, 3]) @ c2w[t, :3, :3])[:, 2]
        disp.append(inv[np.argmin(((xy - tr.points[v, t][None]) ** 2).sum(-1), 1)].reshape(H, W))
    return K, c2w, tr, torch.from_numpy(np.stack(disp))
