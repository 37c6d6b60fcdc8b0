"""A sample third-party depthsync plugin offering camera estimators, installed by the test suite and
found through its entry point (group ``depthsync``):

* ``sample-slide``: a camera sliding along its x axis at ``speed`` units a frame without turning, every
  ``every``-th frame registered; it counts its calls in ``workdir/calls`` (how the tests see a reuse);
* ``sample-fail``: always raises (how a broken estimator reaches the user).
"""
from __future__ import annotations

import os

import numpy as np
from depthsync_plugins import Registration, hookimpl

from depthsync_tasks.protocols import Cameras


def _count(workdir: str | None) -> None:
    if workdir is None:
        return
    path = os.path.join(workdir, "calls")
    n = int(open(path).read()) if os.path.exists(path) else 0
    with open(path, "w") as f:
        f.write(str(n + 1))


class SlidingCamera:
    name = "sample-slide"
    version = "0.1.0"

    def __init__(self, speed: float = 0.05, every: int = 1) -> None:
        if not float(speed) > 0:
            raise ValueError(f"speed must be positive, got {speed!r}")
        if int(every) < 1:
            raise ValueError(f"every must be a positive integer, got {every!r}")
        self.speed, self.every = float(speed), int(every)

    def estimate(self, frames, intrinsics=None, workdir=None):
        _count(workdir)
        t, h, w = frames.shape[:3]
        poses = np.tile(np.eye(4), (t, 1, 1))
        poses[:, 0, 3] = self.speed * np.arange(t)
        registered = np.arange(t) % self.every == 0
        if intrinsics is None:
            f = 0.8 * w
            intrinsics = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        return Cameras(poses, np.asarray(intrinsics, np.float64), registered, {"speed": self.speed})


class FailingCameras:
    name = "sample-fail"
    version = "0.1.0"

    def estimate(self, frames, intrinsics=None, workdir=None):
        raise RuntimeError("the sample estimator always fails")


@hookimpl
def depthsync_register_camera_estimators():
    return [
        Registration("sample-slide", SlidingCamera.version, SlidingCamera, "sample: a camera sliding sideways"),
        Registration("sample-fail", FailingCameras.version, FailingCameras, "sample: always fails"),
    ]
