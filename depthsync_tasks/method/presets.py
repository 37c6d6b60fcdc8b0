"""The named presets: each is the ``paper`` configuration with some keys changed, with a
one-line description and the run settings (tracker, track resolution) it brings along.

Every preset other than ``paper`` is measured against ``paper`` by the benchmark; the choices
below are recorded, with their figures, in docs/measurements.md.
"""
from __future__ import annotations

import copy
from typing import Any

from depthsync_tasks.method.config import Config

__all__ = ["ESTIMATED_CAMERA_GATES", "PRESET_DESCRIPTIONS", "PRESET_RUN_SETTINGS", "get_preset", "preset_run_settings",
           "presets", "with_camera_gates"]

PRESET_DESCRIPTIONS: dict[str, str] = {
    "baseline": "DepthCrafter's procedure: overlap initialised from the previous window, linear blending, no guidance",
    "scale": "scale guidance only (last 2 steps)",
    "geometry": "geometry guidance only (last 2 steps)",
    "paper": "DepthSync as in the paper: geometry then scale guidance in the last 2 of 5 steps",
    "lite": "the paper's Ours-S: scale guidance at the second-to-last step only, no geometry guidance",
    "fast": "paper with a cheaper geometry guidance: 20 iterations at half resolution and 4x the lr (0.04 / 0.08), "
            "then 5 at full resolution and the paper's lr",
    "post-scale": "baseline, then per-window least-squares scale alignment to the previous window after denoising",
    "post-geometry": "baseline, then geometry optimisation of each window's final depth after denoising",
    "post-both": "baseline, then post scale alignment and post geometry optimisation",
    "known-cameras": "baseline, then each frame anchored to tracks triangulated with the input's camera poses "
                     "and the anchored depth optimised by the geometry losses under those poses (half resolution, "
                     "4x the last-step lr) "
                     "(needs poses, or --cameras: colmap on a video without them; not the paper's method); a window "
                     "whose camera mostly turns, or whose estimated cameras are poor, is left as predicted",
    "tracked-cameras": "known-cameras without poses: the cameras by visual odometry on DIS tracks at 4x the "
                       "processing resolution, chained window to window inside the anchoring (not the paper's "
                       "method; experimental; the same odometry as an estimator: --cameras tracks)",
}

#: run settings a preset brings with it (its tracker, the resolution the tracker sees), used where the
#: command line names none: a preset is a method configuration, and these are not part of one
PRESET_RUN_SETTINGS: dict[str, dict[str, Any]] = {
    # DIS at 4x the processing resolution on a grid 4 processing pixels wide
    # (docs/measurements.md, "Tracking at the input's resolution")
    "tracked-cameras": {"tracker": {"name": "dis", "options": {"grid_spacing": 16, "border": 16}},
                        "track_resolution": "x4"},
}

#: what a configuration that anchors to cameras gets when its cameras are estimated (``--cameras`` other than
#: ``input``), for each key it leaves at 0 (off): a window with too few registered frames, whose tracks the
#: cameras do not explain, whose relative motion disagrees with PnP on the predicted depth for its size (read
#: over frames 10 to 80 apart, pooled), or whose triangulated points stand to the prediction in ratios that
#: spread over its frames (the translation's size), is left as predicted (docs/measurements.md, "Estimated
#: cameras"; 0.7 and 2.2 set on the validation walk 9,100,004 and TUM's 300 frames, "The translation's size and
#: the pooled motion reading")
ESTIMATED_CAMERA_GATES: dict[str, float] = {"post.anchor_min_registered": 0.5, "post.anchor_max_reprojection": 1.0,
                                            "post.anchor_max_motion_error": 0.7, "post.anchor_motion_pool": 80,
                                            "post.anchor_max_size_spread": 2.2}


def with_camera_gates(cfg: Config) -> Config:
    """``cfg`` with :data:`ESTIMATED_CAMERA_GATES` for the gates it leaves off."""
    post = cfg.post
    return cfg.override({k: v for k, v in ESTIMATED_CAMERA_GATES.items() if getattr(post, k.split(".", 1)[1]) == 0})


_NO_GUIDANCE = {"scale.enabled": False, "geometry.enabled": False}
#: the anchored depth is in the poses' units (metres), not the model's range the paper's lr was set
#: for: post geometry at half resolution and 4x the last-step lr (``benchmarks/studies/anchor_tune/``, ``--geometry``)
_ANCHORED = {**_NO_GUIDANCE, "post.anchor": True, "post.geometry": True, "geometry.poses": "input",
             "geometry.resolution_factor": 2, "geometry.lr": {"-2": 0.02, "-1": 0.08}}

#: preset name -> the keys it changes from ``paper``
_CHANGES: dict[str, dict[str, Any]] = {
    "baseline": _NO_GUIDANCE,
    "scale": {"geometry.enabled": False},
    "geometry": {"scale.enabled": False},
    "paper": {},
    "lite": {"geometry.enabled": False, "scale.steps": [-2]},
    # coarse-to-fine: 5 full-resolution iterations at the paper's lr close the coarse grid's MFC gap
    # (docs/measurements.md, "Fast geometry guidance, third generation")
    "fast": {"geometry.resolution_factor": 2, "geometry.iters": 20, "geometry.lr": {"-2": 0.04, "-1": 0.08},
             "geometry.refine_iters": 5, "geometry.refine_lr_factor": 0.25},
    "post-scale": {**_NO_GUIDANCE, "post.scale": True},
    "post-geometry": {**_NO_GUIDANCE, "post.geometry": True},
    "post-both": {**_NO_GUIDANCE, "post.scale": True, "post.geometry": True},
    "known-cameras": {**_ANCHORED, "post.anchor_min_parallax_ratio": 0.15},
    # the cameras from the window's tracks (docs/measurements.md, "Cameras from the tracks")
    "tracked-cameras": {**_ANCHORED, "post.anchor_cameras": "tracks", "post.anchor_min_parallax_ratio": 0.3,
                        "post.anchor_edge_frames": 24},
}


def preset_run_settings(name: str) -> dict[str, Any]:
    """The run settings preset ``name`` brings (``tracker``: name and options, ``track_resolution``), or {}."""
    return copy.deepcopy(PRESET_RUN_SETTINGS.get(name, {}))


def presets() -> dict[str, Config]:
    """All named presets (fresh copies)."""
    return {name: Config(preset=name).override(copy.deepcopy(changes)) for name, changes in _CHANGES.items()}


def get_preset(name: str) -> Config:
    """The preset ``name``; ``KeyError`` naming the presets there are."""
    all_presets = presets()
    if name not in all_presets:
        raise KeyError(f"unknown preset {name!r}; expected one of {', '.join(all_presets)}")
    return all_presets[name]
