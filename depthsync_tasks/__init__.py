"""depthsync's computation: pure functions and small classes on tensors and arrays.

This package never imports prefect, zarr or pluggy (a test checks it). Sub-packages, by
responsibility, with imports in one direction only (``tests/test_layout.py`` checks them):

=============  ===================================================================  ======================
package        what it is for                                                       may import
=============  ===================================================================  ======================
``protocols``  typed protocols of base models, trackers and normal estimators       (nothing)
``geometry``   camera maths: projection, warping, normals from depth, poses, PnP,    protocols
               scale/shift alignment, depth <-> disparity
``method``     DepthSync itself: configuration and presets, windows, the guided      protocols, geometry
               sampler, scale and geometry guidance, the geometry losses
``evaluation`` metrics: AbsRel, delta1, MFC, ATE, RPE with their alignments         protocols, geometry
``outputs``    pictures and files from depth: colour maps, videos                   protocols, geometry
``inputs``     reading videos and RGB-D sequences; synthetic scenes                  protocols, geometry,
                                                                                    outputs
``tracking``   OpenCV point trackers (Lucas-Kanade, DIS flow)                       protocols
``models``     the project's small depth and normal networks                        protocols
``training``   their trainers and training data (tools; the pipeline never          everything above
               imports them)
=============  ===================================================================  ======================

The most used names are importable from here as well (``from depthsync_tasks import open_input``);
they load on first use, so ``import depthsync_tasks`` stays cheap.
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: public name -> the module that defines it (loaded on first access, PEP 562)
_LAZY = {
    "BaseDepthModel": "protocols", "NormalEstimator": "protocols", "PointTracker": "protocols",
    "SigmaSchedule": "protocols", "Tracks": "protocols",
    "Config": "method.config", "get_preset": "method.presets", "presets": "method.presets",
    "plan_windows": "method.windows", "denoise_window": "method.sampler", "stitch_windows": "method.stitching",
    "WindowResult": "method.windows", "WindowInputs": "method.windows", "optimize_depth": "method.losses",
    "run_windows": "method.video",
    "depth_from_disparity": "geometry.alignment", "disparity_from_depth": "geometry.alignment",
    "default_intrinsics": "geometry.camera",
    "evaluate_depth": "evaluation.metrics", "mfc": "evaluation.metrics", "ate": "evaluation.poses",
    "rpe": "evaluation.poses",
    "open_input": "inputs.readers", "InputError": "inputs.base", "VideoInput": "inputs.base",
    "render_scene": "inputs.synthetic", "SyntheticScene": "inputs.synthetic",
    "colorize": "outputs.visualize", "write_video": "outputs.visualize",
}

__all__ = ["__version__", *sorted(_LAZY)]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'depthsync_tasks' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"depthsync_tasks.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
