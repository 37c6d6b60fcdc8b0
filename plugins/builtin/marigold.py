"""Marigold (Ke et al., 2024) through diffusers: a depth base model whose frames are denoised
together as one window, and the Marigold normals estimator.

Both load with diffusers' own pipelines (``MarigoldDepthPipeline`` / ``MarigoldNormalsPipeline``
``.from_pretrained``: ``model_index.json``, ``unet/`` ``UNet2DConditionModel`` with 8 input
channels, ``vae/`` ``AutoencoderKL``, ``scheduler/`` ``DDIMScheduler`` (or ``LCMScheduler``),
``text_encoder/`` + ``tokenizer/`` CLIP for the empty-prompt embedding) from a local folder or the
hub cache (``prs-eth/marigold-depth-v1-1``, ``prs-eth/marigold-normals-v1-1`` by default), never
downloading unless ``local_files_only=False``.

Depth (``marigold``): the UNet sees ``cat([rgb latent, noisy depth latent])`` per frame and the
empty-text embedding; a window's frames go through it as one batch, so DepthSync's sampler
(windows, overlap initialisation, scale and geometry guidance, stitching) runs on it unchanged.
Marigold is DDPM-trained (scaled-linear betas, 1000 steps) and sampled with DDIM; the sampler is
Euler in variance-exploding form, so the schedule is converted (``docs/guidance.md``, "Marigold"):
a DDIM timestep ``t`` with ``a = alphas_cumprod[t]`` is the VE noise level
``sigma = sqrt((1 - a) / a)`` and ``z_VE = z_t / sqrt(a) = x0 + sigma * eps``; the Euler step
between two such sigmas is exactly DDIM's deterministic (eta = 0) step. ``predict_clean`` turns
``z_VE`` back into ``z_t = sqrt(a) z_VE``, runs the UNet at ``t`` and converts its epsilon- or
v-prediction to ``x0``. Depth latents: values in ``[0,1]`` -> ``[-1,1]``, 3 channels, VAE mode x
scaling factor; decode: channel mean, ``[-1,1] -> [0,1]``, not clipped (guidance fits scale and
shift to these values). Output: affine-invariant depth (``prediction_type`` ``depth``) or disparity.

Normals (``marigold-normals``): the pipeline's own ``__call__`` (DDIM, ensemble 1), its unit
normals in Marigold's convention (x right, y up, z towards the viewer) converted to the project's
(x right, y down, z forward, facing the camera: ``n . ray < 0``), see :func:`marigold_to_camera`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from depthsync_plugins.builtin.locate import find_weights, folder_digest, library_version, not_found
from depthsync_tasks.protocols import SigmaSchedule

DEPTH_REPO = "prs-eth/marigold-depth-v1-1"
NORMALS_REPO = "prs-eth/marigold-normals-v1-1"
MARIGOLD_VERSION = "1.0"
MARIGOLD_NORMALS_VERSION = "1.0"
LIBRARY = "diffusers"
REQUIRED = ["model_index.json", "unet/config.json", "vae/config.json", "scheduler/scheduler_config.json",
            "text_encoder/config.json", "tokenizer"]


def _bool(v: Any) -> bool:
    return v if isinstance(v, bool) else str(v).lower() in ("1", "true", "yes")


def _dtype(dtype: Any, device: torch.device) -> torch.dtype:
    if isinstance(dtype, str):
        dtype = getattr(torch, {"fp16": "float16", "fp32": "float32", "bf16": "bfloat16"}.get(dtype, dtype))
    return dtype or (torch.float16 if device.type == "cuda" else torch.float32)


def locate(what: str, path: Any, repo: str, local_files_only: bool, flag: str) -> Path:
    tried: list[str] = []
    root = find_weights(what, path, repo, REQUIRED, "path=DIR", local_files_only, tried)
    if root is None:
        raise not_found(what, tried, f"get them with `huggingface-cli download {repo}` (into the hub cache) or pass "
                                     f"{flag} path=DIR (a folder with model_index.json, unet/, vae/, scheduler/, "
                                     "text_encoder/, tokenizer/)")
    return root


def depth_version_for(path: Any = None, repo: str = DEPTH_REPO, local_files_only: Any = True, **_: Any) -> str:
    root = locate("Marigold depth", path, repo, _bool(local_files_only), "--model-option")
    return f"{MARIGOLD_VERSION}+{folder_digest(root)}"


def _quiet() -> None:
    """No loading progress bars (they would add lines around the command line's one-line messages)."""
    from diffusers.utils import logging as dlog
    from transformers.utils import logging as tlog

    dlog.disable_progress_bar()
    tlog.disable_progress_bar()


# ---------------------------------------------------------------------- schedule
@dataclass(frozen=True)
class DDIMSigmaSchedule(SigmaSchedule):
    """A DDPM-trained model's DDIM timesteps as variance-exploding noise levels.

    ``sigmas(n)``: the ``n`` timesteps of diffusers' ``DDIMScheduler.set_timesteps(n)`` with this
    configuration, each as ``sigma = sqrt((1 - a_t) / a_t)``, then 0. ``timestep(sigma)`` is the
    training timestep whose sigma is nearest (exact for the sigmas this schedule gives).
    ``sigma_min`` / ``sigma_max`` are those of timesteps 0 and ``num_train_timesteps - 1``.
    """

    alphas_cumprod: tuple[float, ...] = ()
    scheduler_config: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def from_scheduler(cls, scheduler: Any) -> "DDIMSigmaSchedule":
        a = scheduler.alphas_cumprod.double()
        sig = torch.sqrt((1 - a) / a)
        cfg = tuple(sorted((k, v if not isinstance(v, list) else tuple(v)) for k, v in dict(scheduler.config).items()
                           if not k.startswith("_")))
        return cls(float(sig[0]), float(sig[-1]), 1.0, tuple(float(x) for x in a), cfg)

    def _scheduler(self):
        from diffusers import DDIMScheduler

        return DDIMScheduler.from_config({k: (list(v) if isinstance(v, tuple) else v)
                                          for k, v in self.scheduler_config})

    def timesteps(self, num_steps: int) -> torch.Tensor:
        sched = self._scheduler()
        sched.set_timesteps(int(num_steps))
        return sched.timesteps

    def sigmas(self, num_steps: int) -> torch.Tensor:
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        a = torch.tensor(self.alphas_cumprod, dtype=torch.float64)
        t = self.timesteps(num_steps).long()
        return torch.cat([torch.sqrt((1 - a[t]) / a[t]), torch.zeros(1, dtype=torch.float64)])

    def timestep(self, sigma: float) -> int:
        a = torch.tensor(self.alphas_cumprod, dtype=torch.float64)
        table = torch.log(torch.sqrt((1 - a) / a))
        return int(torch.argmin((table - math.log(max(float(sigma), 1e-12))).abs()))


# ---------------------------------------------------------------------- shared pieces
def empty_text_embedding(tokenizer: Any, text_encoder: Any) -> torch.Tensor:
    """The pipeline's conditioning: the CLIP text embedding of the empty prompt ``[1,L,D]``."""
    ids = tokenizer("", padding="do_not_pad", max_length=tokenizer.model_max_length, truncation=True,
                    return_tensors="pt").input_ids
    with torch.no_grad():
        return text_encoder(ids.to(text_encoder.device))[0]


@dataclass
class MarigoldCondition:
    """``rgb_latents [T,C,h,w]`` (VAE mode x scaling factor), ``text [1,L,D]`` (empty prompt)."""

    rgb_latents: torch.Tensor
    text: torch.Tensor


class MarigoldDepthModel:
    """``marigold``: a :class:`~depthsync_tasks.protocols.BaseDepthModel` from Marigold's components.

    Args:
        pipe: a loaded ``MarigoldDepthPipeline``. device / dtype: where the networks run.
        batch_size: frames per UNet / VAE call. default_resolution: processing ``(H, W)``.
    """

    name = "marigold"
    version = MARIGOLD_VERSION

    def __init__(self, pipe: Any, device=None, dtype=None, batch_size: int = 8,
                 default_resolution: tuple[int, int] | None = None):
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.dtype = _dtype(dtype, self.device)
        self.unet, self.vae = pipe.unet, pipe.vae
        for m in (self.unet, self.vae, pipe.text_encoder):
            m.eval().requires_grad_(False).to(self.device, self.dtype)
        self.prediction_type = str(pipe.scheduler.config.prediction_type)
        if self.prediction_type not in ("epsilon", "v_prediction", "sample"):
            raise ValueError(f"marigold: unsupported scheduler prediction_type {self.prediction_type!r}")
        self.schedule = DDIMSigmaSchedule.from_scheduler(pipe.scheduler)
        self.text = empty_text_embedding(pipe.tokenizer, pipe.text_encoder).to(self.device, self.dtype)
        cfg = pipe.config
        self.output_space = "disparity" if cfg.get("prediction_type") == "disparity" else "depth"
        scale_inv, shift_inv = bool(cfg.get("scale_invariant", True)), bool(cfg.get("shift_invariant", True))
        self.invariance = "affine" if shift_inv else ("scale" if scale_inv else "metric")
        self.default_denoising_steps = cfg.get("default_denoising_steps")
        self.latent_channels = int(self.vae.config.latent_channels)
        self.latent_scale = 2 ** (len(self.vae.config.block_out_channels) - 1)
        if self.unet.config.in_channels != 2 * self.latent_channels:
            raise ValueError(f"marigold: unet must take {2 * self.latent_channels} input channels, "
                             f"got {self.unet.config.in_channels}")
        self.resolution_multiple = self.latent_scale * 2 ** (len(self.unet.config.block_out_channels) - 1)
        res = int(cfg.get("default_processing_resolution") or 768)
        self.default_resolution = tuple(default_resolution or (res * 3 // 4 // self.resolution_multiple
                                                              * self.resolution_multiple, res))
        self.scaling_factor = float(self.vae.config.scaling_factor)
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise ValueError(f"marigold: batch_size must be >= 1, got {batch_size}")

    def _chunks(self, x: torch.Tensor):
        return (x[i:i + self.batch_size] for i in range(0, len(x), self.batch_size))

    @torch.no_grad()
    def encode_condition(self, rgb: torch.Tensor) -> MarigoldCondition:
        x = rgb.to(self.device, torch.float32) * 2.0 - 1.0  # [T,3,H,W] in [-1,1]
        lat = torch.cat([self.vae.encode(c.to(self.dtype)).latent_dist.mode() for c in self._chunks(x)])
        return MarigoldCondition(rgb_latents=lat.float() * self.scaling_factor, text=self.text)

    @torch.no_grad()
    def predict_clean(self, z: torch.Tensor, sigma: float, cond: MarigoldCondition) -> torch.Tensor:
        """VE ``z [T,C,h,w]`` at ``sigma`` -> ``x0``: ``z_t = sqrt(a) z``, the UNet at the timestep
        of ``sigma``, epsilon / v / sample prediction -> ``x0``."""
        sigma = float(sigma)
        a = 1.0 / (1.0 + sigma * sigma)
        sa, s1a = math.sqrt(a), math.sqrt(1.0 - a)
        t = self.schedule.timestep(sigma)
        zt = z.to(self.device, torch.float32) * sa
        outs = []
        for i in range(0, len(zt), self.batch_size):
            zc, rc = zt[i:i + self.batch_size], cond.rgb_latents[i:i + self.batch_size].to(zt)
            inp = torch.cat([rc, zc], dim=1).to(self.dtype)  # Marigold: [rgb latent, depth latent]
            text = cond.text.expand(len(zc), -1, -1)
            outs.append(self.unet(inp, t, encoder_hidden_states=text, return_dict=False)[0].float())
        out = torch.cat(outs)
        if self.prediction_type == "epsilon":
            x0 = (zt - s1a * out) / sa
        elif self.prediction_type == "v_prediction":
            x0 = sa * zt - s1a * out
        else:
            x0 = out
        return x0.to(z.device)

    @torch.no_grad()
    def encode(self, values: torch.Tensor) -> torch.Tensor:
        if values.ndim != 3:
            raise ValueError(f"values must be [T,H,W], got {tuple(values.shape)}")
        x = (values.to(self.device, torch.float32) * 2.0 - 1.0)[:, None].expand(-1, 3, -1, -1)
        lat = torch.cat([self.vae.encode(c.to(self.dtype)).latent_dist.mode() for c in self._chunks(x)])
        return (lat.float() * self.scaling_factor).to(values.device)

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        if latents.ndim != 4 or latents.shape[1] != self.latent_channels:
            raise ValueError(f"latents must be [T,{self.latent_channels},h,w], got {tuple(latents.shape)}")
        lat = latents.to(self.device, torch.float32) / self.scaling_factor
        img = torch.cat([self.vae.decode(c.to(self.dtype), return_dict=False)[0].float() for c in self._chunks(lat)])
        return ((img.mean(dim=1) + 1.0) / 2.0).to(latents.device)

    @classmethod
    def from_pretrained(cls, path: Any = None, repo: str = DEPTH_REPO, local_files_only: Any = True, device=None,
                        dtype=None, batch_size: Any = 8, default_resolution: Any = None) -> "MarigoldDepthModel":
        """Load ``MarigoldDepthPipeline`` from ``path`` or the hub cache of ``repo``.

        Raises:
            WeightsNotFoundError: one line naming every path tried and how to get the weights.
        """
        from diffusers import MarigoldDepthPipeline

        root = locate("Marigold depth", path, repo, _bool(local_files_only), "--model-option")
        dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        dt = _dtype(dtype, dev)
        _quiet()
        pipe = MarigoldDepthPipeline.from_pretrained(root, local_files_only=True, torch_dtype=dt)
        if isinstance(default_resolution, str):
            default_resolution = tuple(int(v) for v in default_resolution.lower().split("x"))
        out = cls(pipe, device=dev, dtype=dt, batch_size=int(batch_size), default_resolution=default_resolution)
        out.version = f"{MARIGOLD_VERSION}+{folder_digest(root)}"  # = the registration's version_for
        return out


# ---------------------------------------------------------------------- normals
def marigold_to_camera(normals: torch.Tensor, K: Any = None) -> torch.Tensor:
    """Marigold normals ``[T,3,H,W]`` (x right, y up, z towards the viewer) -> the project's camera
    axes (x right, y down, z forward), flipped where needed to face the camera (``n . ray < 0``
    with the rays of ``K``, default ``geometry.default_intrinsics``), unit length."""
    from depthsync_tasks.geometry import default_intrinsics

    T, _, H, W = normals.shape
    n = torch.stack([normals[:, 0], -normals[:, 1], -normals[:, 2]], dim=1).float()
    K = torch.as_tensor(default_intrinsics(H, W) if K is None else K, dtype=torch.float32)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    ray = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)])  # [3,H,W]
    facing = (n * ray.to(n)).sum(1, keepdim=True)
    n = torch.where(facing > 0, -n, n)
    return n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)


def normals_version_for(path: Any = None, repo: str = NORMALS_REPO, local_files_only: Any = True, **_: Any) -> str:
    root = locate("Marigold normals", path, repo, _bool(local_files_only), "--normals-option")
    return f"{MARIGOLD_NORMALS_VERSION}+{folder_digest(root)}"


class MarigoldNormals:
    """``marigold-normals``: :class:`~depthsync_tasks.protocols.NormalEstimator` running diffusers'
    ``MarigoldNormalsPipeline`` (its default steps and processing resolution unless given; ensemble
    size 1; seeded) per chunk of frames, output converted by :func:`marigold_to_camera`."""

    name = "marigold-normals"
    version = MARIGOLD_NORMALS_VERSION

    def __init__(self, pipe: Any, num_inference_steps: int | None = None, processing_resolution: int | None = None,
                 chunk: int = 8, seed: int = 0):
        self.pipe = pipe
        self.num_inference_steps = None if num_inference_steps is None else int(num_inference_steps)
        self.processing_resolution = None if processing_resolution is None else int(processing_resolution)
        self.chunk, self.seed = int(chunk), int(seed)

    @torch.no_grad()
    def estimate(self, rgb: torch.Tensor) -> torch.Tensor:
        dev = self.pipe.unet.device
        out = []
        for i in range(0, len(rgb), self.chunk):
            g = torch.Generator(device="cpu").manual_seed(self.seed + i)
            res = self.pipe(rgb[i:i + self.chunk].to(dev, torch.float32).clamp(0, 1),
                            num_inference_steps=self.num_inference_steps, ensemble_size=1,
                            processing_resolution=self.processing_resolution, match_input_resolution=True,
                            generator=g, output_type="pt")
            out.append(res.prediction.float().cpu())  # [t,3,H,W] unit, Marigold convention
        return marigold_to_camera(torch.cat(out))

    @classmethod
    def from_pretrained(cls, path: Any = None, repo: str = NORMALS_REPO, local_files_only: Any = True, device=None,
                        dtype=None, num_inference_steps: Any = None, processing_resolution: Any = None,
                        chunk: Any = 8, seed: Any = 0) -> "MarigoldNormals":
        from diffusers import MarigoldNormalsPipeline

        root = locate("Marigold normals", path, repo, _bool(local_files_only), "--normals-option")
        dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        dt = _dtype(dtype, dev)
        _quiet()
        pipe = MarigoldNormalsPipeline.from_pretrained(root, local_files_only=True, torch_dtype=dt).to(dev)
        pipe.set_progress_bar_config(disable=True)
        out = cls(pipe, num_inference_steps, processing_resolution, int(chunk), int(seed))
        out.version = f"{MARIGOLD_NORMALS_VERSION}+{folder_digest(root)}"  # = the registration's version_for
        return out


# ---------------------------------------------------------------------- toy models (tests)
TOY_SCHEDULER = {"num_train_timesteps": 1000, "beta_start": 0.00085, "beta_end": 0.012,
                 "beta_schedule": "scaled_linear", "clip_sample": False, "set_alpha_to_one": False, "steps_offset": 1,
                 "timestep_spacing": "trailing", "rescale_betas_zero_snr": False}


def _toy_tokenizer(folder: Path):
    from transformers import CLIPTokenizer

    folder.mkdir(parents=True, exist_ok=True)
    import json

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1, "a</w>": 2, "b</w>": 3}
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=8)


def save_toy(root: str | Path, kind: str = "depth", seed: int = 0, prediction_type: str = "v_prediction") -> Path:
    """A Marigold pipeline at toy size with seeded weights (UNet 2 levels 32/64 channels, VAE x8
    with 4 latent channels, 1-layer CLIP text encoder 32 wide, DDIM trailing) saved with
    ``save_pretrained`` in the hub layout of ``prs-eth/marigold-{depth,normals}-v1-1``."""
    from diffusers import (AutoencoderKL, DDIMScheduler, MarigoldDepthPipeline, MarigoldNormalsPipeline,
                           UNet2DConditionModel)
    from transformers import CLIPTextConfig, CLIPTextModel

    root = Path(root)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        unet = UNet2DConditionModel(sample_size=8, in_channels=8, out_channels=4, layers_per_block=1,
                                    block_out_channels=(32, 64),
                                    down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                                    up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"), cross_attention_dim=32,
                                    attention_head_dim=8, norm_num_groups=8)
        vae = AutoencoderKL(in_channels=3, out_channels=3, block_out_channels=(16, 16, 16, 16), latent_channels=4,
                            down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
                            layers_per_block=1, norm_num_groups=8, sample_size=64)
        text = CLIPTextModel(CLIPTextConfig(vocab_size=4, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                                            num_attention_heads=2, max_position_embeddings=8, bos_token_id=0,
                                            eos_token_id=1, pad_token_id=1))
        with torch.no_grad():  # decoded depth around 0.75 +- 0.3, positive as a trained Marigold's
            vae.decoder.conv_out.bias.add_(1.0)
    tok = _toy_tokenizer(root / "_tok_src")
    sched = DDIMScheduler(**TOY_SCHEDULER, prediction_type=prediction_type)
    common = dict(unet=unet, vae=vae, scheduler=sched, text_encoder=text, tokenizer=tok, default_denoising_steps=4,
                  default_processing_resolution=64)
    if kind == "depth":
        pipe = MarigoldDepthPipeline(prediction_type="depth", scale_invariant=True, shift_invariant=True, **common)
    else:
        pipe = MarigoldNormalsPipeline(prediction_type="normals", use_full_z_range=True, **common)
    pipe.save_pretrained(root)
    import shutil

    shutil.rmtree(root / "_tok_src")
    return root


LIBRARY_VERSION = library_version(LIBRARY)
