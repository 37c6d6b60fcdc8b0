"""A sample third-party depthsync plugin, installed by the test suite and found through its
entry point (group ``depthsync``). It registers:

* tracker ``sample-static``: a grid of points assumed not to move (a camera on a tripod);
* normal estimator ``sample-fronto``: every pixel faces the camera (normal (0, 0, -1)).
"""
from __future__ import annotations

import numpy as np
import torch
from depthsync_plugins import Registration, hookimpl

from depthsync_tasks.protocols import Tracks


class StaticGridTracker:
    name = "sample-static"
    version = "0.2.0"

    def __init__(self, spacing: int = 8) -> None:
        if int(spacing) < 1:
            raise ValueError(f"spacing must be a positive integer, got {spacing!r}")
        self.spacing = int(spacing)

    def track(self, rgb: torch.Tensor) -> Tracks:
        t, _, h, w = rgb.shape
        ys, xs = np.mgrid[self.spacing // 2 : h : self.spacing, self.spacing // 2 : w : self.spacing]
        pts = np.stack([xs.ravel(), ys.ravel()], axis=-1).astype(np.float32)
        points = np.repeat(pts[:, None, :], t, axis=1)
        return Tracks(points=points, visible=np.ones(points.shape[:2], dtype=bool))


class FrontoParallelNormals:
    name = "sample-fronto"
    version = "0.2.0"

    def estimate(self, rgb: torch.Tensor) -> torch.Tensor:
        t, _, h, w = rgb.shape
        n = torch.zeros(t, 3, h, w, dtype=torch.float32)
        n[:, 2] = -1.0
        return n


@hookimpl
def depthsync_register_trackers():
    return [Registration("sample-static", StaticGridTracker.version, StaticGridTracker, "sample: static grid")]


@hookimpl
def depthsync_register_normal_estimators():
    return [Registration("sample-fronto", FrontoParallelNormals.version, FrontoParallelNormals,
                         "sample: fronto-parallel")]
