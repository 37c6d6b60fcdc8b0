"""The camera path an export writes (the ply export's fused cloud and the cameras export): the
input's ground-truth poses when the depth is metric and the input has them, else a PnP chain on
the exported depth, so that the path's scale is the depth's.

Left whole: the PnP chain tracks LK points over the whole video at the processing resolution
(``LucasKanadeTracker.track`` carries its live points from frame to frame and cannot resume, so
windows tracked apart would give other poses).
"""
from __future__ import annotations

import numpy as np

from depthsync_flows.export_values import ExportVideo
from depthsync_flows.tasks.store import stitch_decoded_path
from depthsync_storage import VideoGroup, layout


def pnp_poses(v: VideoGroup, stitch_path: str, depth_p: np.ndarray) -> np.ndarray:
    """Camera-to-world poses from the exported depth (processing resolution) and LK tracks on the
    stored frames: PnP-RANSAC per adjacent pair, chained (as the evaluation does)."""
    import torch

    from depthsync_tasks.geometry import chain_relative_poses, relative_poses_pnp
    from depthsync_tasks.tracking import LucasKanadeTracker

    T = depth_p.shape[0]
    frames = v.read(stitch_decoded_path(v, stitch_path, layout.FRAMES), slice(0, T))
    rgb = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
    tracks = LucasKanadeTracker().track(rgb)
    rel, ok = relative_poses_pnp(depth_p, tracks, v.read(stitch_decoded_path(v, stitch_path, layout.INTRINSICS)),
                                 2.0, 100, 8)
    rel = np.asarray(rel)
    rel[~np.asarray(ok, bool)] = np.eye(4)
    return np.asarray(chain_relative_poses(rel))


def camera_path(video: ExportVideo, metric: bool) -> tuple[np.ndarray, str]:
    """The camera path of an export (camera-to-world ``[T,4,4]``) and where it comes from (see the
    module)."""
    v, stitch_path, T = video.v, video.stitch_path, video.T
    gt_poses = stitch_decoded_path(v, stitch_path, layout.GT_POSES)
    have_gt = v.node(gt_poses) is not None
    if have_gt and metric:  # rotations a little off orthonormal made rotations (export.check_gt_poses said so)
        from depthsync_tasks.outputs.cameras import check_poses

        return check_poses(v.read(gt_poses, slice(0, T))), "ground-truth poses"
    # poses at the depth's own scale: PnP on the processing-resolution depth (whole: see the module docstring)
    import cv2

    h, w = v.shape(stitch_decoded_path(v, stitch_path, layout.FRAMES))[1:3]
    depth_p = np.empty((T, h, w), np.float32)
    for a, d, _, _ in video.chunks():
        depth_p[a:a + len(d)] = [cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in d]
    poses = pnp_poses(v, stitch_path, depth_p)
    return poses, ("PnP-RANSAC chain on LK tracks and the exported depth"
                   + (" (ground-truth poses are metric; this depth is relative)" if have_gt else ""))
