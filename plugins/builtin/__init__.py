"""The built-in components, registered as an ordinary plugin before any third-party one.

Factories import their modules lazily so that ``depthsync plugins`` stays fast and a missing
optional library only matters when its component is used.
"""
from __future__ import annotations

from typing import Any

from depthsync_plugins.hookspecs import Registration, hookimpl

#: the embedded default base model of `depthsync run` and `depthsync demo`
DEFAULT_MODEL = "depthsync-small"


def _toy_svd(**options: Any):
    from depthsync_plugins.builtin.svd import ToySVDDepthModel

    return ToySVDDepthModel(**options)


def _small(**options: Any):
    from depthsync_plugins.builtin.small import SmallDepthModel

    return SmallDepthModel(**options)


def _depthcrafter(**options: Any):
    from depthsync_plugins.builtin.depthcrafter import DepthCrafterModel

    return DepthCrafterModel.from_pretrained(**options)


def _lk(**options: Any):
    from depthsync_tasks.tracking import LucasKanadeTracker

    return LucasKanadeTracker(**options)


def _dis(**options: Any):
    from depthsync_tasks.tracking import DISFlowTracker

    return DISFlowTracker(**options)


def _no_normals(**options: Any):
    from depthsync_plugins.builtin.normals import NoNormals

    return NoNormals(**options)


def _small_normals(**options: Any):
    from depthsync_plugins.builtin.normals import SmallNormals

    return SmallNormals(**options)


def _small_version_for(weights: Any = None, **_: Any) -> str:
    from depthsync_plugins.builtin.small import small_version

    return small_version(weights)


def _small_normals_version_for(weights: Any = None, **_: Any) -> str:
    from depthsync_plugins.builtin.normals import small_normals_version

    return small_normals_version(weights)


@hookimpl
def depthsync_register_models() -> list[Registration]:
    from depthsync_plugins.builtin.small import SMALL_VERSION
    from depthsync_plugins.builtin.versions import DEPTHCRAFTER_VERSION, TOY_SVD_VERSION

    return [
        Registration(
            "depthsync-small",
            SMALL_VERSION,
            _small,
            version_for=_small_version_for,
            description="the project's own small video depth diffusion model (pixel-unshuffle disparity latents, RGB-conditioned "
            "EDM denoiser with temporal layers, 5 Euler steps), trained with `depthsync train`, weights shipped in the package",
        ),
        Registration(
            "toy-svd",
            TOY_SVD_VERSION,
            _toy_svd,
            "SVD-family video depth model (diffusers UNet + temporal VAE, DepthCrafter conditioning) at toy size, seeded random weights: for tests",
        ),
        Registration(
            "depthcrafter",
            DEPTHCRAFTER_VERSION,
            _depthcrafter,
            "DepthCrafter (tencent/DepthCrafter UNet + SVD-xt VAE and image encoder) from local folders or the hub cache",
        ),
    ]


@hookimpl
def depthsync_register_trackers() -> list[Registration]:
    from depthsync_tasks.tracking import DIS_VERSION, LK_VERSION

    return [
        Registration("lk", LK_VERSION, _lk, "OpenCV pyramidal Lucas-Kanade on good features, forward-backward check, re-seeding"),
        Registration("dis", DIS_VERSION, _dis, "OpenCV DIS dense optical flow chained along a grid, forward-backward check"),
    ]


@hookimpl
def depthsync_register_normal_estimators() -> list[Registration]:
    from depthsync_plugins.builtin.normals import NO_NORMALS_VERSION, small_normals_version

    return [
        Registration("none", NO_NORMALS_VERSION, _no_normals, "no normal estimator: disables the normal loss"),
        Registration(
            "depthsync-small-normals",
            small_normals_version(),
            _small_normals,
            version_for=_small_normals_version_for,
            description="the project's own small per-frame normal estimator (U-Net on RGB + pixel coordinates), trained with "
            "`depthsync train-normals` on synthetic scenes and real training depth, weights shipped in the package",
        ),
    ]
