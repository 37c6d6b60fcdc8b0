"""Geometry: the camera maths every other part builds on.

* ``camera``    intrinsics, back-projection, projection, bilinear sampling, depth warping, normals
                from depth (differentiable, torch)
* ``poses``     rigid poses: inversion, relative poses, chaining, PnP-RANSAC on tracks and depth
* ``alignment`` least-squares and symmetric scale/shift fits, Umeyama similarity, depth <-> disparity
* ``triangulation`` tracks triangulated with known cameras, per-frame anchoring to them
* ``odometry``  camera poses from point tracks alone (essential matrix, PnP, bundle adjustment)

Conventions (``docs/architecture.md#conventions``): camera axes x right, y down, z forward; pixel centres at integer
coordinates (OpenCV); intrinsics ``[3,3]``; poses camera-to-world ``[T,4,4]``; ``T_i_to_j`` maps points
in camera ``i`` to camera ``j``. The names of ``camera`` and ``poses`` are re-exported here.
"""
from depthsync_tasks.geometry.camera import (
    as_intrinsics,
    inside_image,
    default_intrinsics,
    depth_to_points,
    normals_from_depth,
    pixels_to_points,
    project_points,
    sample_bilinear,
    scale_intrinsics,
    transform_points,
    warp_depth,
)
from depthsync_tasks.geometry.poses import (
    chain_relative_poses,
    compose_pair_poses,
    invert_pose,
    relative_pose,
    relative_poses_from_c2w,
    relative_poses_pnp,
)

__all__ = [
    "default_intrinsics", "scale_intrinsics", "depth_to_points", "pixels_to_points", "transform_points",
    "project_points", "sample_bilinear", "warp_depth", "normals_from_depth", "invert_pose", "relative_pose",
    "chain_relative_poses", "relative_poses_from_c2w", "compose_pair_poses", "relative_poses_pnp",
    "as_intrinsics", "inside_image",
]
