"""Camera paths as files other tools read: a JSON of every frame's pose and the intrinsics, a TUM trajectory
(``evo``, the TUM tools) and a COLMAP text model (Nerfstudio, COLMAP's GUI, Blender's importers).

Poses come in as camera-to-world 4x4 matrices in OpenCV camera axes (x right, y down, z forward), the
axes of every depth this package writes. COLMAP stores world-to-camera rotations as unit quaternions
``(qw, qx, qy, qz)`` and translations; TUM stores camera-to-world ``tx ty tz qx qy qz qw``.

Pixel conventions: the intrinsics here put pixel centres at integer coordinates (OpenCV); COLMAP puts
the first pixel's centre at (0.5, 0.5), so its principal point is ``(cx + 0.5, cy + 0.5)``. The COLMAP
model names the RGB frames it comes with (``colmap/images/{frame:06d}.png``, at the export's size).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """The unit quaternion ``(w, x, y, z)``, ``w >= 0``, of rotation matrices ``R`` [..., 3, 3]
    (Shepperd's method: the largest of the four squared components is taken first, so no branch
    divides by a small number)."""
    R = np.asarray(R, np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((len(m), 4))
    for i, r in enumerate(m):
        tr = np.trace(r)
        diag = np.array([tr, r[0, 0], r[1, 1], r[2, 2]])
        k = int(np.argmax(diag))
        if k == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr, 0.0))
            q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif k == 1:
            s = 2.0 * np.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 0.0))
            q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif k == 2:
            s = 2.0 * np.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 0.0))
            q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 0.0))
            q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = -q if q[0] < 0 else q
    return out.reshape(*R.shape[:-2], 4)


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of quaternions ``(w, x, y, z)`` [..., 4] (normalised first)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


#: rotations whose ``max |R R^T - I|`` is at most this are taken as rotations written with a few digits
#: (7-Scenes' pose files are 1.2-2.7e-4 off) and re-orthonormalised; beyond it a pose is not a rotation
ROTATION_TOLERANCE = 1e-2


def nearest_rotations(poses: np.ndarray, tolerance: float = ROTATION_TOLERANCE) -> tuple[np.ndarray, float]:
    """``poses`` (float64 [T,4,4] camera-to-world) with each rotation block replaced by the nearest
    rotation (the polar factor ``U V^T`` of its SVD) and the largest ``|R R^T - I|`` before; a
    ValueError naming the first frame whose block is no rotation (deviation over ``tolerance``, or a
    reflection). Rotations within 1e-9 are left as they are."""
    P = np.array(poses, np.float64)
    R = P[:, :3, :3]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) if len(P) else np.zeros(0)
    bad = np.flatnonzero((err > tolerance) | (np.linalg.det(R) <= 0))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"camera poses: frame {k} is not a rotation (|R R^T - I| = {err[k]:.2g}, "
                         f"det {np.linalg.det(R[k]):.3g})")
    fix = np.flatnonzero(err > 1e-9)
    if fix.size:
        U, _, Vt = np.linalg.svd(R[fix])
        P[fix, :3, :3] = U @ Vt
    return P, float(err.max()) if err.size else 0.0


def check_poses(poses: np.ndarray) -> np.ndarray:
    """``poses`` as float64 [T,4,4] rigid camera-to-world transforms, rotations that are close
    re-orthonormalised (:func:`nearest_rotations`), or a ValueError saying what is wrong."""
    P = np.asarray(poses, np.float64)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"camera poses must be [T,4,4] camera-to-world matrices, got shape {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError(f"camera poses: {int((~np.isfinite(P)).any(axis=(1, 2)).sum())} of {len(P)} are not finite")
    return nearest_rotations(P)[0]


def write_cameras(folder: str | Path, poses: np.ndarray, K: np.ndarray, hw: tuple[int, int], fps: float,
                  meta: dict[str, Any], times: np.ndarray | None = None, rgb: Any = None) -> None:
    """Into ``folder`` (existing): ``cameras.json``, ``trajectory_tum.txt`` and ``colmap/{cameras,images,
    points3D}.txt`` for camera-to-world ``poses`` [T,4,4], pixel intrinsics ``K`` at size ``hw`` (H, W);
    each frame's time is ``times`` (seconds: the input's own, so that ``evo`` pairs the TUM file with the
    input's ground truth), else index / ``fps``. ``rgb``: the frames (chunks ``(start, uint8 [t,H,W,3])``
    in order, or an array ``[T,H,W,3]``) written as ``colmap/images/{frame:06d}.png``, the images the
    model names."""
    P = check_poses(poses)
    K = np.asarray(K, np.float64)
    H, W = int(hw[0]), int(hw[1])
    folder = Path(folder)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    times = np.arange(len(P)) / float(fps or 30.0) if times is None else np.asarray(times, np.float64)
    if times.shape != (len(P),):
        raise ValueError(f"camera times must be [T] = [{len(P)}] seconds, got shape {times.shape}")
    doc = {**meta, "axes": "OpenCV camera axes: x right, y down, z forward; poses are camera-to-world",
           "width": W, "height": H, "fps": fps, "intrinsics": K.tolist(),
           "frames": [{"frame": i, "time": float(t), "camera_to_world": p.tolist()}
                      for i, (t, p) in enumerate(zip(times, P))]}
    (folder / "cameras.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")
    q_c2w = quaternion_from_rotation(P[:, :3, :3])
    with open(folder / "trajectory_tum.txt", "w") as f:
        f.write(f"# depthsync camera path ({meta.get('poses', 'poses')}); "
                "timestamp tx ty tz qx qy qz qw, camera-to-world\n")
        for t, p, q in zip(times, P, q_c2w):
            f.write(f"{t:.6f} {p[0, 3]:.9g} {p[1, 3]:.9g} {p[2, 3]:.9g} {q[1]:.9g} {q[2]:.9g} {q[3]:.9g} {q[0]:.9g}\n")
    colmap = folder / "colmap"
    colmap.mkdir(exist_ok=True)
    (colmap / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "# COLMAP's pixel convention: the first pixel's centre at (0.5, 0.5) (OpenCV's cx, cy + 0.5)\n"
        f"1 PINHOLE {W} {H} {fx:.9g} {fy:.9g} {cx + 0.5:.9g} {cy + 0.5:.9g}\n")
    if rgb is not None:
        write_images(colmap / "images", rgb, len(P), (H, W))
    w2c = np.linalg.inv(P)
    q_w2c = quaternion_from_rotation(w2c[:, :3, :3])
    with open(colmap / "images.txt", "w") as f:
        f.write("# Image list with two lines of data per image:\n"
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
                "# world-to-camera; NAME is the frame index: the RGB frame images/{frame:06d}.png (the png16 "
                "export's depth files have the same names)\n")
        for i, (q, m) in enumerate(zip(q_w2c, w2c)):
            f.write(f"{i + 1} {q[0]:.9g} {q[1]:.9g} {q[2]:.9g} {q[3]:.9g} {m[0, 3]:.9g} {m[1, 3]:.9g} {m[2, 3]:.9g} 1 "
                    f"{i:06d}.png\n\n")
    (colmap / "points3D.txt").write_text("# 3D point list: none (depthsync writes depth, not a sparse model)\n")


def write_images(folder: Path, rgb: Any, T: int, hw: tuple[int, int]) -> None:
    """``folder/{frame:06d}.png`` (8-bit RGB, lossless) for the ``T`` frames of ``rgb`` (chunks
    ``(start, [t,H,W,3])`` or an array), each of size ``hw``."""
    import cv2

    folder.mkdir(exist_ok=True)
    chunks = ((0, rgb),) if isinstance(rgb, np.ndarray) else rgb
    n = 0
    for a, frames in chunks:
        for i, f in enumerate(np.asarray(frames, np.uint8)):
            if f.shape != (*hw, 3):
                raise ValueError(f"frame {a + i}: RGB of shape {f.shape}, expected {(*hw, 3)}")
            if not cv2.imwrite(str(folder / f"{a + i:06d}.png"), np.ascontiguousarray(f[..., ::-1])):
                raise OSError(f"{folder / f'{a + i:06d}.png'}: OpenCV could not write the PNG")
            n = a + i + 1
    if n != T:
        raise ValueError(f"{n} RGB frames for {T} poses")
