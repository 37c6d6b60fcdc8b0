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


#: the oracle's version (``oracle.ORACLE_VERSION``, checked equal in tests/test_oracle.py)
ORACLE_VERSION = "1"


def _oracle(**options: Any):
    from depthsync_plugins.builtin.oracle import OracleDepthModel

    return OracleDepthModel(**options)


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
    from depthsync_plugins.builtin.versions import small_version

    return small_version(weights)


def _small_normals_version_for(weights: Any = None, **_: Any) -> str:
    from depthsync_plugins.builtin.versions import small_normals_version

    return small_normals_version(weights)


# ---------------------------------------------------------------------- library-backed adapters
# (issue 14). Versions are literals here so that building the registry imports no library; each
# module checks its own constant against them in the tests.
MARIGOLD_VERSION = CHRONODEPTH_VERSION = DEPTH_ANYTHING_VERSION = COTRACKER_VERSION = MARIGOLD_NORMALS_VERSION = "1.0"


def _lib(dist: str) -> str:
    from depthsync_plugins.builtin.locate import library_version

    return library_version(dist)


def _marigold(**options: Any):
    from depthsync_plugins.builtin.marigold import MarigoldDepthModel

    return MarigoldDepthModel.from_pretrained(**options)


def _depthcrafter_version_for(**options: Any) -> str:
    from depthsync_plugins.builtin.depthcrafter import version_for

    return version_for(**options)


def _marigold_version_for(**options: Any) -> str:
    from depthsync_plugins.builtin.marigold import depth_version_for

    return depth_version_for(**options)


def _chronodepth(**options: Any):
    from depthsync_plugins.builtin.chronodepth import ChronoDepthModel

    return ChronoDepthModel.from_pretrained(**options)


def _chronodepth_version_for(**options: Any) -> str:
    from depthsync_plugins.builtin.chronodepth import version_for

    return version_for(**options)


def _depth_anything(**options: Any):
    from depthsync_plugins.builtin.depth_anything import DepthAnythingModel

    return DepthAnythingModel.from_pretrained(**options)


#: a regression base model: the command line refuses in-loop guidance presets before loading it
_depth_anything.kind = "regression"  # type: ignore[attr-defined]


def _depth_anything_version_for(**options: Any) -> str:
    from depthsync_plugins.builtin.depth_anything import version_for

    return version_for(**options)


def _cotracker3(**options: Any):
    from depthsync_plugins.builtin.cotracker import CoTracker3

    return CoTracker3(**options)


def _cotracker3_version_for(**options: Any) -> str:
    from depthsync_plugins.builtin.cotracker import version_for

    return version_for(**options)


def _marigold_normals(**options: Any):
    from depthsync_plugins.builtin.marigold import MarigoldNormals

    return MarigoldNormals.from_pretrained(**options)


def _marigold_normals_version_for(**options: Any) -> str:
    from depthsync_plugins.builtin.marigold import normals_version_for

    return normals_version_for(**options)


@hookimpl
def depthsync_register_models() -> list[Registration]:
    from depthsync_plugins.builtin.versions import DEPTHCRAFTER_VERSION, SMALL_VERSION, TOY_SVD_VERSION

    return [
        Registration(
            "depthsync-small",
            SMALL_VERSION,
            _small,
            version_for=_small_version_for,
            description="the project's own small video depth diffusion model (pixel-unshuffle disparity latents, "
            "RGB-conditioned EDM denoiser with temporal layers, 5 Euler steps), trained with `depthsync train`, "
            "weights shipped in the package",
        ),
        Registration(
            "toy-svd",
            TOY_SVD_VERSION,
            _toy_svd,
            "SVD-family video depth model (diffusers UNet + temporal VAE, DepthCrafter conditioning) at toy size, "
            "seeded random weights: for tests",
        ),
        Registration(
            "oracle",
            ORACLE_VERSION,
            _oracle,
            "an instrument for testing the method, not a depth estimator: reads the input's ground truth "
            "(--model-option source=PATH, the input's path); exact posterior-mean denoiser of the window's affine "
            "map of a belief (the ground truth with seeded errors, one `error` dial); docs/oracle.md",
        ),
        Registration(
            "depthcrafter",
            DEPTHCRAFTER_VERSION,
            _depthcrafter,
            "DepthCrafter (tencent/DepthCrafter UNet + SVD-xt VAE and image encoder) "
            "from local folders or the hub cache",
            version_for=_depthcrafter_version_for,
        ),
        Registration(
            "marigold",
            MARIGOLD_VERSION,
            _marigold,
            version_for=_marigold_version_for,
            description=f"Marigold depth (prs-eth/marigold-depth-v1-1; MarigoldDepthPipeline's UNet2DConditionModel + "
            f"AutoencoderKL, DDIM as VE sigmas), frames denoised together per window, guidance in the loop; "
            f"library: {_lib('diffusers')}",
        ),
        Registration(
            "chronodepth",
            CHRONODEPTH_VERSION,
            _chronodepth,
            version_for=_chronodepth_version_for,
            description=f"ChronoDepth (jhshao/ChronoDepth-v1 UNet + SVD-xt), DepthCrafter's SVD-family machinery with "
            f"ChronoDepth's conditioning; suggested --window 10 --overlap 5; library: {_lib('diffusers')}",
        ),
        Registration(
            "depth-anything-v2",
            DEPTH_ANYTHING_VERSION,
            _depth_anything,
            version_for=_depth_anything_version_for,
            description=f"Depth Anything V2 (depth-anything/Depth-Anything-V2-Small-hf; "
            f"DepthAnythingForDepthEstimation), "
            f"per-frame regression without a diffusion schedule: baseline and post-* presets only; "
            f"library: {_lib('transformers')}",
        ),
    ]


@hookimpl
def depthsync_register_trackers() -> list[Registration]:
    from depthsync_tasks.tracking.versions import DIS_VERSION, LK_VERSION

    return [
        Registration("lk", LK_VERSION, _lk,
                     "OpenCV pyramidal Lucas-Kanade on good features, forward-backward check, re-seeding"),
        Registration("dis", DIS_VERSION, _dis,
                     "OpenCV DIS dense optical flow chained along a grid, forward-backward check"),
        Registration(
            "cotracker3",
            COTRACKER_VERSION,
            _cotracker3,
            version_for=_cotracker3_version_for,
            description="CoTracker3 (the paper's tracker) via "
            "torch.hub.load(repo, 'cotracker3_offline', source='local') "
            f"from a local clone and checkpoint, grid queries, chunked; library: torch.hub, {_lib('torch')}",
        ),
    ]


@hookimpl
def depthsync_register_normal_estimators() -> list[Registration]:
    from depthsync_plugins.builtin.versions import NO_NORMALS_VERSION, small_normals_version

    return [
        Registration("none", NO_NORMALS_VERSION, _no_normals, "no normal estimator: disables the normal loss"),
        Registration(
            "depthsync-small-normals",
            small_normals_version(),
            _small_normals,
            version_for=_small_normals_version_for,
            description="the project's own small per-frame normal estimator (U-Net on RGB + pixel coordinates), "
            "trained with `depthsync train-normals` on synthetic scenes and real training depth, "
            "weights shipped in the package",
        ),
        Registration(
            "marigold-normals",
            MARIGOLD_NORMALS_VERSION,
            _marigold_normals,
            version_for=_marigold_normals_version_for,
            description="Marigold normals (prs-eth/marigold-normals-v1-1; MarigoldNormalsPipeline), "
            f"converted to camera axes x right, y down, z forward, facing the camera; library: {_lib('diffusers')}",
        ),
    ]


# ---------------------------------------------------------------------- camera estimators (issue 42)
def _input_cameras(**options: Any):
    from depthsync_plugins.builtin.cameras import InputCameras

    return InputCameras(**options)


def _file_cameras(**options: Any):
    from depthsync_plugins.builtin.cameras import FileCameras

    return FileCameras(**options)


def _file_cameras_version_for(**options: Any) -> str:
    from depthsync_plugins.builtin.cameras import file_version

    return file_version(**options)


def _colmap(**options: Any):
    from depthsync_plugins.builtin.colmap import ColmapCameras

    return ColmapCameras(**options)


def _track_cameras(**options: Any):
    from depthsync_plugins.builtin.cameras_tracks import TrackCameras

    return TrackCameras(**options)


@hookimpl
def depthsync_register_camera_estimators() -> list[Registration]:
    from depthsync_plugins.builtin.cameras import FILE_CAMERAS_VERSION, INPUT_CAMERAS_VERSION
    from depthsync_plugins.builtin.cameras_tracks import TRACK_CAMERAS_VERSION
    from depthsync_plugins.builtin.colmap import COLMAP_VERSION, pycolmap_version

    return [
        Registration("input", INPUT_CAMERAS_VERSION, _input_cameras,
                     "the input's own camera poses (a dataset's, the generic folder format's poses.txt)"),
        Registration("file", FILE_CAMERAS_VERSION, _file_cameras, version_for=_file_cameras_version_for,
                     description="cameras from a file: path= a COLMAP model folder (text or binary), a TUM "
                     "trajectory or a poses.txt"),
        Registration("colmap", COLMAP_VERSION, _colmap,
                     "structure from motion with pycolmap: SIFT, sequential matching, global (or incremental) "
                     f"mapper, one SIMPLE_RADIAL camera self-calibrated; library: pycolmap {pycolmap_version()}"),
        Registration("tracks", TRACK_CAMERAS_VERSION, _track_cameras,
                     "the project's visual odometry on DIS tracks, chunk after chunk over the video (kept for "
                     "comparison with colmap)"),
    ]
