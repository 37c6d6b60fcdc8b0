"""Typed protocols for the four kinds of pluggable components.

Conventions (shared by the whole package, see ``docs/architecture.md#conventions``):

* RGB ``[T,3,H,W]`` float32 in ``[0,1]``.
* depth and disparity ``[T,H,W]`` float32; every prediction states whether it is
  ``metric``, ``scale``-invariant or ``affine``-invariant, and whether it is depth or disparity.
* normals ``[T,3,H,W]`` unit vectors in camera axes: x right, y down, z forward.
* tracks ``[N,T,2]`` pixel (x, y) with ``visible [N,T]`` bool.
* latents ``[T,C,h,w]``.
* poses camera-to-world ``[T,4,4]``; intrinsics ``[3,3]``.

The protocols are ``runtime_checkable`` so the plugin manager can reject objects that do not
satisfy them at start-up, with a message naming the plugin.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # only in annotations, but for the schedule's own computation: importing the protocols
    import torch  # (the plugin registry does) needs no torch

OutputSpace = Literal["disparity", "depth"]
Invariance = Literal["affine", "scale", "metric"]


@dataclass(frozen=True)
class SigmaSchedule:
    """EDM / Karras noise schedule of a variance-exploding (``z = x0 + sigma * n``) model.

    ``sigmas(num_steps)`` returns ``num_steps + 1`` values, descending, the last one 0.
    """

    sigma_min: float = 0.002
    sigma_max: float = 700.0
    rho: float = 7.0

    def sigmas(self, num_steps: int) -> torch.Tensor:
        import torch

        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        ramp = torch.linspace(0, 1, num_steps, dtype=torch.float64)
        min_inv = self.sigma_min ** (1 / self.rho)
        max_inv = self.sigma_max ** (1 / self.rho)
        s = (max_inv + ramp * (min_inv - max_inv)) ** self.rho
        return torch.cat([s, torch.zeros(1, dtype=torch.float64)])


class _BaseDepthModelMeta(type(Protocol)):
    """``isinstance(obj, BaseDepthModel)`` holds for both kinds of base model: a diffusion model
    with the members below, or a :class:`RegressionDepthModel` (no schedule). The plugin manager
    checks models against ``BaseDepthModel``; the sampler tells the kinds apart with
    :func:`is_regression`."""

    def __instancecheck__(cls, obj: Any) -> bool:
        if super().__instancecheck__(obj):
            return True
        return cls is BaseDepthModel and is_regression(obj)


@runtime_checkable
class BaseDepthModel(Protocol, metaclass=_BaseDepthModelMeta):
    """A video depth diffusion model in variance-exploding form (SVD / DepthCrafter family).

    The other kind of base model, a per-frame regression network without a diffusion schedule,
    satisfies :class:`RegressionDepthModel` instead; ``isinstance(m, BaseDepthModel)`` is true for
    both kinds.

    The windowed sampler (``depthsync_tasks.method.sampler``) only ever talks to a base model through
    these members, so any model that implements them gets the baseline stitching and both
    guidance terms unchanged.

    Attributes:
        name, version: identify the model in cache keys and store attributes.
        output_space: ``"disparity"`` (DepthCrafter) or ``"depth"``; what ``decode`` returns.
        invariance: ``"affine"``, ``"scale"`` or ``"metric"``.
        latent_channels: ``C`` of the latents ``[T,C,h,w]``.
        latent_scale: ``H / h`` (and ``W / w``).
        resolution_multiple: processing height and width must be multiples of this.
        default_resolution: ``(H, W)`` the model was made for.
        schedule: the noise schedule used by the Euler sampler.
    """

    name: str
    version: str
    output_space: OutputSpace
    invariance: Invariance
    latent_channels: int
    latent_scale: int
    resolution_multiple: int
    default_resolution: tuple[int, int]
    schedule: SigmaSchedule

    def encode_condition(self, rgb: torch.Tensor) -> Any:
        """RGB ``[T,3,H,W]`` in ``[0,1]`` -> opaque conditioning for ``predict_clean``."""

    def predict_clean(self, z: torch.Tensor, sigma: float, cond: Any) -> torch.Tensor:
        """Noisy latents ``z [T,C,h,w]`` at noise level ``sigma`` -> predicted clean latents
        ``x0_hat [T,C,h,w]`` (the model's preconditioning, e.g. v-prediction, is applied inside)."""

    def encode(self, values: torch.Tensor) -> torch.Tensor:
        """Model-space values ``[T,H,W]`` (disparity or depth, normalised to ``[0,1]``) ->
        latents ``[T,C,h,w]``."""

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents ``[T,C,h,w]`` -> model-space values ``[T,H,W]`` (channel mean after decode).

        decode must be frame-wise (frame ``t`` of the output depends on latent ``t`` only) unless
        the model states ``decode_chunk_size``: then it decodes consecutive chunks of that many
        frames starting at frame 0 (a temporal decoder, DepthCrafter's). The stitch streams the
        video through decode in pieces cut on those chunks
        (``depthsync_tasks.method.stitching``), which gives the same values as one decode of the
        whole video only under this rule."""


@runtime_checkable
class RegressionDepthModel(Protocol):
    """A base model without a diffusion schedule (e.g. Depth Anything V2): one forward pass per frame.

    The smallest contract that runs through the same flows: the windowed sampler calls
    ``predict(rgb)`` once per window and uses the values themselves as the window's "latents"
    ``[T,1,H,W]`` (an exact, identity latent space), so DepthCrafter's stitching (linear blending
    of the overlap), the post-processing presets (``post-scale``, ``post-geometry``, ``post-both``)
    and the evaluation run unchanged. In-loop guidance (``scale``, ``geometry``, ``paper``,
    ``lite``) needs a denoising loop and is refused for these models.

    Attributes:
        name, version, output_space, invariance, resolution_multiple, default_resolution: as for
            :class:`BaseDepthModel`.
        schedule: always ``None`` (this is what marks the kind).
        latent_channels, latent_scale: ``1`` and ``1``, the shape of the values-as-latents ``[T,1,H,W]``.

    A plugin's factory may carry ``factory.kind = "regression"`` so that the command line refuses
    in-loop guidance presets before loading weights; the sampler refuses them in any case.
    """

    name: str
    version: str
    output_space: OutputSpace
    invariance: Invariance
    resolution_multiple: int
    default_resolution: tuple[int, int]
    schedule: None
    latent_channels: int
    latent_scale: int

    def predict(self, rgb: torch.Tensor) -> torch.Tensor:
        """RGB ``[T,3,H,W]`` in ``[0,1]`` -> values ``[T,H,W]`` (``output_space``) at the input's size."""


def is_regression(model: Any) -> bool:
    """Whether ``model`` is a :class:`RegressionDepthModel` (no diffusion schedule)."""
    return getattr(model, "schedule", 0) is None and isinstance(model, RegressionDepthModel)


@dataclass
class Tracks:
    """Point tracks through a window.

    points: ``[N,T,2]`` float32 pixel coordinates (x, y) at processing resolution.
    visible: ``[N,T]`` bool.
    """

    points: np.ndarray
    visible: np.ndarray

    def __post_init__(self) -> None:
        if self.points.ndim != 3 or self.points.shape[-1] != 2:
            raise ValueError(f"tracks.points must be [N,T,2], got shape {tuple(self.points.shape)}")
        if self.visible.shape != self.points.shape[:2]:
            raise ValueError(
                f"tracks.visible must be [N,T] = {tuple(self.points.shape[:2])}, got {tuple(self.visible.shape)}"
            )


@runtime_checkable
class PointTracker(Protocol):
    """Tracks points through a window of frames.

    ``track(rgb)``: RGB ``[T,3,H,W]`` float in ``[0,1]`` -> :class:`Tracks` with points ``[N,T,2]``
    and ``visible [N,T]``.
    """

    name: str
    version: str

    def track(self, rgb: torch.Tensor) -> Tracks: ...


@runtime_checkable
class NormalEstimator(Protocol):
    """Estimates surface normals.

    ``estimate(rgb)``: RGB ``[T,3,H,W]`` in ``[0,1]`` -> unit normals ``[T,3,H,W]`` in camera axes
    (x right, y down, z forward), or ``None`` when the estimator disables the normal loss.
    """

    name: str
    version: str

    def estimate(self, rgb: torch.Tensor) -> torch.Tensor | None: ...


@dataclass
class Cameras:
    """Per-frame cameras of a video, what a :class:`CameraEstimator` returns.

    poses: ``[T,4,4]`` float64 camera-to-world (camera axes x right, y down, z forward); the rows of
        frames that are not registered are anything finite or NaN: they are not read.
    intrinsics: ``[3,3]`` float64 pinhole matrix at the frames' (processing) resolution, the one camera
        of the video (the input's when it was given one and the estimator kept it).
    registered: ``[T]`` bool, the frames the estimator could place; only their poses are used.
    info: JSON-able facts of the estimation (e.g. ``{"why": ...}`` when few frames were registered,
        a reprojection error, the model's folder).
    """

    poses: np.ndarray
    intrinsics: np.ndarray
    registered: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class CameraEstimator(Protocol):
    """Estimates the cameras of a whole video.

    ``estimate(frames, intrinsics=None, workdir=None)``: the decoded frames ``[T,H,W,3]`` uint8 at the
    processing resolution, the input's intrinsics ``[3,3]`` at that resolution when it has them (else
    None: the estimator calibrates), and ``workdir``, a folder that outlives the run for the
    estimator's own files (a feature database, a reconstruction), the same folder for the same inputs
    and options -> :class:`Cameras`. Frames it cannot place are ``registered = False``; failing to
    place enough of them is a result (say why in ``info["why"]``), not an exception.
    """

    name: str
    version: str

    def estimate(self, frames: np.ndarray, intrinsics: np.ndarray | None = None,
                 workdir: str | None = None) -> Cameras: ...


@dataclass
class ComponentInfo:
    """What the plugin manager knows of one registered component."""

    kind: Literal["model", "tracker", "normals", "cameras"]
    name: str
    version: str
    package: str
    factory: Any = field(repr=False, default=None)
    description: str = ""
