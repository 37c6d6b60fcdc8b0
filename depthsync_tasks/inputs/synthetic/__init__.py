"""Procedural, textured indoor scenes with exact ground truth.

``render_scene(seed, ...)`` builds a room (floor, four walls, ceiling) furnished with tables, chairs,
cabinets, shelves, sofas, lamps, bins, pictures and small clutter made of analytic primitives
(axis-aligned and yaw-rotated boxes, vertical capped cylinders, spheres), optionally with moving
objects, and renders it along a smooth hand-held-like camera path by vectorised ray casting.
Everything is decided by ``seed``: the same seed gives the same bytes.

Ground truth, per frame (conventions of ``docs/architecture.md#conventions``):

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

Modules: ``textures`` (materials), ``primitives`` (shapes and ray casting), ``builder`` (a furnished
room and a camera path from a seed), ``scene`` (:class:`SyntheticScene`), ``render``
(:func:`render_scene`, :func:`true_correspondences`), ``walkthrough`` (:func:`render_walkthrough`: a
long camera walk through several connected rooms, the benchmark's long-video regime).
"""
from depthsync_tasks.inputs.synthetic.render import render_scene, true_correspondences
from depthsync_tasks.inputs.synthetic.scene import SyntheticScene
from depthsync_tasks.inputs.synthetic.textures import TEXTURE_KINDS
from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough

__all__ = ["SyntheticScene", "render_scene", "render_walkthrough", "true_correspondences", "TEXTURE_KINDS"]
