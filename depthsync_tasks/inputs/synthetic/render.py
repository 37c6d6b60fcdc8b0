"""``render_scene``: a seeded room rendered along its camera path, and exact correspondences
(``true_correspondences``) by re-casting rays against the analytic scene.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from depthsync_tasks.inputs.synthetic.builder import SCENE_DEFAULTS, FURNITURE, SceneBuilder, camera_path, smooth_signal
from depthsync_tasks.inputs.synthetic.primitives import Box, Light, Primitive, Room, Sphere, World
from depthsync_tasks.inputs.synthetic.scene import SyntheticScene
from depthsync_tasks.inputs.synthetic.textures import TEXTURE_KINDS, random_material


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
    unknown = set(kw) - set(SCENE_DEFAULTS)
    if unknown:
        raise TypeError(f"render_scene() got unknown options {sorted(unknown)}; allowed: {sorted(SCENE_DEFAULTS)}")
    opt = {**SCENE_DEFAULTS, **kw}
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
    poses = camera_path(rng, T, float(opt["fps"]), region_lo, region_hi, float(opt["motion_scale"]),
                        float(opt["jitter"]))
    fov = math.radians(opt["fov_deg"] if opt["fov_deg"] is not None else rng.uniform(55, 80))
    f = (W / 2) / math.tan(fov / 2)
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=np.float64)

    # 2. materials and furniture
    floor_kinds = [k for k in kinds if k in ("wood", "tiles", "checker", "marble", "noise")] or list(kinds)
    wall_kinds = [k for k in kinds if k in ("plain", "noise", "stripes", "bricks", "tiles", "marble")] or list(kinds)
    room_mats = [random_material(rng, floor_kinds, 1.5), random_material(rng, wall_kinds, 2.0)]
    room_mats += [random_material(rng, wall_kinds, 2.0) for _ in range(4)] if rng.uniform() < 0.4 else \
        [random_material(rng, wall_kinds, 2.0)] * 4
    for m in room_mats[2:]:
        m.detail = max(m.detail, 0.15)
    room = Room(room_lo, room_hi, room_mats)
    builder = SceneBuilder(rng, kinds, room_lo, room_hi, poses[:: max(1, T // 200), :2, 3])
    n_obj = int(opt["num_objects"]) if opt["num_objects"] is not None else int(rng.integers(4, 10))
    for _ in range(n_obj):
        builder.furniture(str(rng.choice(FURNITURE)))
    builder.wall_decor()

    # 3. moving objects, in front of the mean view
    times = np.arange(T) / float(opt["fps"])
    moving: list[Primitive] = []
    fwd = poses[:, :3, 2].mean(0)
    fwd[2] = 0.0
    fwd /= max(np.linalg.norm(fwd), 1e-9)
    cam_mean = poses[:, :3, 3].mean(0)
    for k in range(moving_objects):
        r = rng.uniform(0.12, 0.3)
        for _ in range(30):
            anchor = cam_mean + fwd * rng.uniform(1.2, 2.5) + rng.uniform(-0.6, 0.6, 3) * [1, 1, 0]
            anchor[2] = rng.uniform(r + 0.05, 1.6)
            path = np.stack([anchor[a] + smooth_signal(rng, times, amp,
                                                       (0.6 * opt["object_speed"], 1.6 * opt["object_speed"]), n=2)
                             for a, amp in enumerate([rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.6),
                                                      rng.uniform(0.0, 0.2)])], -1)
            path = np.clip(path, room_lo + r + 0.02, room_hi - r - 0.02)
            if np.min(np.linalg.norm(path - poses[:, :3, 3], axis=1)) > r * 1.8 + 0.3:
                break
        if rng.uniform() < 0.5:
            moving.append(Sphere(path[0], r, random_material(rng, kinds, 0.4), centres=path))
        else:
            yaws = rng.uniform(-np.pi, np.pi) + rng.uniform(-1.0, 1.0) * opt["object_speed"] * times
            hs = rng.uniform(0.6, 1.0, 3) * r
            moving.append(Box(path[0], hs, yaws[0], random_material(rng, kinds, 0.4), centres=path, yaws=yaws))

    # 4. light
    lpos = np.array([rng.uniform(room_lo[0] + 0.5, room_hi[0] - 0.5), rng.uniform(room_lo[1] + 0.5, room_hi[1] - 0.5),
                     size[2] - rng.uniform(0.2, 0.6)])
    warm = rng.uniform(-1, 1)
    lcol = np.array([1.0 + 0.15 * warm, 1.0, 1.0 - 0.15 * warm])
    fill_dir = rng.normal(size=3)
    fill_dir[2] = abs(fill_dir[2]) + 0.5
    fill_dir /= np.linalg.norm(fill_dir)
    light = Light(position=lpos, colour=lcol, intensity=rng.uniform(1.0, 2.5), falloff=rng.uniform(2.0, 5.0),
                  fill_dir=fill_dir, fill=np.full(3, rng.uniform(0.05, 0.3)),
                  ambient=np.full(3, rng.uniform(0.08, 0.3)))

    prims: list[Primitive] = [room]
    groups = []
    for g in builder.groups:
        los, his = zip(*(p.aabb() for p in g))
        groups.append((np.min(los, 0) - 1e-3, np.max(his, 0) + 1e-3, g))
        prims.extend(g)
    prims.extend(moving)
    for i, p in enumerate(prims):
        p.pid = i
    world = World(room=room, groups=groups, moving=moving, prims=prims, light=light)
    moving_ids = np.array([p.pid for p in moving], np.int64)

    # 5. render frame by frame
    flicker = 1.0 + (float(opt["flicker"]) * rng.uniform(0.5, 1.0)
                     * np.sin(times * rng.uniform(3, 9) + rng.uniform(0, 6)))
    rgb, depth, normals, mmask = render_frames(world, [light], poses, K, H, W, opt, seed, flicker, moving_ids)
    nn = np.linalg.norm(normals, axis=1, keepdims=True)
    normals /= np.maximum(nn, 1e-12)
    settings = {"seed": seed, "num_frames": T, "height": H, "width": W, "moving_objects": moving_objects,
                **{k: (list(v) if isinstance(v, tuple) else v) for k, v in opt.items()}}
    return SyntheticScene(rgb=rgb, depth=depth, normals=normals, poses=poses, intrinsics=K, motion_mask=mmask,
                          fps=float(opt["fps"]), seed=seed, settings=settings, _world=world)



def render_frames(world, lights, poses, K, H, W, opt, seed, flicker, moving_ids):
    """Ray-cast and shade every frame: (rgb uint8 [T,H,W,3], depth [T,H,W], normals [T,3,H,W]
    (not yet renormalised), motion mask [T,H,W]). ``lights``: point lights summed (with their
    shadows); fill and ambient light are the first one's."""
    T = len(poses)
    prims = world.prims
    f = K[0, 0]
    ys, xs = np.mgrid[0:H, 0:W]
    dcam = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones((H, W))], -1).reshape(-1, 3)
    rgb = np.empty((T, H, W, 3), np.uint8)
    depth = np.empty((T, H, W), np.float32)
    normals = np.empty((T, 3, H, W), np.float32)
    mmask = np.zeros((T, H, W), bool)
    exposure = None
    noise_rng = np.random.default_rng([seed, 1])
    light = lights[0]  # fill and ambient come from the first light
    lposs = [li.position.astype(np.float32) for li in lights]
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
        diffuse = None
        for li, lpos in zip(lights, lposs):
            Lv = lpos[None] - p
            dist2 = np.einsum("ij,ij->i", Lv, Lv)
            lam = np.maximum(np.einsum("ij,ij->i", n_world, Lv) / np.sqrt(dist2), 0.0)
            if opt["shadows"]:
                lit = np.nonzero(lam > 0)[0]
                so = p[lit] + 2e-3 * n_world[lit]
                ts, _ = world.trace(tuple(np.ascontiguousarray(so[:, a]) for a in range(3)),
                                    tuple(np.ascontiguousarray(Lv[lit, a]) for a in range(3)), fr, include_room=False)
                lam[lit[ts < 1.0]] *= 0.15
            dl = (li.intensity * flicker[fr] * lam / (1.0 + dist2 / li.falloff**2))[:, None] * li.colour[None]
            diffuse = dl if diffuse is None else diffuse + dl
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
    return rgb, depth, normals, mmask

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
