"""``render_walkthrough``: a long camera walk through a row of connected, furnished rooms.

Where ``render_scene`` films one room from a small region in its middle, a walkthrough moves the
camera from room to room through doorways, so the depth range and the content change over the
video: rooms of different length, width and ceiling height, each with its own floor, walls,
ceiling, furniture and ceiling light, joined by doorways in thin partition walls. This is the
long-video regime of the benchmark (``--dataset synthetic-walk=SEED:FRAMES``): a model that is
good per window still disagrees with itself across windows as the scene changes.

Layout (world axes as in ``render_scene``: z up, floor at z = 0): room ``i`` spans
``x`` in ``[X_i, X_{i+1}]``, its own ``y`` range and ``z`` in ``[0, h_i]``; every room is closed by
thin slabs (walls, floor, ceiling) of its own materials; consecutive rooms share a partition at
``x = X_{i+1}`` with a doorway (0.9-1.3 m wide, at most 2.1 m high) where their ``y`` ranges
overlap. The camera path is a polyline through random waypoints in each room and straight through
each doorway, smoothed, and walked at constant speed over ``num_frames`` frames; the view follows
the walking direction and looks around (less so near doorways); hand-held tremor as in
``render_scene``. Each room's ceiling light shades with shadows (light from other rooms reaches
through the doorways only). Everything is decided by ``seed``.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from depthsync_tasks.inputs.synthetic.builder import FURNITURE, SceneBuilder, rotation_c2w, smooth_signal
from depthsync_tasks.inputs.synthetic.primitives import Box, Light, Room, World
from depthsync_tasks.inputs.synthetic.render import render_frames
from depthsync_tasks.inputs.synthetic.scene import SyntheticScene
from depthsync_tasks.inputs.synthetic.textures import TEXTURE_KINDS, random_material

_WALK_DEFAULTS: dict[str, Any] = {
    "fps": 15.0,
    "fov_deg": None,  # horizontal field of view; None -> random in [55, 75]
    "objects_per_room": None,  # furniture groups per room; None -> random in [3, 8)
    "textures": TEXTURE_KINDS,
    "shadows": True,
    "jitter": 1.0,  # hand-held tremor amplitude (x 3 mm / 0.17 deg)
    "look_around": 0.7,  # amplitude (rad) of the view's turning away from the walking direction
    "noise": 0.0,
    "blur": 0.0,
}

_WALL = 0.06  # slab thickness (m)
_NEED = 0.8  # y overlap of neighbouring rooms beyond the doorway's width


def _gauss_smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 (``sigma`` in samples), edges padded with their values."""
    if sigma <= 0:
        return x
    r = int(math.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)], 0)
    out = np.stack([np.convolve(pad[:, j], k, mode="valid") for j in range(x.shape[1])], -1)
    return out


def _resample(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points at equal arc length along the polyline ``points [M,D]``."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, points = s[keep], points[keep]
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, points[:, j]) for j in range(points.shape[1])], -1)


def _layout(rng, rooms):
    """Room boxes and doorways: list of dicts (lo, hi) and list of (x, y_centre, width, height)."""
    lengths = rng.uniform(3.0, 7.5, rooms)
    widths = rng.uniform(2.8, 7.0, rooms)
    heights = rng.uniform(2.3, 3.3, rooms)
    door_w = rng.uniform(0.9, 1.3, max(rooms - 1, 0))
    wmax = float(widths.max())
    xs = np.concatenate([[0.0], np.cumsum(lengths)])
    y0 = np.zeros(rooms)
    y0[0] = rng.uniform(-wmax / 2, wmax / 2 - widths[0])
    for i in range(1, rooms):
        need = door_w[i - 1] + _NEED
        a = max(-wmax / 2, y0[i - 1] + need - widths[i])
        b = min(wmax / 2 - widths[i], y0[i - 1] + widths[i - 1] - need)
        y0[i] = rng.uniform(a, b) if b > a else a
    boxes = [(np.array([xs[i], y0[i], 0.0]), np.array([xs[i + 1], y0[i] + widths[i], heights[i]]))
             for i in range(rooms)]
    doors = []
    for i in range(rooms - 1):
        lo = max(boxes[i][0][1], boxes[i + 1][0][1]) + door_w[i] / 2 + 0.35
        hi = min(boxes[i][1][1], boxes[i + 1][1][1]) - door_w[i] / 2 - 0.35
        yc = rng.uniform(lo, hi) if hi > lo else 0.5 * (lo + hi)
        dh = min(2.1, min(heights[i], heights[i + 1]) - 0.1)
        doors.append((float(xs[i + 1]), float(yc), float(door_w[i]), float(dh)))
    return boxes, doors


def _room_slabs(lo, hi, doors_here, mats):
    """Thin boxes closing room ``[lo, hi]``: floor, ceiling, four walls with doorway gaps.
    ``doors_here``: (x of the wall, y centre, width, height) of doorways in this room's x walls."""
    floor_m, ceil_m, wall_ms = mats
    w = _WALL
    cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    hx, hy, hz = 0.5 * (hi[0] - lo[0]), 0.5 * (hi[1] - lo[1]), hi[2]
    out = [Box([cx, cy, -0.5 * w + 0.01], [hx, hy, 0.5 * w], 0.0, floor_m),
           Box([cx, cy, hz + 0.5 * w], [hx + w, hy + w, 0.5 * w], 0.0, ceil_m),
           Box([cx, lo[1] - 0.5 * w, 0.5 * hz], [hx + w, 0.5 * w, 0.5 * hz], 0.0, wall_ms[0]),
           Box([cx, hi[1] + 0.5 * w, 0.5 * hz], [hx + w, 0.5 * w, 0.5 * hz], 0.0, wall_ms[1])]
    for side, x in ((0, lo[0]), (1, hi[0])):
        xc = x - 0.5 * w if side == 0 else x + 0.5 * w
        m = wall_ms[2 + side]
        door = next((d for d in doors_here if abs(d[0] - x) < 1e-9), None)
        if door is None:
            out.append(Box([xc, cy, 0.5 * hz], [0.5 * w, hy, 0.5 * hz], 0.0, m))
            continue
        _, yc, dw, dh = door
        ya, yb = yc - dw / 2, yc + dw / 2
        if ya > lo[1]:
            out.append(Box([xc, 0.5 * (lo[1] + ya), 0.5 * hz], [0.5 * w, 0.5 * (ya - lo[1]), 0.5 * hz], 0.0, m))
        if yb < hi[1]:
            out.append(Box([xc, 0.5 * (yb + hi[1]), 0.5 * hz], [0.5 * w, 0.5 * (hi[1] - yb), 0.5 * hz], 0.0, m))
        out.append(Box([xc, yc, 0.5 * (dh + hz)], [0.5 * w, 0.5 * dw, 0.5 * (hz - dh)], 0.0, m))
    return out


def _camera_walk(rng, T, fps, boxes, doors, jitter, look_around):
    """Camera-to-world poses [T,4,4] of a walk through the rooms, and each frame's room index."""
    pts = []
    for i, (lo, hi) in enumerate(boxes):
        mx = min(0.9, 0.3 * (hi[0] - lo[0]))
        my = min(0.9, 0.3 * (hi[1] - lo[1]))
        n_way = int(rng.integers(1, 3)) + (1 if i in (0, len(boxes) - 1) else 0)
        for _ in range(n_way):
            pts.append([rng.uniform(lo[0] + mx, hi[0] - mx), rng.uniform(lo[1] + my, hi[1] - my)])
        if i < len(doors):
            x, yc, _, _ = doors[i]
            pts += [[x - 0.8, yc], [x, yc], [x + 0.8, yc]]
    pts = np.asarray(pts, np.float64)
    step = 0.01  # metres between the dense path's samples
    dense = _resample(pts, max(200, int(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() / step)))
    dense = _gauss_smooth(dense, 0.15 / step)  # sigma 0.15 m of path: corners rounded, doorways straight
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    q = np.linspace(0.0, arc[-1], T)  # constant walking speed
    xy = np.stack([np.interp(q, arc, dense[:, j]) for j in range(2)], -1)
    t = np.arange(T) / fps
    z = rng.uniform(1.2, 1.6) + smooth_signal(rng, t, 0.12, (0.1, 0.4))
    pos = np.concatenate([xy, z[:, None]], -1)
    for a in range(3):
        pos[:, a] += smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    # heading: the walking direction, smoothed over about 0.6 m of path
    tang = _gauss_smooth(np.gradient(dense, axis=0), 0.6 / step)
    tang = np.stack([np.interp(q, arc, tang[:, j]) for j in range(2)], -1)
    heading = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
    door_xy = np.array([[d[0], d[1]] for d in doors]) if doors else np.zeros((0, 2))
    near = np.min(np.linalg.norm(xy[:, None] - door_xy[None], axis=-1), axis=1) if len(door_xy) else np.full(T, 9.0)
    weight = np.clip((near - 0.3) / 1.2, 0.2, 1.0)
    yaw = heading + weight * smooth_signal(rng, t, look_around, (0.08, 0.3))
    pitch = rng.uniform(-0.25, -0.05) + smooth_signal(rng, t, 0.15, (0.08, 0.3))
    roll = smooth_signal(rng, t, rng.uniform(0.0, 0.05), (0.1, 0.6))
    yaw = yaw + smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    pitch = pitch + smooth_signal(rng, t, 0.003 * jitter, (8.0, 20.0), n=2)
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, :3, :3] = rotation_c2w(yaw, pitch, roll)
    poses[:, :3, 3] = pos
    room_of = np.searchsorted(np.array([b[1][0] for b in boxes[:-1]]), pos[:, 0])
    return poses, room_of


def _inside_ok(pos, boxes, doors, clearance=0.15):
    """Every camera position inside a room (``clearance`` from its slabs) or in a doorway."""
    ok = np.zeros(len(pos), bool)
    for lo, hi in boxes:
        ok |= np.all((pos > lo + clearance) & (pos < hi - clearance), axis=1)
    for x, yc, dw, dh in doors:
        ok |= (np.abs(pos[:, 0] - x) < 0.5) & (np.abs(pos[:, 1] - yc) < dw / 2 - 0.1) & (pos[:, 2] < dh - 0.1)
    return ok


def render_walkthrough(
    seed: int,
    num_frames: int = 600,
    height: int = 96,
    width: int = 128,
    rooms: int = 4,
    **kw: Any,
) -> SyntheticScene:
    """Render a walk through ``rooms`` connected, furnished rooms (see the module docstring).

    Args:
        seed: decides everything (layout, materials, furniture, lights, camera path).
        num_frames, height, width: ``T``, ``H``, ``W``.
        rooms: number of rooms in a row (>= 1), each passed through in turn.
        **kw: ``fps`` (15), ``fov_deg`` (random 55-75), ``objects_per_room`` (random 3-7),
            ``textures``, ``shadows`` (True), ``jitter`` (1), ``look_around`` (0.7 rad),
            ``noise`` (0), ``blur`` (0).

    Returns:
        :class:`SyntheticScene` with the same arrays and units as ``render_scene``'s (no moving
        objects: ``motion_mask`` is all False); ``settings["generator"] == "walkthrough"``.
    """
    unknown = set(kw) - set(_WALK_DEFAULTS)
    if unknown:
        raise TypeError(f"render_walkthrough() got unknown options {sorted(unknown)}; "
                        f"allowed: {sorted(_WALK_DEFAULTS)}")
    opt = {**_WALK_DEFAULTS, **kw}
    if num_frames < 2:
        raise ValueError(f"num_frames must be >= 2, got {num_frames}")
    if height < 8 or width < 8:
        raise ValueError(f"height and width must be >= 8, got {height}x{width}")
    if int(rooms) < 1:
        raise ValueError(f"rooms must be >= 1, got {rooms}")
    kinds = tuple(opt["textures"])
    bad = [k for k in kinds if k not in TEXTURE_KINDS]
    if not kinds or bad:
        raise ValueError(f"textures must be a non-empty subset of {TEXTURE_KINDS}, got {kinds}")
    if opt["fps"] <= 0:
        raise ValueError(f"fps must be > 0, got {opt['fps']}")

    # a stream of its own: walkthrough seed s shares nothing with render_scene(s)
    rng = np.random.default_rng([int(seed), 0x57A1C])
    T, H, W, R = int(num_frames), int(height), int(width), int(rooms)
    boxes, doors = _layout(rng, R)
    for _ in range(20):
        poses, room_of = _camera_walk(rng, T, float(opt["fps"]), boxes, doors, float(opt["jitter"]),
                                      float(opt["look_around"]))
        if _inside_ok(poses[:, :3, 3], boxes, doors).all():
            break
    else:  # pragma: no cover - the smoothed path stays inside by construction; this guards it
        raise RuntimeError(f"render_walkthrough(seed={seed}): no camera path inside the rooms")
    fov = math.radians(opt["fov_deg"] if opt["fov_deg"] is not None else rng.uniform(55, 75))
    f = (W / 2) / math.tan(fov / 2)
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=np.float64)

    floor_kinds = [k for k in kinds if k in ("wood", "tiles", "checker", "marble", "noise")] or list(kinds)
    wall_kinds = [k for k in kinds if k in ("plain", "noise", "stripes", "bricks", "tiles", "marble")] or list(kinds)
    lo_all = np.min([b[0] for b in boxes], 0) - 1.0
    hi_all = np.max([b[1] for b in boxes], 0) + 1.0
    envelope = Room(lo_all, hi_all, [random_material(rng, wall_kinds, 2.0)] * 6)
    groups, lights = [], []
    cam_xy = poses[:: max(1, T // 400), :2, 3]
    for i, (lo, hi) in enumerate(boxes):
        floor_m = random_material(rng, floor_kinds, 1.5)
        ceil_m = random_material(rng, ["plain", "noise"] if "plain" in kinds else wall_kinds, 2.0)
        wall_ms = [random_material(rng, wall_kinds, 2.0) for _ in range(4)] if rng.uniform() < 0.4 else \
            [random_material(rng, wall_kinds, 2.0)] * 4
        for m in wall_ms:
            m.detail = max(m.detail, 0.15)
        here = [d for d in doors if abs(d[0] - lo[0]) < 1e-9 or abs(d[0] - hi[0]) < 1e-9]
        for slab in _room_slabs(lo, hi, here, (floor_m, ceil_m, wall_ms)):
            a, b = slab.aabb()
            groups.append((a - 1e-3, b + 1e-3, [slab]))
        builder = SceneBuilder(rng, kinds, np.array([lo[0], lo[1], 0.01]), np.array(hi), cam_xy)
        n_obj = int(opt["objects_per_room"]) if opt["objects_per_room"] is not None else int(rng.integers(3, 8))
        for _ in range(n_obj):
            builder.furniture(str(rng.choice(FURNITURE)))
        builder.wall_decor()
        for g in builder.groups:
            los, his = zip(*(p.aabb() for p in g))
            a, b = np.min(los, 0) - 1e-3, np.max(his, 0) + 1e-3
            blocks = any(a[0] < x + 0.5 and b[0] > x - 0.5 and a[1] < yc + dw / 2 + 0.3 and b[1] > yc - dw / 2 - 0.3
                         for x, yc, dw, _ in here)
            if not blocks:  # nothing in or against a doorway
                groups.append((a, b, g))
        warm = rng.uniform(-1, 1)
        lights.append(Light(
            position=np.array([rng.uniform(lo[0] + 0.5, hi[0] - 0.5), rng.uniform(lo[1] + 0.5, hi[1] - 0.5),
                               hi[2] - rng.uniform(0.2, 0.5)]),
            colour=np.array([1.0 + 0.15 * warm, 1.0, 1.0 - 0.15 * warm]), intensity=rng.uniform(1.2, 2.5),
            falloff=rng.uniform(2.5, 5.0), fill_dir=np.zeros(3), fill=np.zeros(3), ambient=np.zeros(3)))
    fill_dir = rng.normal(size=3)
    fill_dir[2] = abs(fill_dir[2]) + 0.5
    fill_dir /= np.linalg.norm(fill_dir)
    lights[0].fill_dir = fill_dir
    lights[0].fill = np.full(3, rng.uniform(0.05, 0.2))
    lights[0].ambient = np.full(3, rng.uniform(0.1, 0.25))

    prims = [envelope] + [p for _, _, g in groups for p in g]
    for i, p in enumerate(prims):
        p.pid = i
    world = World(room=envelope, groups=groups, moving=[], prims=prims, light=lights[0])
    opt_r = {**opt, "flicker": 0.0}
    rgb, depth, normals, mmask = render_frames(world, lights, poses, K, H, W, opt_r, int(seed), np.ones(T),
                                                np.zeros(0, np.int64))
    nn = np.linalg.norm(normals, axis=1, keepdims=True)
    normals /= np.maximum(nn, 1e-12)
    settings = {"generator": "walkthrough", "seed": seed, "num_frames": T, "height": H, "width": W, "rooms": R,
                "room_of_frame_changes": [int(k) for k in np.nonzero(np.diff(room_of))[0] + 1],
                **{k: (list(v) if isinstance(v, tuple) else v) for k, v in opt.items()}}
    return SyntheticScene(rgb=rgb, depth=depth, normals=normals, poses=poses, intrinsics=K, motion_mask=mmask,
                          fps=float(opt["fps"]), seed=seed, settings=settings, _world=world)
