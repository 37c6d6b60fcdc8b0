"""``oracle``: a base model of known competence, an **instrument for testing the method, not a depth
estimator** (it reads the input's ground-truth depth).

A real diffusion model in the :class:`~depthsync_tasks.protocols.BaseDepthModel` protocol: its
denoiser is the exact posterior mean of a simple prior (``depthsync_tasks.models.oracle``,
derivation in ``docs/oracle.md``): the window's clean latent is ``a * b + c`` for the model's belief
``b`` (the window's ground-truth disparity with seeded errors, normalised over the window) and a
Gaussian prior on ``(a, c)``; ``x0_hat = E[a|z] b + E[c|z]``. Its latent space is depthsync-small's:
the pixel unshuffle of ``2 v - 1`` (exact, free encode and decode). So the sampler, the stitching,
both guidance terms and every preset run on it unchanged, and the per-window scale is decided
during denoising, where scale guidance can steer it.

How the model reaches the ground truth. The protocol hands a model only the window's RGB
(``encode_condition(rgb)``). The oracle is built with the input it runs on (``source=PATH``, the
same path as ``depthsync run PATH``: ``--model-option source=PATH``; or, from Python,
``frames=`` and ``gt_depth=`` arrays) and identifies each of the window's frames as the input's
frame whose picture it is: it reads the input at the window's resolution the way the decode task
does (``open_input(..., resolution=(H, W))``, so the pixels are the same), compares 24x32
thumbnails, and takes the nearest frame (mean absolute difference under ``match_tolerance`` grey
levels; a frame of the window that is no frame of the input is an error naming both). So it sees
only the frames of the window, whatever the stride, the frame cap or the window plan. A window of
textureless frames (e.g. the protocol check's uniform grey frames) carries nothing to identify:
its belief is flat. The window's identity (it seeds the window-level errors) is its first frame's
index in the input.

Options (``--model-option key=value``): ``source``; ``setting`` (a frozen set of the magnitudes below,
``depthcrafter``: calibrated to DepthCrafter, docs/oracle.md; ``error`` still scales it); the error
magnitudes ``error`` (one dial for the four below), ``scale_walk``, ``walk_memory``, ``field``, ``noise``,
``blur``, ``shared``, ``normalise``, ``seed`` (:class:`~depthsync_tasks.models.oracle.BeliefErrors`); the
prior ``prior_scale`` and ``prior_shift`` (standard deviations of ``a`` and ``c`` in latent units, means 1
and 0; part of a setting);
``latent_scale`` (8, depthsync-small's; 1, the disparity itself); ``match_tolerance``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from depthsync_tasks.models.oracle import SETTINGS, AffinePrior, BeliefErrors, belief, disparity_from_gt, \
    posterior_mean_map
from depthsync_tasks.models.small_depth import decode_latents, encode_values
from depthsync_tasks.protocols import SigmaSchedule

#: bump when the oracle's output for the same options changes (part of every cache key that uses it)
ORACLE_VERSION = "1"


_THUMB = (32, 24)  # (width, height) of the frame-matching thumbnails


def _thumb(frame_uint8: np.ndarray) -> np.ndarray:
    """Grey thumbnail ``[24,32]`` float32 of an RGB frame ``[H,W,3]`` uint8."""
    grey = cv2.cvtColor(np.ascontiguousarray(frame_uint8), cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, _THUMB, interpolation=cv2.INTER_AREA).astype(np.float32)


def _number(name: str, value: Any, low: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (low <= float(value) < float("inf")):
        raise ValueError(f"oracle: option {name} must be a number >= {low}, got {value!r}")
    return float(value)


class _Frames:
    """The input at one resolution: every frame's thumbnail and a reader of its ground-truth depth."""

    def __init__(self, thumbs: np.ndarray, depth: Any, label: str):
        self.thumbs = thumbs  # [N,24,32]
        self.depth = depth  # [N,H,W] array or LazyFrames, metres, 0 = invalid
        self.label = label


class OracleDepthModel:
    """The oracle base model (see the module docstring). An instrument, not a depth estimator."""

    name = "oracle"
    output_space = "disparity"
    invariance = "affine"

    def __init__(
        self,
        source: str | Path | None = None,
        *,
        frames: np.ndarray | None = None,
        gt_depth: np.ndarray | None = None,
        error: float = 1.0,
        setting: str | None = None,
        scale_walk: float | None = None,
        field: float | None = None,
        noise: float | None = None,
        blur: float | None = None,
        shared: float | None = None,
        walk_memory: float | None = None,
        normalise: bool = True,
        seed: int = 0,
        prior_scale: float | None = None,
        prior_shift: float | None = None,
        latent_scale: int = 8,
        match_tolerance: float = 2.0,
    ):
        if (frames is None) != (gt_depth is None):
            raise ValueError("oracle: frames= and gt_depth= go together (the input's RGB [N,H,W,3] uint8 and "
                             "depth [N,H,W])")
        if source is None and frames is None:
            raise ValueError("oracle: it needs the input's ground truth: pass --model-option source=PATH (the path "
                             "given to `depthsync run`), or frames= and gt_depth= from Python")
        if source is not None and frames is not None:
            raise ValueError("oracle: pass source= or frames=/gt_depth=, not both")
        if frames is not None:
            frames, gt_depth = np.asarray(frames), np.asarray(gt_depth)
            if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
                raise ValueError(f"oracle: frames must be [N,H,W,3] uint8, got {frames.shape} {frames.dtype}")
            if gt_depth.shape != frames.shape[:3]:
                raise ValueError(f"oracle: gt_depth must be [N,H,W] = {frames.shape[:3]}, got {gt_depth.shape}")
        if not isinstance(normalise, bool):
            raise ValueError(f"oracle: option normalise must be true or false, got {normalise!r}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValueError(f"oracle: option seed must be an int, got {seed!r}")
        if latent_scale not in (1, 2, 4, 8):
            raise ValueError(f"oracle: option latent_scale must be 1, 2, 4 or 8, got {latent_scale!r}")
        if setting is not None and setting not in SETTINGS:
            raise ValueError(f"oracle: option setting {setting!r}: expected one of {', '.join(sorted(SETTINGS))}")
        magnitudes = {"scale_walk": scale_walk, "field": field, "noise": noise, "blur": blur, "shared": shared,
                      "walk_memory": walk_memory, "prior_scale": prior_scale, "prior_shift": prior_shift}
        given = {k: v for k, v in magnitudes.items() if v is not None}
        if setting is not None and given:
            raise ValueError(f"oracle: option setting={setting} fixes the error magnitudes; pass error= to scale "
                             f"them, not {', '.join(sorted(given))}")
        base = SETTINGS[setting] if setting is not None else {}
        defaults = {"prior_scale": 0.1, "prior_shift": 0.1}  # the prior's standard deviations (latent units)
        scale_walk, field, noise, blur, shared, walk_memory, prior_scale, prior_shift = (
            given.get(k, base.get(k, defaults.get(k, getattr(BeliefErrors, k, None)))) for k in magnitudes)
        self.setting = setting
        self.errors = BeliefErrors(
            normalise=normalise, scale_walk=_number("scale_walk", scale_walk), field=_number("field", field),
            noise=_number("noise", noise), blur=_number("blur", blur), shared=_number("shared", shared),
            error=_number("error", error), walk_memory=_number("walk_memory", walk_memory), seed=seed)
        if self.errors.shared > 1:
            raise ValueError(f"oracle: option shared must be in [0, 1], got {shared!r}")
        self.prior = AffinePrior(scale_sd=_number("prior_scale", prior_scale, 1e-9),
                                 shift_sd=_number("prior_shift", prior_shift, 1e-9))
        self.match_tolerance = _number("match_tolerance", match_tolerance)
        self.source = None if source is None else str(Path(source).expanduser())
        if self.source is not None and not Path(self.source).exists():
            raise FileNotFoundError(f"oracle: option source {self.source!r}: no such file or folder; expected the "
                                    "input's path (a format with ground-truth depth)")
        self._arrays = None if frames is None else (frames, gt_depth)
        self._inputs: dict[tuple[int, int], _Frames] = {}
        self.version = ORACLE_VERSION
        self.latent_scale = int(latent_scale)
        self.latent_channels = self.latent_scale**2
        self.resolution_multiple = 8  # a multiple of every latent_scale allowed
        self.default_resolution = (96, 128)
        self.schedule = SigmaSchedule(0.002, 80.0, 7.0)  # depthsync-small's (EDM's) schedule

    # ------------------------------------------------------------------ the input
    def _input_at(self, H: int, W: int) -> _Frames:
        """The input read at ``H x W`` as the decode task reads it (pixels equal to the window's)."""
        got = self._inputs.get((H, W))
        if got is not None:
            return got
        from depthsync_tasks.inputs import VideoInput, open_input
        from depthsync_tasks.inputs.base import resize_input

        if self._arrays is not None:
            frames, depth = self._arrays
            vi = resize_input(VideoInput(frames.copy(), None, depth.astype(np.float32), None, "arrays", "arrays", 0.0),
                              (H, W))
            label = "the frames given"
        else:
            vi = open_input(self.source, resolution=(H, W), lazy=True)
            label = self.source
            if vi.gt_depth is None:
                raise ValueError(f"oracle: input {self.source!r} has no ground-truth depth; the oracle needs it "
                                 "(the synthetic walks, 7-Scenes, TUM, the generic folder format with depth/)")
        thumbs = []
        chunks = vi.frames.chunks(64) if hasattr(vi.frames, "chunks") else [(0, np.asarray(vi.frames))]
        for _, chunk in chunks:
            thumbs.extend(_thumb(f) for f in np.asarray(chunk))
        got = _Frames(np.stack(thumbs), vi.gt_depth, label)
        self._inputs[(H, W)] = got
        return got

    def identify(self, rgb: torch.Tensor) -> list[int] | None:
        """Each frame of a window ``[T,3,H,W]`` -> its index in the input; None for a window of
        textureless frames. ``ValueError`` naming the frame when one is no frame of the input."""
        frames = (rgb.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
        thumbs = np.stack([_thumb(f) for f in frames])
        if float(thumbs.std(axis=(1, 2)).max()) < 0.5:
            return None
        inp = self._input_at(int(rgb.shape[2]), int(rgb.shape[3]))
        out = []
        for j, t in enumerate(thumbs):
            dist = np.abs(inp.thumbs - t[None]).mean(axis=(1, 2))
            i = int(np.argmin(dist))
            if float(dist[i]) > self.match_tolerance:
                raise ValueError(f"oracle: frame {j} of the window is no frame of {inp.label} (nearest frame {i}, "
                                 f"mean difference {float(dist[i]):.2f} grey levels > match_tolerance "
                                 f"{self.match_tolerance}); the oracle must be built with the input it runs on "
                                 "(source=)")
            out.append(i)
        return out

    # ------------------------------------------------------------------ protocol
    def encode_condition(self, rgb: torch.Tensor) -> dict[str, Any]:
        """RGB ``[T,3,H,W]`` of the window -> ``{"belief": [T,C,h,w] latent of the belief, "frames": indices}``."""
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"oracle: rgb must be [T,3,H,W], got shape {tuple(rgb.shape)}")
        T, _, H, W = rgb.shape
        m = self.resolution_multiple
        if H % m or W % m:
            raise ValueError(f"oracle: height and width must be multiples of {m}, got {H}x{W}")
        idx = self.identify(rgb)
        if idx is None:
            values = torch.full((T, H, W), 0.5)
        else:
            depth = np.stack([np.asarray(self._input_at(H, W).depth[i], np.float32) for i in idx])
            values = torch.from_numpy(belief(disparity_from_gt(depth), idx, idx[0], self.errors))
        return {"belief": self.encode(values).to(torch.float64), "frames": idx, "T": T, "H": H, "W": W}

    def predict_clean(self, z: torch.Tensor, sigma: float, cond: Any) -> torch.Tensor:
        """``x0_hat = E[a|z] b + E[c|z]`` (exact posterior mean), ``[T,C,h,w]`` like ``z``."""
        b = cond["belief"]
        if tuple(z.shape) != tuple(b.shape):
            raise ValueError(f"oracle: z must be the window's latents {tuple(b.shape)}, got {tuple(z.shape)}")
        if not float(sigma) > 0:
            raise ValueError(f"oracle: sigma must be > 0, got {sigma}")
        return posterior_mean_map(z.detach().to(torch.float64), b, float(sigma), self.prior).to(torch.float32)

    def encode(self, values: torch.Tensor) -> torch.Tensor:
        """Disparity ``[T,H,W]`` in [0,1] -> latents ``[T,s*s,H/s,W/s]`` (pixel unshuffle of ``2 v - 1``)."""
        return encode_values(values, self.latent_scale)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents -> disparity ``[T,H,W]`` (exact inverse of ``encode``)."""
        return decode_latents(latents, self.latent_scale)
