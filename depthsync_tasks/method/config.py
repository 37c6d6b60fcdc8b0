"""Method configuration and named presets.

The values of the ``paper`` preset are those of the DepthSync paper (main text and supplement,
the paper's table of parameters, README "The method and its presets"). Every other preset is the paper preset with some switches changed; its accuracy
is measured against ``paper`` by the benchmark.

A configuration is a tree of dataclasses. ``Config.override({"scale.max_iters": 200})`` changes
values by dotted key, ``Config.to_dict()`` is what is stored beside the results, and
``Config.section_hash(...)`` gives the hash of the part of the configuration that one task reads
(so a change to guidance settings does not recompute decoded frames or tracks).

Why this module is long: every key of the method lives here with its default, its declared range
(``RANGES``), the keys that contradict each other (``config_conflict``), the hashing that keeps old stores'
cache keys (``ADDED_AT_DEFAULT``) and the presets; splitting them would put a key's definition and its
checks in different files.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

#: Fields added after stores with cache keys existed, with their defaults: a section's hash leaves
#: such a field out while it holds that default, so every configuration written before the field
#: existed keeps its hash (and its cached results), and setting the field changes the hash.
ADDED_AT_DEFAULT: dict[str, Any] = {
    "geometry.resolution_factor": 1, "sampler.noise": "window", "post.anchor": False, "post.anchor_min_points": 8,
    "post.anchor_prior_points": 0.0, "post.anchor_min_parallax_deg": 2.0, "post.anchor_smooth_frames": 2.0,
    "post.anchor_cameras": "input", "post.anchor_chain": "cameras", "post.anchor_min_parallax_ratio": 0.0,
    "post.anchor_edge_frames": 0, "post.anchor_bridge": False, "post.anchor_min_segment_frames": 0,
    "post.anchor_adjustment": "lbfgs", "post.anchor_link": "ratio", "geometry.poses": "pnp", "geometry.refine_iters": 0, "geometry.refine_lr_factor": 0.25,
}

#: Number of latent elements in the paper's window: 90 frames x 4 channels x 56 x 80 (640x448 / 8).
PAPER_LATENT_ELEMENTS = 90 * 4 * 56 * 80


@dataclass
class WindowConfig:
    """Sliding windows over the video (frames)."""

    size: int = 90  # the paper: 90 frames for indoor sets (ScanNet, GMU), 110 for KITTI/Bonn
    overlap: int = 25  # DepthCrafter's default overlap; the paper's ablations use 30


@dataclass
class SamplerConfig:
    """Euler sampler (EDM / Karras sigmas) as DepthCrafter runs it."""

    num_steps: int = 5
    seed: int = 0
    #: how the initial noise is drawn (``sampler.initial_noise``): "window", one draw per window
    #: from ``seed + index`` (so the frames two windows share start from unrelated noise); "frame",
    #: each frame's noise from ``(seed, frame index)``, so a shared frame starts from the same noise
    #: in both windows, as DepthCrafter's pipeline does (it rotates one noise buffer by the overlap).
    #: The default since the long synthetic benchmark measured it (overlap agreement 0.79 -> 0.98).
    noise: str = "frame"


@dataclass
class ScaleGuidanceConfig:
    """Forward scale guidance across windows (supplement, "Hyperparameters")."""

    enabled: bool = True
    #: step indices (negative: from the end) at which scale guidance runs, with their base lr.
    steps: list[int] = field(default_factory=lambda: [-2, -1])
    lr: dict[str, float] = field(default_factory=lambda: {"-2": 6e4, "-1": 1e6})
    max_iters: int = 1000
    decay: float = 0.98
    decay_every: int = 100
    early_stop: float = 5e-4
    #: "paper": use lr as written with the mean-over-elements MSE (the paper's normalisation);
    #: "contraction": rescale lr by n / PAPER_LATENT_ELEMENTS so that each iteration shrinks the
    #: residual by the same factor as in the paper's 90x4x56x80 window.
    lr_mode: str = "paper"
    #: use the exact closed form of the iterations (see guidance.scale_guidance_closed_form).
    closed_form: bool = True
    #: how the scale and shift of a window's overlap to the previous window are fitted (also by
    #: the post-scale presets): "lstsq" (the paper's least squares) or "symmetric" (reduced major
    #: axis: no shrinkage when both windows are noisy, so no compounding over many windows).
    fit: str = "lstsq"


@dataclass
class GeometryGuidanceConfig:
    """Backward geometry guidance within a window (supplement, "Loss Terms")."""

    enabled: bool = True
    steps: list[int] = field(default_factory=lambda: [-2, -1])
    lr: dict[str, float] = field(default_factory=lambda: {"-2": 0.01, "-1": 0.02})
    iters: int = 80
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4
    eta_min_factor: float = 0.01
    w_reprojection: float = 35.0
    w_tracking: float = 2.0
    w_normal: float = 0.1
    w_smoothness: float = 1.0
    reprojection_max_gap: int = 3
    #: solvePnPRansac settings
    pnp_reprojection_error: float = 2.0
    pnp_iterations: int = 200
    pnp_min_points: int = 12
    #: explicit conversion between model-space disparity and depth for the geometric losses:
    #: depth = 1 / max(disparity + disparity_shift, min_disparity * max(disparity)).
    disparity_shift: float = 0.0
    min_disparity: float = 0.01
    #: optimise at ``1 / resolution_factor`` of the window's resolution (the ``fast`` preset: 2):
    #: depth, images, normals, intrinsics and tracks are area-downsampled, the losses and AdamW run
    #: there, and the per-pixel correction ``d_opt / d`` is upsampled bilinearly onto the
    #: full-resolution depth (``losses.optimize_depth``). 1: the paper (full resolution).
    resolution_factor: int = 1
    #: coarse-to-fine (needs ``resolution_factor > 1``, refused otherwise): after the coarse
    #: optimisation, this many AdamW iterations on the full-resolution depth, starting from the
    #: upsampled coarse result, at ``refine_lr_factor`` times the step's lr (same cosine schedule and
    #: floor). The coarse grid cannot correct what varies within one coarse pixel; these iterations
    #: can. 0: coarse only.
    refine_iters: int = 0
    refine_lr_factor: float = 0.25
    #: where the geometry losses get their camera poses: "pnp", PnP-RANSAC on the tracks and the
    #: current depth (the paper); "input", the input's camera poses (the ``known-cameras`` preset's
    #: post geometry, which runs on the anchored depth, in the poses' units: it needs ``post.anchor``
    #: and ``post.geometry``, and in-loop geometry guidance cannot use it, see :func:`config_conflict`)
    poses: str = "pnp"


@dataclass
class PostConfig:
    """Regularisation applied after denoising (the paper's Table 3 comparison)."""

    scale: bool = False
    geometry: bool = False
    #: iterations of the post geometry optimisation (AdamW, the last step's lr)
    geometry_iters: int = 80
    #: known cameras (the ``known-cameras`` preset): the window's point tracks are triangulated with
    #: the input's camera poses and each frame's disparity is fitted (scale and shift) to the inverse
    #: depths of the points it sees (``depthsync_tasks.geometry.triangulation``), then mapped by one
    #: affine map fixed by the first window, so every window shares the poses' scale. Needs poses
    #: (the generic folder format's ``poses.txt``; a dataset's ground truth). Not the paper's method.
    anchor: bool = False
    #: a frame seeing fewer triangulated points takes its fit by interpolation from its neighbours
    anchor_min_points: int = 8
    #: weight (in points) pulling each frame's fit toward the window's single fit
    anchor_prior_points: float = 0.0
    #: smallest parallax (degrees) between a track's first and last rays for it to be used
    anchor_min_parallax_deg: float = 2.0
    #: each frame's scale and shift are averaged with its neighbours', Gaussian-weighted over this many
    #: frames (chosen on the validation walkthroughs 9_100_000-3, ``benchmarks/anchor_tune.py``:
    #: frame-to-frame scale jitter 0.027 against 0.039 for frames fitted alone, AbsRel 0.184 vs 0.186)
    anchor_smooth_frames: float = 2.0
    #: where the anchoring's cameras come from: "input", the input's camera poses (``known-cameras``);
    #: "tracks" (experimental), visual odometry on the window's tracks alone
    #: (``depthsync_tasks.geometry.odometry``), each window going on from the cameras the previous window
    #: gave the overlap, so no poses are needed (the ``tracked-cameras`` preset, with DIS tracks at 4x the
    #: processing resolution; at 96x128 it did not beat ``baseline``: docs/measurements.md, "Cameras from the tracks")
    anchor_cameras: str = "input"
    #: with ``anchor_cameras = "tracks"``: how a window takes the previous one's scale: "cameras", its
    #: odometry goes on from the cameras the previous window gave the overlap frames; "overlap", its
    #: odometry starts afresh and its scale is fitted, scale only, to the previous window's anchored
    #: values on the overlap
    anchor_chain: str = "cameras"
    #: a window whose cameras mostly turn is left as predicted: the cameras' path length over the median
    #: depth of the points they triangulate (the translation's parallax, radians), divided by their total
    #: rotation (radians, frame to frame), below this. Under a camera that turns several times faster than
    #: it moves, the rotation's errors (pose timing, rolling shutter, lens distortion) pass for parallax and
    #: the points' depths are wrong. Measured per 90-frame window (docs/measurements.md, "The rotating camera"): with
    #: the input's poses TUM fr1_rpy, where the anchoring nearly doubled AbsRel, scores 0.11-0.21, the
    #: validation walkthroughs 0.23-1.32, SUN3D's fragments 0.33 and 1.41, Replica's keyframes 0.35; with
    #: the odometry's cameras, whose translation takes up part of those errors, TUM scores 0.12-0.25 and
    #: the others 0.37-1.28. Hence 0.15 in ``known-cameras``, 0.3 in ``tracked-cameras``. 0: no check
    anchor_min_parallax_ratio: float = 0.0
    #: frames before a window's first anchored frame and past its last (unposed by the odometry, or seeing
    #: too few points) take one fit pooled over the points of the nearest this many anchored frames; 0: the
    #: edge frame's own (smoothed) fit. Under ``anchor_cameras = "tracks"`` whole stretches go unposed where
    #: the tracks break, and the edge frame's fit, from a weak model and few points, carried them a factor ~2
    #: off (docs/measurements.md, "Holding the chain"); 24 in ``tracked-cameras``
    anchor_edge_frames: int = 0
    #: a window left as predicted (its cameras mostly turn, too few points) is fitted, scale and shift, to
    #: the previous window's values on the overlap, so that the video's units go on through it instead of
    #: taking the model's own scale for that window, which the next window's restart then carried on (a
    #: factor 1.5 jump on validation walk 9,100,005; docs/measurements.md, "Converging the bundle adjustment")
    anchor_bridge: bool = False
    #: with ``anchor_cameras = "tracks"``: an odometry segment after a window's first (split off where few
    #: points span a cut, its scale linked through the prediction) is anchored only if it has this many
    #: frames; a shorter one, a few frames past a doorway where the tracks broke, is weak, and the next
    #: window went on from its cameras (a factor 2 on validation walk 9,100,004); its frames take the pooled
    #: fit of the last anchored ones instead, and the next window restarts. 0: all
    anchor_min_segment_frames: int = 0
    #: with ``anchor_cameras = "tracks"``: the odometry's bundle adjustment, "lbfgs" (100 L-BFGS steps, which
    #: stop short and leave each link of the chain ~3 % short with 0.2 px of track noise) or "lm" (converged
    #: Levenberg-Marquardt: docs/measurements.md, "Converging the bundle adjustment"; its cameras hold their scale,
    #: but the depth on the validation walks did not follow, so ``tracked-cameras`` keeps "lbfgs")
    anchor_adjustment: str = "lbfgs"
    #: with ``anchor_cameras = "tracks"``: how an odometry segment's units are linked to the previous one's:
    #: "ratio" of the per-frame fitted scales of three frames on either side of the split, or "fits": the two
    #: segments' pooled end fits (``anchor_edge_frames``) applied to the prediction around the split
    anchor_link: str = "ratio"


@dataclass
class StitchConfig:
    """What the stitch does to the windows before it blends them."""

    #: with ``post.anchor_cameras = "tracks"``: the anchored windows' scales fused with the model's own
    #: scale over the whole video (``depthsync_tasks.method.fusion``): the chain of cameras carries the
    #: scale from window to window but drifts along it, the model's per-window scale is noisier but does
    #: not drift; the value is the smoother's stiffness (large: the chain as it is). 0: off, in every
    #: preset. 1000 (with ``scale_fusion_order`` 2) was chosen on validation walks 9,100,004-5 (AbsRel -11 %
    #: on both); on the held-out sequences it gained 11 % on the 2000-frame walk, left the 1000-frame walk as it
    #: was and cost 7-Scenes 7 % (docs/measurements.md, "Fusing the chain with the model's scale"), so it is an
    #: option. Only the stitch reads it:
    #: changing it recomputes no window
    scale_fusion: float = 0.0
    #: what the stiffness penalises: 1, the correction's change from window to window (a random-walk
    #: chain); 2, the change of that change, so a chain drifting at a steady rate (the L-BFGS adjustment's
    #: bias compounds so) is corrected in full and only the rate's wander is smoothed
    scale_fusion_order: int = 2


@dataclass
class Config:
    """The complete method configuration."""

    preset: str = "paper"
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
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        cfg = cls()
        flat = _flatten(data)
        return cfg.override(flat)

    def override(self, values: dict[str, Any]) -> "Config":
        """Return a copy with values changed by dotted key, e.g. ``{"window.size": 60}``.

        Raises ``KeyError`` naming the key when it does not exist, ``TypeError`` when the value
        cannot be converted to the field's type, :class:`ConfigValueError` (a ``TypeError`` and a
        ``ValueError``) when it lies outside the key's declared range (:data:`RANGES`).
        """
        new = copy.deepcopy(self)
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
                new = new.override({f"{key}.{k}": v for k, v in _flatten(value).items()})
                continue
            setattr(obj, leaf, check_range(key, _coerce(key, current, value)))
        return new

    # ------------------------------------------------------------------ hashing
    def section_hash(self, *sections: str) -> str:
        """Hash of the named parts of the configuration (dotted names), for cache keys."""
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
            node: Any = d
            for p in s.split("."):
                node = node[p]
            picked[s] = node
        return stable_hash(picked)

    def window_hash(self) -> str:
        """Everything a window task reads (the post-processing runs inside the window task too;
        the preset's name is not read)."""
        return self.section_hash("window", "sampler", "scale", "geometry", "post")

    def summary(self) -> str:
        return (
            f"preset={self.preset} window={self.window.size}/{self.window.overlap} "
            f"steps={self.sampler.num_steps} scale={'on ' + str(self.scale.steps) if self.scale.enabled else 'off'} "
            f"geometry={'on ' + str(self.geometry.steps) if self.geometry.enabled else 'off'} "
            f"post={'+'.join(k for k in ('anchor', 'scale', 'geometry') if getattr(self.post, k)) or 'none'}"
            + ((" (cameras from the tracks)" if self.post.anchor and self.post.anchor_cameras == "tracks" else " (input poses)")
               if self.geometry.poses == "input" else "")
        )


def learning_rate(table: dict[str, float], step: int, what: str) -> float:
    """The learning rate ``table`` (a guidance term's ``lr``, keyed by step index as text) gives
    ``step``; ``what`` names the term in the error."""
    if str(step) not in table:
        raise KeyError(f"{what}.lr has no learning rate for step {step} (keys: {sorted(table)})")
    return float(table[str(step)])


def stable_hash(obj: Any, n: int = 16) -> str:
    """sha256 of a canonical JSON encoding, truncated to ``n`` hex characters."""
    text = json.dumps(jsonable(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def jsonable(obj: Any) -> Any:
    """Plain Python for JSON: dataclasses, tuples, tensors, arrays and numpy scalars become dicts,
    lists and numbers (used for configurations, cache keys and ``WindowResult.info``)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(dataclasses.asdict(obj))
    if hasattr(obj, "tolist") and callable(obj.tolist):  # tensors, numpy arrays and scalars
        return obj.tolist()
    return obj


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        # dict-valued leaves (learning rates per step) stay whole
        if isinstance(v, dict) and key not in ("scale.lr", "geometry.lr") and not k == "lr":
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _coerce(key: str, current: Any, value: Any) -> Any:
    try:
        if isinstance(current, bool):
            if isinstance(value, str):
                low = value.strip().lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if isinstance(current, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, tuple):
            if isinstance(value, str):
                value = json.loads(value)
            return tuple(type(c)(v) for c, v in zip(current, value, strict=True))
        if isinstance(current, list):
            if isinstance(value, str):
                value = json.loads(value)
            return [int(v) for v in value]
        if isinstance(current, dict):
            if isinstance(value, str):
                value = json.loads(value)
            return {str(k): float(v) for k, v in dict(value).items()}
        if isinstance(current, str):
            return str(value)
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        raise TypeError(
            f"configuration key {key!r} expects {type(current).__name__} like {current!r}, got {value!r}"
        ) from exc
    return value


# ---------------------------------------------------------------------- declared ranges
class ConfigValueError(TypeError, ValueError):
    """A configuration value of the right type outside its declared range; the message names the
    key, the range and the value (the same one line as a value of the wrong type)."""


_INF = float("inf")
_STEP = (-1000, 999)  # step indices: negative from the end
_CHOICES = {"scale.lr_mode": ("paper", "contraction"), "scale.fit": ("lstsq", "symmetric"),
            "sampler.noise": ("window", "frame"), "geometry.poses": ("pnp", "input"),
            "post.anchor_cameras": ("input", "tracks"), "post.anchor_chain": ("cameras", "overlap"),
            "post.anchor_adjustment": ("lbfgs", "lm"), "post.anchor_link": ("ratio", "fits")}

#: every configuration value's declared range, ``(low, high, low_open, high_open)`` (for lists,
#: tuples and dicts: of each element / value); strings are free text or one of :data:`_CHOICES`.
#: ``tests/test_bad_inputs.py`` checks that every key of :class:`Config` has an entry.
RANGES: dict[str, tuple[float, float, bool, bool] | None] = {
    "preset": None,
    "window.size": (2, 100_000, False, False),
    "window.overlap": (0, 99_999, False, False),
    "sampler.num_steps": (1, 1000, False, False),
    "sampler.seed": (0, 2**63 - 1, False, False),
    "sampler.noise": None,
    "geometry.poses": None,
    "scale.enabled": None,
    "scale.steps": (*_STEP, False, False),
    "scale.lr": (0, 1e12, True, False),
    "scale.max_iters": (0, 10_000_000, False, False),
    "scale.decay": (0, 1, True, False),
    "scale.decay_every": (1, 10_000_000, False, False),
    "scale.early_stop": (0, _INF, False, True),
    "scale.lr_mode": None,
    "scale.closed_form": None,
    "scale.fit": None,
    "geometry.enabled": None,
    "geometry.steps": (*_STEP, False, False),
    "geometry.lr": (0, 1e6, True, False),
    "geometry.iters": (0, 1_000_000, False, False),
    "geometry.betas": (0, 1, False, True),
    "geometry.weight_decay": (0, 1e3, False, False),
    "geometry.eta_min_factor": (0, 1, False, False),
    "geometry.w_reprojection": (0, 1e9, False, False),
    "geometry.w_tracking": (0, 1e9, False, False),
    "geometry.w_normal": (0, 1e9, False, False),
    "geometry.w_smoothness": (0, 1e9, False, False),
    "geometry.reprojection_max_gap": (1, 1000, False, False),
    "geometry.pnp_reprojection_error": (0, 1e6, True, False),
    "geometry.pnp_iterations": (1, 1_000_000, False, False),
    "geometry.pnp_min_points": (4, 1_000_000, False, False),
    "geometry.disparity_shift": (-1e6, 1e6, False, False),
    "geometry.min_disparity": (0, 1, True, False),
    "geometry.resolution_factor": (1, 64, False, False),
    "geometry.refine_iters": (0, 1_000_000, False, False),
    "geometry.refine_lr_factor": (0, 1e6, True, False),
    "post.scale": None,
    "post.geometry": None,
    "post.geometry_iters": (0, 1_000_000, False, False),
    "post.anchor": None,
    "post.anchor_min_points": (2, 1_000_000, False, False),
    "post.anchor_prior_points": (0, 1e9, False, False),
    "post.anchor_min_parallax_deg": (0, 90, False, True),
    "post.anchor_smooth_frames": (0, 1e6, False, False),
    "post.anchor_cameras": None,
    "post.anchor_chain": None,
    "post.anchor_min_parallax_ratio": (0, 1e6, False, False),
    "post.anchor_edge_frames": (0, 1_000_000, False, False),
    "post.anchor_bridge": None,
    "post.anchor_min_segment_frames": (0, 1_000_000, False, False),
    "post.anchor_adjustment": None,
    "post.anchor_link": None,
    "stitch.scale_fusion": (0, 1e12, False, False),
    "stitch.scale_fusion_order": (1, 2, False, False),
}


def _range_text(r: tuple[float, float, bool, bool]) -> str:
    lo, hi, lo_open, hi_open = r
    lo_s = f"{lo:g}" if isinstance(lo, float) else str(lo)
    hi_s = f"{hi:g}" if isinstance(hi, float) else str(hi)
    if hi == _INF:
        return f"{'>' if lo_open else '>='} {lo_s}"
    return f"in {'(' if lo_open else '['}{lo_s}, {hi_s}{')' if hi_open else ']'}"


def check_range(key: str, value: Any) -> Any:
    """``value`` if it lies in ``key``'s declared range, else :class:`ConfigValueError`."""
    if key in _CHOICES:
        if value not in _CHOICES[key]:
            raise ConfigValueError(f"configuration key {key!r} expects one of {', '.join(_CHOICES[key])}, got {value!r}")
        return value
    r = RANGES.get(key)  # a key without an entry is only type-checked (tests/test_bad_inputs.py wants one)
    if r is None or isinstance(value, bool):
        return value
    items = list(value.values()) if isinstance(value, dict) else list(value) if isinstance(value, (list, tuple)) else [value]
    lo, hi, lo_open, hi_open = r
    for v in items:
        ok = isinstance(v, (int, float)) and v == v and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
        if hi == _INF and isinstance(v, float) and v == _INF:
            ok = False
        if not ok:
            what = "values" if isinstance(value, (dict, list, tuple)) else "a value"
            raise ConfigValueError(f"configuration key {key!r} expects {what} {_range_text(r)}, got {value!r}")
    if isinstance(value, dict):
        for k in value:
            try:
                step = int(k)
            except ValueError:
                step = None
            if step is None or not _STEP[0] <= step <= _STEP[1]:
                raise ConfigValueError(f"configuration key {key!r} expects step indices as keys (e.g. \"-1\"), got {k!r}")
    return value


def config_conflict(cfg: "Config") -> str | None:
    """The one-line reason ``cfg``'s keys contradict each other, or None.

    ``geometry.poses = "input"`` makes the geometry losses use the input's camera poses, which only
    holds for depth in the poses' units: the anchored depth of ``post.anchor``, optimised by
    ``post.geometry``. In-loop geometry guidance works on the model's affine-invariant depth, in no
    camera's units, so it refuses them. ``geometry.refine_iters`` refines a coarse-grid result, so it
    needs ``geometry.resolution_factor > 1``; without it the iterations would silently not run.
    """
    if cfg.geometry.refine_iters > 0 and cfg.geometry.resolution_factor <= 1:
        return (f"geometry.refine_iters={cfg.geometry.refine_iters} refines the coarse-grid optimisation and needs "
                f"geometry.resolution_factor > 1 (got {cfg.geometry.resolution_factor}); for more full-resolution "
                "iterations set geometry.iters instead")
    if cfg.post.anchor_cameras == "tracks" and not cfg.post.anchor:
        return ("post.anchor_cameras='tracks' chooses the anchoring's cameras and needs post.anchor=true "
                "(as in --preset known-cameras --set post.anchor_cameras=tracks)")
    if cfg.post.anchor_bridge and not cfg.post.anchor:
        return ("post.anchor_bridge=true fits the windows the anchoring leaves as predicted to the previous one and "
                "needs post.anchor=true (as in --preset tracked-cameras)")
    if cfg.stitch.scale_fusion > 0 and not (cfg.post.anchor and cfg.post.anchor_cameras == "tracks"):
        return (f"stitch.scale_fusion={cfg.stitch.scale_fusion:g} fuses the scales of windows anchored to cameras from "
                "the tracks with the model's and needs post.anchor=true and post.anchor_cameras='tracks' (as in "
                "--preset tracked-cameras); with the input's poses the chain does not wander")
    if cfg.post.anchor_chain != "cameras" and cfg.post.anchor_cameras != "tracks":
        return (f"post.anchor_chain={cfg.post.anchor_chain!r} chains the odometry's windows and needs "
                f"post.anchor_cameras='tracks' (got {cfg.post.anchor_cameras!r})")
    if cfg.geometry.poses != "input":
        return None
    if cfg.geometry.enabled:
        return ("geometry.poses='input' applies only to the post geometry of anchored depth (post.anchor and "
                "post.geometry, as the known-cameras preset sets them); in-loop geometry guidance "
                "(geometry.enabled) optimises the model's affine-invariant depth, which is not in the poses' units: "
                "set geometry.enabled=false or geometry.poses=pnp")
    if not (cfg.post.anchor and cfg.post.geometry):
        return ("geometry.poses='input' needs post.anchor=true and post.geometry=true (the post geometry of the "
                f"anchored depth); got post.anchor={str(cfg.post.anchor).lower()}, post.geometry={str(cfg.post.geometry).lower()}")
    return None


def leaf_keys(cfg: "Config | None" = None) -> list[str]:
    """Every dotted configuration key of :class:`Config`."""
    return sorted(_flatten(Config().to_dict() if cfg is None else cfg.to_dict()))


# ---------------------------------------------------------------------- presets
def _preset(name: str, **overrides: Any) -> Config:
    return Config(preset=name).override(overrides)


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
                     "(needs poses; not the paper's method); a window whose camera mostly turns is left as predicted",
    "tracked-cameras": "known-cameras without poses: the cameras by visual odometry on DIS tracks at 4x the "
                       "processing resolution (not the paper's method; experimental)",
}

#: run settings a preset brings with it (its tracker, the resolution the tracker sees), used where the
#: command line names none: a preset is a method configuration, and these are not part of one
PRESET_RUN_SETTINGS: dict[str, dict[str, Any]] = {
    # DIS at 4x the processing resolution on a grid 4 processing pixels wide: chosen on the validation
    # walkthroughs 9,100,001-3 (benchmarks/odometry_drift.py, docs/measurements.md "Tracking at the input's resolution")
    "tracked-cameras": {"tracker": {"name": "dis", "options": {"grid_spacing": 16, "border": 16}},
                        "track_resolution": "x4"},
}


def preset_run_settings(name: str) -> dict[str, Any]:
    """The run settings preset ``name`` brings (``tracker``: name and options, ``track_resolution``), or {}."""
    return copy.deepcopy(PRESET_RUN_SETTINGS.get(name, {}))


def presets() -> dict[str, Config]:
    """All named presets (fresh copies)."""
    return {
        "baseline": _preset("baseline", **{"scale.enabled": False, "geometry.enabled": False}),
        "scale": _preset("scale", **{"geometry.enabled": False}),
        "geometry": _preset("geometry", **{"scale.enabled": False}),
        "paper": _preset("paper"),
        "lite": _preset("lite", **{"geometry.enabled": False, "scale.steps": [-2]}),
        "fast": _preset(
            "fast",
            # coarse-to-fine, chosen with the third-generation weights on synthetic scenes 9101-9103
            # (benchmarks/results/fast_geometry_synthetic_gen3_*.json: the coarse grid alone left MFC up
            # to 6.6 % above paper's; 5 full-resolution iterations close it) and TUM fr1_rpy's first
            # window (fast_geometry_tum_gen3_{1,2}.json: at half the coarse lr those 5 iterations left MFC
            # +8.7 % above paper's, at a quarter, paper's own lr, +1.2 %)
            **{"geometry.resolution_factor": 2, "geometry.iters": 20, "geometry.lr": {"-2": 0.04, "-1": 0.08},
               "geometry.refine_iters": 5, "geometry.refine_lr_factor": 0.25},
        ),
        "post-scale": _preset(
            "post-scale", **{"scale.enabled": False, "geometry.enabled": False, "post.scale": True}
        ),
        "post-geometry": _preset(
            "post-geometry", **{"scale.enabled": False, "geometry.enabled": False, "post.geometry": True}
        ),
        "post-both": _preset(
            "post-both",
            **{"scale.enabled": False, "geometry.enabled": False, "post.scale": True, "post.geometry": True},
        ),
        "known-cameras": _preset(
            # post geometry on a grid 2x coarser per axis at 4x the paper's last-step lr: chosen on the
            # validation walkthroughs (benchmarks/anchor_tune.py --geometry; the anchored depth is in the
            # poses' units, metres, not the model's range the paper's lr was set for)
            "known-cameras", **{"scale.enabled": False, "geometry.enabled": False, "post.anchor": True,
                                "post.geometry": True, "geometry.poses": "input", "geometry.resolution_factor": 2,
                                "geometry.lr": {"-2": 0.02, "-1": 0.08}, "post.anchor_min_parallax_ratio": 0.15}
        ),
        "tracked-cameras": _preset(
            # known-cameras with the cameras from the window's tracks (the odometry's wide-baseline start,
            # source-resolution tracks: PRESET_RUN_SETTINGS); validation walkthroughs 9,100,001-2 AbsRel
            # 0.190 / 0.219 against baseline's 0.293 / 0.305 (docs/measurements.md, "Cameras from the tracks")
            "tracked-cameras", **{"scale.enabled": False, "geometry.enabled": False, "post.anchor": True,
                                  "post.geometry": True, "geometry.poses": "input", "geometry.resolution_factor": 2,
                                  "geometry.lr": {"-2": 0.02, "-1": 0.08}, "post.anchor_cameras": "tracks",
                                  "post.anchor_min_parallax_ratio": 0.3, "post.anchor_edge_frames": 24}
        ),
    }


def get_preset(name: str) -> Config:
    all_presets = presets()
    if name not in all_presets:
        raise KeyError(f"unknown preset {name!r}; expected one of {', '.join(all_presets)}")
    return all_presets[name]
