"""The method's configuration: every key with its default, its declared range or choices, and
whether old cache keys leave it out.

A configuration is a tree of dataclasses. Each leaf is declared once, by :func:`setting`: its
default, the :class:`~depthsync_tasks.method.config_values.Range` or choices it accepts, and, for a
field added after stores existed, the value under which a section's hash leaves it out. The tables
:data:`RANGES`, :data:`CHOICES` and :data:`ADDED_AT_DEFAULT` are read off those declarations.

``Config.override({"scale.max_iters": 200})`` changes values by dotted key (converted and checked by
``method.config_values``), ``Config.to_dict()`` is what is stored beside the results, and
``Config.section_hash(...)`` gives the hash of the part of the configuration that one task reads
(so a change to guidance settings does not recompute decoded frames or tracks).

The defaults are the DepthSync paper's (main text and supplement, its table of parameters; README
"The method and its presets"). Elsewhere: the named presets in ``method.presets``, the keys that
contradict each other in ``method.conflicts``, the hashing in ``method.hashing``.
"""
from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any

from depthsync_tasks.method.config_values import STEP_INDEX, Range, check_value, coerce
from depthsync_tasks.method.hashing import jsonable, stable_hash

__all__ = [
    "ADDED_AT_DEFAULT",
    "CHOICES",
    "PAPER_LATENT_ELEMENTS",
    "RANGES",
    "Config",
    "GeometryGuidanceConfig",
    "PostConfig",
    "SamplerConfig",
    "ScaleGuidanceConfig",
    "StitchConfig",
    "WindowConfig",
    "leaf_keys",
    "learning_rate",
    "setting",
]

#: Number of latent elements in the paper's window: 90 frames x 4 channels x 56 x 80 (640x448 / 8).
PAPER_LATENT_ELEMENTS = 90 * 4 * 56 * 80

_INF = float("inf")
_NOT_OMITTED = object()


def setting(default: Any, within: Range | None = None, choices: tuple[str, ...] | None = None,
            hash_omits: Any = _NOT_OMITTED) -> Any:
    """A configuration field: its ``default``, the :class:`Range` its value (or each element or
    mapping value) must lie ``within``, or the ``choices`` of a text field; ``hash_omits``, for a
    field added after stores with cache keys existed: the value every configuration had before it
    (a section's hash leaves the field out while it holds that value, so those stores keep their
    keys, and any other value changes the hash)."""
    meta: dict[str, Any] = {"within": within, "choices": choices}
    if hash_omits is not _NOT_OMITTED:
        meta["hash_omits"] = hash_omits
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: copy.deepcopy(default), metadata=meta)
    return field(default=default, metadata=meta)


def _count(low: int, high: int = 1_000_000) -> Range:
    return Range(low, high)


@dataclass
class WindowConfig:
    """Sliding windows over the video (frames)."""

    size: int = setting(90, Range(2, 100_000))  # the paper: 90 frames indoors (ScanNet, GMU), 110 on KITTI/Bonn
    overlap: int = setting(25, Range(0, 99_999))  # DepthCrafter's default; the paper's ablations use 30


@dataclass
class SamplerConfig:
    """Euler sampler (EDM / Karras sigmas) as DepthCrafter runs it."""

    num_steps: int = setting(5, Range(1, 1000))
    seed: int = setting(0, Range(0, 2**63 - 1))
    #: how the initial noise is drawn: "window", one draw per window from ``seed + index`` (a frame two
    #: windows share starts from unrelated noise); "frame", each frame's noise from ``(seed, frame
    #: index)``, so a shared frame starts from the same noise in both windows, as DepthCrafter's
    #: pipeline does. "frame" is the default since the long synthetic benchmark (docs/measurements.md)
    noise: str = setting("frame", choices=("window", "frame"), hash_omits="window")


@dataclass
class ScaleGuidanceConfig:
    """Forward scale guidance across windows (supplement, "Hyperparameters")."""

    enabled: bool = setting(True)
    #: step indices (negative: from the end) at which scale guidance runs, with their base lr.
    steps: list[int] = setting([-2, -1], STEP_INDEX)
    lr: dict[str, float] = setting({"-2": 6e4, "-1": 1e6}, Range(0, 1e12, low_open=True))
    max_iters: int = setting(1000, _count(0, 10_000_000))
    decay: float = setting(0.98, Range(0, 1, low_open=True))
    decay_every: int = setting(100, _count(1, 10_000_000))
    early_stop: float = setting(5e-4, Range(0, _INF, high_open=True))
    #: what ends the iterations early: "absolute", the loss below ``early_stop`` (the paper's 5e-4, a
    #: figure in the SVD VAE's latent units); "relative", the loss below ``early_stop_ratio`` times the
    #: step's first loss (the same in every latent space: with a fixed target each iteration shrinks the
    #: loss by a fixed factor, so it is a number of iterations); "auto", "absolute" where the model's
    #: latent is the paper's (``guidance.paper_latent``), else "relative" (docs/oracle.md, "Early stop")
    early_stop_mode: str = setting("absolute", choices=("absolute", "relative", "auto"), hash_omits="absolute")
    #: the "relative" early stop: the loss's fraction of the step's first loss (1e-4: the residual at 1 %)
    early_stop_ratio: float = setting(1e-4, Range(0, 1), hash_omits=1e-4)
    #: "paper": use lr as written with the mean-over-elements MSE (the paper's normalisation);
    #: "contraction": rescale lr by n / PAPER_LATENT_ELEMENTS so that each iteration shrinks the
    #: residual by the same factor as in the paper's 90x4x56x80 window.
    lr_mode: str = setting("paper", choices=("paper", "contraction"))
    #: use the exact closed form of the iterations (see guidance.scale_guidance_closed_form).
    closed_form: bool = setting(True)
    #: how the scale and shift of a window's overlap to the previous window are fitted (also by
    #: the post-scale presets): "lstsq" (the paper's least squares) or "symmetric" (reduced major
    #: axis: no shrinkage when both windows are noisy, so no compounding over many windows).
    fit: str = setting("lstsq", choices=("lstsq", "symmetric"))


@dataclass
class GeometryGuidanceConfig:
    """Backward geometry guidance within a window (supplement, "Loss Terms")."""

    enabled: bool = setting(True)
    steps: list[int] = setting([-2, -1], STEP_INDEX)
    lr: dict[str, float] = setting({"-2": 0.01, "-1": 0.02}, Range(0, 1e6, low_open=True))
    iters: int = setting(80, _count(0))
    betas: tuple[float, float] = setting((0.9, 0.999), Range(0, 1, high_open=True))
    weight_decay: float = setting(1e-4, Range(0, 1e3))
    eta_min_factor: float = setting(0.01, Range(0, 1))
    w_reprojection: float = setting(35.0, Range(0, 1e9))
    w_tracking: float = setting(2.0, Range(0, 1e9))
    w_normal: float = setting(0.1, Range(0, 1e9))
    w_smoothness: float = setting(1.0, Range(0, 1e9))
    reprojection_max_gap: int = setting(3, Range(1, 1000))
    #: solvePnPRansac settings
    pnp_reprojection_error: float = setting(2.0, Range(0, 1e6, low_open=True))
    pnp_iterations: int = setting(200, _count(1))
    pnp_min_points: int = setting(12, _count(4))
    #: explicit conversion between model-space disparity and depth for the geometric losses:
    #: depth = 1 / max(disparity + disparity_shift, min_disparity * max(disparity)).
    disparity_shift: float = setting(0.0, Range(-1e6, 1e6))
    min_disparity: float = setting(0.01, Range(0, 1, low_open=True))
    #: optimise at ``1 / resolution_factor`` of the window's resolution (the ``fast`` preset: 2):
    #: depth, images, normals, intrinsics and tracks are area-downsampled, the losses and AdamW run
    #: there, and the per-pixel correction ``d_opt / d`` is upsampled bilinearly onto the
    #: full-resolution depth (``losses.optimize_depth``). 1: the paper (full resolution).
    resolution_factor: int = setting(1, Range(1, 64), hash_omits=1)
    #: coarse-to-fine (needs ``resolution_factor > 1``): after the coarse optimisation, this many AdamW
    #: iterations on the full-resolution depth, from the upsampled coarse result, at
    #: ``refine_lr_factor`` times the step's lr (same cosine schedule and floor); they correct what
    #: varies within one coarse pixel. 0: coarse only.
    refine_iters: int = setting(0, _count(0), hash_omits=0)
    refine_lr_factor: float = setting(0.25, Range(0, 1e6, low_open=True), hash_omits=0.25)
    #: where the geometry losses get their camera poses: "pnp", PnP-RANSAC on the tracks and the
    #: current depth (the paper); "input", the input's camera poses, only for the post geometry of
    #: anchored depth, which is in the poses' units (``method.conflicts``)
    poses: str = setting("pnp", choices=("pnp", "input"), hash_omits="pnp")


@dataclass
class PostConfig:
    """Regularisation applied after denoising (the paper's Table 3 comparison)."""

    scale: bool = setting(False)
    geometry: bool = setting(False)
    #: iterations of the post geometry optimisation (AdamW, the last step's lr)
    geometry_iters: int = setting(80, _count(0))
    #: known cameras (the ``known-cameras`` preset): the window's point tracks are triangulated with
    #: the input's camera poses and each frame's disparity is fitted (scale and shift) to the inverse
    #: depths of the points it sees (``depthsync_tasks.geometry.triangulation``), then mapped by one
    #: affine map fixed by the first window, so every window shares the poses' scale. Needs poses
    #: (the generic folder format's ``poses.txt``; a dataset's ground truth). Not the paper's method.
    anchor: bool = setting(False, hash_omits=False)
    #: a frame seeing fewer triangulated points takes its fit by interpolation from its neighbours
    anchor_min_points: int = setting(8, _count(2), hash_omits=8)
    #: weight (in points) pulling each frame's fit toward the window's single fit
    anchor_prior_points: float = setting(0.0, Range(0, 1e9), hash_omits=0.0)
    #: smallest parallax (degrees) between a track's first and last rays for it to be used
    anchor_min_parallax_deg: float = setting(2.0, Range(0, 90, high_open=True), hash_omits=2.0)
    #: each frame's scale and shift are averaged with its neighbours', Gaussian-weighted over this many
    #: frames; 2 chosen on the validation walks (``benchmarks/studies/anchor_tune/``, docs/measurements.md)
    anchor_smooth_frames: float = setting(2.0, Range(0, 1e6), hash_omits=2.0)
    #: where the anchoring's cameras come from: "input", the input's camera poses (``known-cameras``);
    #: "tracks" (experimental), visual odometry on the window's tracks alone
    #: (``depthsync_tasks.geometry.odometry``), each window going on from the cameras the previous window
    #: gave the overlap (``tracked-cameras``; docs/measurements.md, "Cameras from the tracks")
    anchor_cameras: str = setting("input", choices=("input", "tracks"), hash_omits="input")
    #: with ``anchor_cameras = "tracks"``: how a window takes the previous one's scale: "cameras", its
    #: odometry goes on from the cameras the previous window gave the overlap frames; "overlap", its
    #: odometry starts afresh and its scale is fitted, scale only, to the previous window's anchored
    #: values on the overlap
    anchor_chain: str = setting("cameras", choices=("cameras", "overlap"), hash_omits="cameras")
    #: a window whose cameras mostly turn is left as predicted: the cameras' path length over the median
    #: depth of the points they triangulate (radians), divided by their total rotation (radians, frame to
    #: frame), below this; under such a camera the rotation's errors pass for parallax. 0.15 in
    #: ``known-cameras``, 0.3 in ``tracked-cameras`` (docs/measurements.md, "The rotating camera"). 0: no check
    anchor_min_parallax_ratio: float = setting(0.0, Range(0, 1e6), hash_omits=0.0)
    #: frames before a window's first anchored frame and past its last (unposed, or seeing too few
    #: points) take one fit pooled over the points of the nearest this many anchored frames; 0: the edge
    #: frame's own (smoothed) fit. 24 in ``tracked-cameras`` (docs/measurements.md, "Holding the chain")
    anchor_edge_frames: int = setting(0, _count(0), hash_omits=0)
    #: a window left as predicted (its cameras mostly turn, too few points) is fitted, scale and shift, to
    #: the previous window's values on the overlap, so the video's units go on through it
    #: (docs/measurements.md, "Converging the bundle adjustment")
    anchor_bridge: bool = setting(False, hash_omits=False)
    #: with ``anchor_cameras = "tracks"``: an odometry segment after a window's first (split off where few
    #: points span a cut) is anchored only if it has this many frames; a shorter one's frames take the
    #: pooled fit of the last anchored ones, and the next window restarts. 0: all
    anchor_min_segment_frames: int = setting(0, _count(0), hash_omits=0)
    #: with ``anchor_cameras = "tracks"``: the odometry's bundle adjustment, "lbfgs" (100 L-BFGS steps,
    #: stopping short) or "lm" (converged Levenberg-Marquardt); ``tracked-cameras`` keeps "lbfgs", as the
    #: depth did not follow the better cameras (docs/measurements.md, "Converging the bundle adjustment")
    anchor_adjustment: str = setting("lbfgs", choices=("lbfgs", "lm"), hash_omits="lbfgs")
    #: with ``anchor_cameras = "tracks"``: how an odometry segment's units are linked to the previous one's:
    #: "ratio" of the per-frame fitted scales of three frames on either side of the split, or "fits": the two
    #: segments' pooled end fits (``anchor_edge_frames``) applied to the prediction around the split
    anchor_link: str = setting("ratio", choices=("ratio", "fits"), hash_omits="ratio")
    #: a window in which fewer than this fraction of the frames have a camera (an estimator that could not
    #: register them) is left as predicted; 0: no check. Set for estimated cameras (``--cameras`` other than
    #: ``input``: ``presets.ESTIMATED_CAMERA_GATES``; docs/measurements.md, "Estimated cameras")
    anchor_min_registered: float = setting(0.0, Range(0, 1), hash_omits=0.0)
    #: a window whose tracks, triangulated with its cameras, reproject with a median error (pixels of the
    #: processing resolution) above this is left as predicted: the cameras do not explain the tracks;
    #: 0: no check. Set for estimated cameras, as ``anchor_min_registered``
    anchor_max_reprojection: float = setting(0.0, Range(0, 1e6), hash_omits=0.0)
    #: a window whose cameras' rotation between frames 10 apart differs from PnP's on the model's predicted depth
    #: (``geometry.camera_quality.relative_motion_check``) by more than this times the translation's parallax is
    #: left as predicted: the relative motion is wrong for its size; 0: no check. Set for estimated cameras
    anchor_max_motion_error: float = setting(0.0, Range(0, 1e6), hash_omits=0.0)
    #: the motion gate's pairs: 0, frames 10 apart; N, frames 10, 20, 40, ... up to N apart, pooled with their
    #: parallax as weight (``relative_motion_check``'s ``pool``: the longer baselines hold the reading where the
    #: camera moves little). Set for estimated cameras
    anchor_motion_pool: int = setting(0, Range(0, 100_000), hash_omits=0)
    #: a window whose tracks, triangulated with its cameras, stand to the model's prediction (after the window's
    #: one affine map) in ratios that spread over its frames by more than this factor (90th over 10th percentile,
    #: ``geometry.camera_quality.translation_size_check``) is left as predicted: the cameras' translation does not
    #: keep one size; 0: no check. Set for estimated cameras
    anchor_max_size_spread: float = setting(0.0, Range(0, 1e6), hash_omits=0.0)


@dataclass
class StitchConfig:
    """What the stitch does to the windows before it blends them (only the stitch reads it:
    changing it recomputes no window)."""

    #: with ``post.anchor_cameras = "tracks"``: the anchored windows' scales fused with the model's own
    #: per-window scale over the whole video (``depthsync_tasks.method.fusion``; the chain of cameras
    #: drifts, the model's scale is noisier but does not); the value is the smoother's stiffness (large:
    #: the chain as it is). 0: off, in every preset: it helped on some sequences and cost others
    #: (docs/measurements.md, "Fusing the chain with the model's scale")
    scale_fusion: float = setting(0.0, Range(0, 1e12))
    #: what the stiffness penalises: 1, the correction's change from window to window (a random-walk
    #: chain); 2, the change of that change, so a chain drifting at a steady rate is corrected in full
    #: and only the rate's wander is smoothed
    scale_fusion_order: int = setting(2, Range(1, 2))


@dataclass
class Config:
    """The complete method configuration."""

    preset: str = setting("paper")
    window: WindowConfig = field(default_factory=WindowConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    scale: ScaleGuidanceConfig = field(default_factory=ScaleGuidanceConfig)
    geometry: GeometryGuidanceConfig = field(default_factory=GeometryGuidanceConfig)
    post: PostConfig = field(default_factory=PostConfig)
    stitch: StitchConfig = field(default_factory=StitchConfig)

    # ------------------------------------------------------------------ conversion
    def to_dict(self) -> dict[str, Any]:
        return jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        return cls()._set(_flatten(data))  # a fresh object: changed in place, no copy

    def override(self, values: dict[str, Any]) -> Config:
        """Return a copy with values changed by dotted key, e.g. ``{"window.size": 60}``.

        Raises ``KeyError`` naming the key when it does not exist, ``TypeError`` when the value
        cannot be converted to the field's type, ``ConfigValueError`` (a ``TypeError`` and a
        ``ValueError``) when it lies outside the key's declared range or choices.
        """
        return copy.deepcopy(self)._set(values)

    def _set(self, values: dict[str, Any]) -> Config:
        """:meth:`override` on this object itself (which it returns)."""
        new = self
        for key, value in values.items():
            parts = key.split(".")
            obj: Any = new
            for p in parts[:-1]:
                if not dataclasses.is_dataclass(obj) or not hasattr(obj, p):
                    raise KeyError(f"unknown configuration key {key!r}")
                obj = getattr(obj, p)
            leaf = parts[-1]
            if not dataclasses.is_dataclass(obj) or leaf not in {f.name for f in dataclasses.fields(obj)}:
                raise KeyError(f"unknown configuration key {key!r}")
            current = getattr(obj, leaf)
            if dataclasses.is_dataclass(current):
                if not isinstance(value, dict):
                    raise TypeError(f"configuration key {key!r} expects a mapping, got {value!r}")
                new._set({f"{key}.{k}": v for k, v in _flatten(value).items()})
                continue
            setattr(obj, leaf, check_value(key, coerce(key, current, value), RANGES.get(key), CHOICES.get(key)))
        return new

    # ------------------------------------------------------------------ hashing
    def section_hash(self, *sections: str) -> str:
        """Hash of the named parts of the configuration (dotted names), for cache keys; a field
        declared with ``hash_omits`` is left out while it holds that value (:data:`ADDED_AT_DEFAULT`)."""
        d = self.to_dict()
        for dotted, default in ADDED_AT_DEFAULT.items():
            *parents, leaf = dotted.split(".")
            node: Any = d
            for p in parents:
                node = node[p]
            if leaf in node and node[leaf] == default:
                del node[leaf]
        picked = {}
        for s in sections:
            node = d
            for p in s.split("."):
                node = node[p]
            picked[s] = node
        return stable_hash(picked)

    def window_hash(self) -> str:
        """Everything a window task reads (the post-processing runs inside the window task too;
        the preset's name is not read)."""
        return self.section_hash("window", "sampler", "scale", "geometry", "post")

    def summary(self) -> str:
        cameras = ""
        if self.geometry.poses == "input":
            from_tracks = self.post.anchor and self.post.anchor_cameras == "tracks"
            cameras = " (cameras from the tracks)" if from_tracks else " (input poses)"
        return (
            f"preset={self.preset} window={self.window.size}/{self.window.overlap} "
            f"steps={self.sampler.num_steps} scale={'on ' + str(self.scale.steps) if self.scale.enabled else 'off'} "
            f"geometry={'on ' + str(self.geometry.steps) if self.geometry.enabled else 'off'} "
            f"post={'+'.join(k for k in ('anchor', 'scale', 'geometry') if getattr(self.post, k)) or 'none'}"
            f"{cameras}"
        )


def learning_rate(table: dict[str, float], step: int, what: str) -> float:
    """The learning rate ``table`` (a guidance term's ``lr``, keyed by step index as text) gives
    ``step``; ``what`` names the term in the error."""
    if str(step) not in table:
        raise KeyError(f"{what}.lr has no learning rate for step {step} (keys: {sorted(table)})")
    return float(table[str(step)])


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        # dict-valued leaves (learning rates per step) stay whole
        if isinstance(v, dict) and key not in ("scale.lr", "geometry.lr") and k != "lr":
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _declared(node: Any = None, prefix: str = "") -> dict[str, dict[str, Any]]:
    """Dotted key -> the metadata :func:`setting` gave the field, for every leaf of :class:`Config`."""
    node = Config() if node is None else node
    out: dict[str, dict[str, Any]] = {}
    for f in dataclasses.fields(node):
        value = getattr(node, f.name)
        if dataclasses.is_dataclass(value):
            out.update(_declared(value, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = dict(f.metadata)
    return out


_DECLARED = _declared()

#: every key's declared range (for lists, tuples and dicts: of each element / value), None for
#: booleans and text (free, or one of :data:`CHOICES`); ``tests/test_bad_inputs.py`` checks that
#: every key of :class:`Config` has an entry.
RANGES: dict[str, Range | None] = {k: m.get("within") for k, m in _DECLARED.items()}

#: the text keys that take one of a few values, with those values
CHOICES: dict[str, tuple[str, ...]] = {k: m["choices"] for k, m in _DECLARED.items() if m.get("choices")}

#: fields added after stores with cache keys existed, with the value a section's hash leaves out
#: (:func:`setting`'s ``hash_omits``)
ADDED_AT_DEFAULT: dict[str, Any] = {k: m["hash_omits"] for k, m in _DECLARED.items() if "hash_omits" in m}


def leaf_keys(cfg: Config | None = None) -> list[str]:
    """Every dotted configuration key of :class:`Config`."""
    return sorted(_flatten(Config().to_dict() if cfg is None else cfg.to_dict()))
