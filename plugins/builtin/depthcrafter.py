"""DepthCrafter (Hu et al., 2024) through diffusers, and the DepthCrafter-family logic it shares
with the toy model of :mod:`depthsync_plugins.builtin.svd`.

DepthCrafter is SVD-xt fine-tuned for depth:

* the UNet (``tencent/DepthCrafter``, subfolder ``unet``) is diffusers'
  ``UNetSpatioTemporalConditionModel`` with one change, reproduced by
  :class:`DepthCrafterUNet`: ``encoder_hidden_states`` are per-frame CLIP image embeddings
  ``[B,F,D]`` fed to frame ``f`` as ``[B*F,1,D]`` (SVD repeats one embedding ``[B,1,D]`` per video);
* its input is the noisy depth latents, scaled by ``c_in``, concatenated on the channel axis with
  the (unscaled, ``latent_dist.mode()``) VAE latents of the RGB frames: ``[B,F,2C,h,w]``;
* it predicts ``v`` with SVD-xt's Euler scheduler (``v_prediction``, continuous timesteps, Karras
  sigmas in ``[0.002, 700]``): ``c_in = 1/sqrt(sigma^2+1)``, ``c_noise = 0.25 log sigma``,
  ``x0 = z/(sigma^2+1) - v*sigma/sqrt(sigma^2+1)``;
* added time ids ``[B,3] = (fps 7, motion bucket 127, noise_aug_strength)``;
* depth latents: disparity in ``[0,1]`` replicated to 3 channels, mapped to ``[-1,1]``, VAE encoded
  (mode) and multiplied by the VAE's ``scaling_factor``; decoding divides by it, runs SVD's
  temporal decoder with ``num_frames`` per chunk, averages the 3 channels and maps back to
  ``[0,1]``. Unlike DepthCrafter's ``postprocess_video`` we do not clip to ``[0,1]`` (guidance fits
  scale and shift to these values; clipping would bias the fit); output is affine-invariant
  disparity.

Weights come from local folders or the Hugging Face hub cache; this module never downloads unless
``local_files_only=False`` is passed.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import torch
from depthsync_plugins.builtin.versions import DEPTHCRAFTER_VERSION  # noqa: E402,F401
from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel
from diffusers.models.unets.unet_spatio_temporal_condition import UNetSpatioTemporalConditionOutput

from depthsync_plugins.builtin.locate import WeightsNotFoundError as _WeightsNotFoundError
from depthsync_tasks.protocols import SigmaSchedule

UNET_REPO = "tencent/DepthCrafter"
SVD_REPO = "stabilityai/stable-video-diffusion-img2vid-xt"
#: SVD's micro-conditioning as DepthCrafter passes it
FPS_ID = 7
MOTION_BUCKET_ID = 127


class WeightsNotFoundError(_WeightsNotFoundError):
    """DepthCrafter / SVD-xt weights are not where they were looked for; the message lists every
    path tried and how to obtain them (a ``FileNotFoundError``: the command line reports it in one
    line, exit status 2)."""


# ---------------------------------------------------------------------- the UNet
class DepthCrafterUNet(UNetSpatioTemporalConditionModel):
    """``UNetSpatioTemporalConditionModel`` with per-frame image embeddings (DepthCrafter's UNet).

    ``forward(sample [B,F,Cin,h,w], timestep, encoder_hidden_states [B,F,D], added_time_ids [B,3])``
    -> ``[B,F,Cout,h,w]``. Everything but the embedding layout follows diffusers' forward.
    """

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor | float | int,
        encoder_hidden_states: torch.Tensor,
        added_time_ids: torch.Tensor,
        return_dict: bool = True,
    ) -> UNetSpatioTemporalConditionOutput | tuple[torch.Tensor]:
        batch_size, num_frames = sample.shape[:2]
        if encoder_hidden_states.shape[:2] != (batch_size, num_frames):
            raise ValueError(
                f"encoder_hidden_states must be per frame [B,F,D] = [{batch_size},{num_frames},D], "
                f"got {tuple(encoder_hidden_states.shape)}"
            )
        up_factor = 2**self.num_upsamplers
        forward_upsample_size = any(s % up_factor != 0 for s in sample.shape[-2:])
        upsample_size = None

        # 1. time: [B] -> emb [B, E], plus the added time ids
        timesteps = timestep
        if not torch.is_tensor(timesteps):
            timesteps = torch.tensor([timesteps], dtype=torch.float32, device=sample.device)
        elif timesteps.ndim == 0:
            timesteps = timesteps[None].to(sample.device)
        timesteps = timesteps.expand(batch_size)
        t_emb = self.time_proj(timesteps).to(dtype=self.conv_in.weight.dtype)
        emb = self.time_embedding(t_emb)  # [B,E]
        time_embeds = self.add_time_proj(added_time_ids.flatten()).reshape(batch_size, -1).to(emb.dtype)
        emb = emb + self.add_embedding(time_embeds)  # [B,E]

        # flatten frames: sample [B*F,Cin,h,w], emb [B*F,E], per-frame embeddings [B*F,1,D]
        sample = sample.flatten(0, 1).to(dtype=self.conv_in.weight.dtype)
        emb = emb.repeat_interleave(num_frames, dim=0)
        encoder_hidden_states = encoder_hidden_states.flatten(0, 1).unsqueeze(1).to(emb.dtype)

        # 2. pre-process
        sample = self.conv_in(sample)
        image_only_indicator = torch.zeros(batch_size, num_frames, dtype=sample.dtype, device=sample.device)

        # 3. down
        res_stack = (sample,)
        for block in self.down_blocks:
            kwargs = dict(hidden_states=sample, temb=emb, image_only_indicator=image_only_indicator)
            if getattr(block, "has_cross_attention", False):
                kwargs["encoder_hidden_states"] = encoder_hidden_states
            sample, res = block(**kwargs)
            res_stack += res

        # 4. mid
        sample = self.mid_block(
            hidden_states=sample,
            temb=emb,
            encoder_hidden_states=encoder_hidden_states,
            image_only_indicator=image_only_indicator,
        )

        # 5. up
        for i, block in enumerate(self.up_blocks):
            res = res_stack[-len(block.resnets) :]
            res_stack = res_stack[: -len(block.resnets)]
            if i < len(self.up_blocks) - 1 and forward_upsample_size:
                upsample_size = res_stack[-1].shape[2:]
            kwargs = dict(
                hidden_states=sample,
                temb=emb,
                res_hidden_states_tuple=res,
                upsample_size=upsample_size,
                image_only_indicator=image_only_indicator,
            )
            if getattr(block, "has_cross_attention", False):
                kwargs["encoder_hidden_states"] = encoder_hidden_states
            sample = block(**kwargs)

        # 6. post-process, back to [B,F,Cout,h,w]
        sample = self.conv_out(self.conv_act(self.conv_norm_out(sample)))
        sample = sample.reshape(batch_size, num_frames, *sample.shape[1:])
        if not return_dict:
            return (sample,)
        return UNetSpatioTemporalConditionOutput(sample=sample)


# ---------------------------------------------------------------------- preconditioning
def precondition(sigma: float) -> tuple[float, float, float, float]:
    """SVD-xt's v-prediction preconditioning at VE noise level ``sigma``:
    ``(c_in, c_noise, c_skip, c_out)`` with ``x0 = c_skip * z + c_out * v``."""
    s2 = sigma * sigma + 1.0
    return 1.0 / math.sqrt(s2), 0.25 * math.log(sigma), 1.0 / s2, -sigma / math.sqrt(s2)


@dataclass
class DepthCrafterCondition:
    """Conditioning of one window: ``rgb_latents [T,C,h,w]`` (unscaled VAE mode),
    ``embeddings [T,D]`` (per-frame CLIP image embeddings), ``added_time_ids [1,3]``."""

    rgb_latents: torch.Tensor
    embeddings: torch.Tensor
    added_time_ids: torch.Tensor


class DepthCrafterFamilyModel:
    """A :class:`~depthsync_tasks.protocols.BaseDepthModel` from DepthCrafter's components.

    Args:
        unet: :class:`DepthCrafterUNet`. vae: ``AutoencoderKLTemporalDecoder``.
        image_encoder: ``CLIPVisionModelWithProjection``; ``image_mean`` / ``image_std``: the
            feature extractor's normalisation (DepthCrafter resizes to the encoder's image size
            with antialiasing and only normalises).
        schedule: Karras sigmas of the scheduler. device / dtype: where the networks run.
        cpu_offload: keep networks on the CPU and move each to ``device`` only while it runs.
        decode_chunk_size: frames per VAE encode/decode call (and per CLIP call).
        noise_aug_strength: DepthCrafter's noise on the RGB frames before VAE encoding, also
            passed in the added time ids; the noise is drawn from ``seed`` so the condition of a
            given window is reproducible.
        guidance_scale: classifier-free guidance (1.0 = off; the paper's 5-step setting).
    """

    output_space = "disparity"
    invariance = "affine"

    def __init__(
        self,
        unet: DepthCrafterUNet,
        vae: AutoencoderKLTemporalDecoder,
        image_encoder: Any,
        image_mean: list[float],
        image_std: list[float],
        schedule: SigmaSchedule,
        default_resolution: tuple[int, int],
        device: str | torch.device | None = None,
        dtype: torch.dtype | None = None,
        cpu_offload: bool = False,
        decode_chunk_size: int = 8,
        noise_aug_strength: float = 0.0,
        guidance_scale: float = 1.0,
        seed: int = 0,
    ):
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.dtype = dtype or (torch.float16 if self.device.type == "cuda" else torch.float32)
        if decode_chunk_size < 1:
            raise ValueError(f"decode_chunk_size must be >= 1, got {decode_chunk_size}")
        self.unet, self.vae, self.image_encoder = unet, vae, image_encoder
        self.cpu_offload = bool(cpu_offload)
        for m in (unet, vae, image_encoder):
            m.eval().requires_grad_(False)
            if next(m.parameters()).dtype != self.dtype:
                m.to(dtype=self.dtype)
            m.to(device="cpu" if self.cpu_offload else self.device)
        self.image_mean = torch.tensor(image_mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.image_std = torch.tensor(image_std, dtype=torch.float32).view(1, 3, 1, 1)
        self.schedule = schedule
        self.latent_channels = int(vae.config.latent_channels)
        self.latent_scale = 2 ** (len(vae.config.block_out_channels) - 1)
        if unet.config.in_channels != 2 * self.latent_channels or unet.config.out_channels != self.latent_channels:
            raise ValueError(
                f"unet must take 2*latent_channels = {2 * self.latent_channels} input channels and give "
                f"{self.latent_channels}, got {unet.config.in_channels} -> {unet.config.out_channels}"
            )
        # the UNet halves the latent size once per down block except the last
        self.resolution_multiple = self.latent_scale * 2 ** (len(unet.config.block_out_channels) - 1)
        self.default_resolution = tuple(default_resolution)
        self.decode_chunk_size = int(decode_chunk_size)
        self.noise_aug_strength = float(noise_aug_strength)
        self.guidance_scale = float(guidance_scale)
        self.seed = int(seed)
        self.scaling_factor = float(vae.config.scaling_factor)
        self.clip_size = int(image_encoder.config.image_size)

    # -------------------------------------------------------------- devices
    @contextlib.contextmanager
    def _on_device(self, module: torch.nn.Module) -> Iterator[torch.nn.Module]:
        if not self.cpu_offload:
            yield module
            return
        module.to(self.device)
        try:
            yield module
        finally:
            module.to("cpu")

    # -------------------------------------------------------------- protocol
    @torch.no_grad()
    def encode_condition(self, rgb: torch.Tensor) -> DepthCrafterCondition:
        """RGB ``[T,3,H,W]`` in ``[0,1]`` -> :class:`DepthCrafterCondition` (DepthCrafter's
        ``encode_video`` and ``encode_vae_video``)."""
        from diffusers.pipelines.stable_video_diffusion.pipeline_stable_video_diffusion import (
            _resize_with_antialiasing,
        )

        video = rgb.to(self.device, torch.float32) * 2.0 - 1.0  # [T,3,H,W] in [-1,1]
        n = self.decode_chunk_size
        # per-frame CLIP image embeddings [T,D]
        pix = _resize_with_antialiasing(video, (self.clip_size, self.clip_size))
        pix = ((pix + 1.0) / 2.0 - self.image_mean.to(pix)) / self.image_std.to(pix)  # [T,3,S,S]
        with self._on_device(self.image_encoder) as enc:
            emb = torch.cat([enc(pix[i : i + n].to(self.dtype)).image_embeds for i in range(0, len(pix), n)])
        # noise augmentation, then VAE latents of the RGB frames [T,C,h,w] (not scaled)
        if self.noise_aug_strength > 0:
            g = torch.Generator(device="cpu").manual_seed(self.seed)
            video = video + self.noise_aug_strength * torch.randn(video.shape, generator=g).to(video)
        with self._on_device(self.vae) as vae:
            lat = torch.cat(
                [vae.encode(video[i : i + n].to(self.dtype)).latent_dist.mode() for i in range(0, len(video), n)]
            )
        ids = torch.tensor([[FPS_ID, MOTION_BUCKET_ID, self.noise_aug_strength]], dtype=self.dtype, device=self.device)
        return DepthCrafterCondition(rgb_latents=lat, embeddings=emb, added_time_ids=ids)

    @torch.no_grad()
    def predict_clean(self, z: torch.Tensor, sigma: float, cond: DepthCrafterCondition) -> torch.Tensor:
        """``z [T,C,h,w]`` at ``sigma`` -> ``x0_hat [T,C,h,w]`` (v-prediction, see :func:`precondition`)."""
        c_in, c_noise, c_skip, c_out = precondition(float(sigma))
        zd = z.to(self.device, torch.float32)
        inp = torch.cat([zd * c_in, cond.rgb_latents.float()], dim=1)[None]  # [1,T,2C,h,w]
        t = torch.tensor([c_noise], dtype=torch.float32, device=self.device)
        with self._on_device(self.unet) as unet:
            v = unet(inp.to(self.dtype), t, cond.embeddings[None], cond.added_time_ids, return_dict=False)[0]
            if self.guidance_scale != 1.0:  # DepthCrafter's CFG: no RGB latents, zero embeddings
                unc = torch.cat([zd * c_in, torch.zeros_like(zd)], dim=1)[None]
                v_unc = unet(
                    unc.to(self.dtype), t, torch.zeros_like(cond.embeddings[None]), cond.added_time_ids,
                    return_dict=False
                )[0]
                v = v_unc + self.guidance_scale * (v - v_unc)
        x0 = c_skip * zd + c_out * v[0].float()  # [T,C,h,w]
        return x0.to(z.device)

    @torch.no_grad()
    def encode(self, values: torch.Tensor) -> torch.Tensor:
        """Disparity ``[T,H,W]`` in ``[0,1]`` -> latents ``[T,C,h,w]`` (x scaling_factor)."""
        if values.ndim != 3:
            raise ValueError(f"values must be [T,H,W], got {tuple(values.shape)}")
        x = (values.to(self.device, torch.float32) * 2.0 - 1.0)[:, None].expand(-1, 3, -1, -1)  # [T,3,H,W]
        n = self.decode_chunk_size
        with self._on_device(self.vae) as vae:
            lat = torch.cat([vae.encode(x[i : i + n].to(self.dtype)).latent_dist.mode() for i in range(0, len(x), n)])
        return (lat.float() * self.scaling_factor).to(values.device)

    @torch.no_grad()
    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents ``[T,C,h,w]`` -> disparity ``[T,H,W]``: temporal VAE decode in chunks of
        ``decode_chunk_size`` frames, mean over the 3 channels, ``[-1,1] -> [0,1]`` (not clipped)."""
        if latents.ndim != 4 or latents.shape[1] != self.latent_channels:
            raise ValueError(f"latents must be [T,{self.latent_channels},h,w], got {tuple(latents.shape)}")
        lat = latents.to(self.device, torch.float32) / self.scaling_factor
        n = self.decode_chunk_size
        with self._on_device(self.vae) as vae:
            frames = torch.cat(
                [
                    vae.decode(lat[i : i + n].to(self.dtype), num_frames=len(lat[i : i + n])).sample.float()
                    for i in range(0, len(lat), n)
                ]
            )  # [T,3,H,W]
        return ((frames.mean(dim=1) + 1.0) / 2.0).to(latents.device)  # [T,H,W]


# ---------------------------------------------------------------------- loading
def _hub_snapshot(repo: str, local_files_only: bool, tried: list[str]) -> Path | None:
    from huggingface_hub import constants, snapshot_download

    tried.append(f"hub cache {os.path.join(constants.HF_HUB_CACHE, 'models--' + repo.replace('/', '--'))} ({repo})")
    try:
        return Path(snapshot_download(repo, local_files_only=local_files_only))
    except Exception:  # noqa: BLE001 - any failure means "not available"; reported with every path tried
        return None


def _find(path: str | os.PathLike | None, repo: str, required: list[str], local_files_only: bool, tried: list[str]):
    """The folder holding ``required`` subfolders: ``path`` if given, else the hub snapshot."""
    root = Path(path).expanduser() if path is not None else _hub_snapshot(repo, local_files_only, tried)
    if path is not None:
        tried.append(str(root))
    if root is None:
        return None
    names = ("config.json", "preprocessor_config.json", "scheduler_config.json")
    missing = [r for r in required if not any((root / r / name).is_file() for name in names)]
    if missing:
        tried[-1] += f" (missing {', '.join(r + '/' for r in missing)})"
        return None
    return root


def weights_variant(folder: Path, dtype: torch.dtype) -> str | None:
    """``"fp16"`` when loading half precision and the folder has fp16 weight files."""
    if dtype == torch.float16 and any(".fp16." in p.name for p in folder.iterdir()):
        return "fp16"
    return None


def locate_weights(unet_path: str | os.PathLike | None = None, svd_path: str | os.PathLike | None = None,
                   local_files_only: bool = True) -> tuple[Path, Path]:
    """The DepthCrafter UNet folder and the SVD-xt folder (local folders or the hub cache), found
    without loading anything; raises :class:`WeightsNotFoundError` naming every path tried."""
    tried: list[str] = []
    if unet_path is not None and (Path(unet_path) / "config.json").is_file():
        unet_root, unet_sub = Path(unet_path), None
        tried.append(str(unet_path))
    else:
        unet_root, unet_sub = _find(unet_path, UNET_REPO, ["unet"], local_files_only, tried), "unet"
    svd_root = _find(svd_path, SVD_REPO, ["vae", "image_encoder", "feature_extractor", "scheduler"], local_files_only,
                     tried)
    if unet_root is None or svd_root is None:
        raise WeightsNotFoundError(
            "DepthCrafter weights not found. Tried:\n  - "
            + "\n  - ".join(tried)
            + "\nObtain them with\n"
            f"  huggingface-cli download {UNET_REPO}\n"
            f"  huggingface-cli download {SVD_REPO}\n"
            "(into the hub cache), or pass local folders: --model-option unet_path=DIR (holding unet/) "
            "and --model-option svd_path=DIR (holding vae/, image_encoder/, feature_extractor/, scheduler/)."
        )
    return (unet_root / unet_sub if unet_sub else unet_root), svd_root


def version_for(unet_path: str | os.PathLike | None = None, svd_path: str | os.PathLike | None = None,
                local_files_only: bool = True, **_: object) -> str:
    """The registered version, after checking that the weights the options name can be found (so a
    run without them stops before any flow starts, in one line)."""
    locate_weights(unet_path, svd_path, local_files_only)
    return DEPTHCRAFTER_VERSION


class DepthCrafterModel(DepthCrafterFamilyModel):
    """DepthCrafter (``tencent/DepthCrafter`` UNet + SVD-xt VAE, CLIP image encoder, scheduler)."""

    name = "depthcrafter"
    version = DEPTHCRAFTER_VERSION

    @classmethod
    def from_pretrained(
        cls,
        unet_path: str | os.PathLike | None = None,
        svd_path: str | os.PathLike | None = None,
        local_files_only: bool = True,
        device: str | torch.device | None = None,
        dtype: torch.dtype | str | None = None,
        cpu_offload: bool = False,
        decode_chunk_size: int = 8,
        noise_aug_strength: float = 0.02,
        guidance_scale: float = 1.0,
        default_resolution: tuple[int, int] = (448, 640),
    ) -> "DepthCrafterModel":
        """Load the weights.

        Args:
            unet_path: folder with ``unet/`` (a copy of ``tencent/DepthCrafter``) or the ``unet``
                folder itself; ``None``: the hub cache.
            svd_path: folder with ``vae/``, ``image_encoder/``, ``feature_extractor/``,
                ``scheduler/`` (a copy of ``stabilityai/stable-video-diffusion-img2vid-xt``);
                ``None``: the hub cache.
            local_files_only: never download (the default; machines here have no hub access).
            device: default CUDA when available. dtype: default fp16 on CUDA, fp32 on CPU.
            cpu_offload: model CPU offload (one network on the GPU at a time).
            decode_chunk_size: frames per VAE / CLIP call (DepthCrafter: 8).
            noise_aug_strength: 0.02, the default of DepthCrafter's pipeline (its ``run.py`` does
                not change it); 0 keeps the condition noise-free.
            guidance_scale: classifier-free guidance; 1.0 (off) as in the paper's 5-step runs.
        Raises:
            WeightsNotFoundError: listing every path tried and how to obtain the weights.
        """
        from transformers import CLIPVisionModelWithProjection

        if isinstance(dtype, str):
            names = {"fp16": "float16", "fp32": "float32", "bf16": "bfloat16"}
            dtype = getattr(torch, names.get(dtype, dtype))
        dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        dtype = dtype or (torch.float16 if dev.type == "cuda" else torch.float32)
        unet_dir, svd_root = locate_weights(unet_path, svd_path, local_files_only)
        unet = DepthCrafterUNet.from_pretrained(unet_dir, torch_dtype=dtype, variant=weights_variant(unet_dir, dtype))
        vae = AutoencoderKLTemporalDecoder.from_pretrained(
            svd_root / "vae", torch_dtype=dtype, variant=weights_variant(svd_root / "vae", dtype)
        )
        enc = CLIPVisionModelWithProjection.from_pretrained(
            svd_root / "image_encoder", torch_dtype=dtype, variant=weights_variant(svd_root / "image_encoder", dtype)
        )
        fe = json.loads((svd_root / "feature_extractor" / "preprocessor_config.json").read_text())
        sched = json.loads((svd_root / "scheduler" / "scheduler_config.json").read_text())
        if sched.get("prediction_type", "v_prediction") != "v_prediction":
            raise ValueError(f"scheduler at {svd_root / 'scheduler'} must use v_prediction, "
                             f"got {sched.get('prediction_type')!r}")
        schedule = SigmaSchedule(float(sched.get("sigma_min", 0.002)), float(sched.get("sigma_max", 700.0)), 7.0)
        return cls(
            unet,
            vae,
            enc,
            fe["image_mean"],
            fe["image_std"],
            schedule,
            default_resolution=default_resolution,
            device=dev,
            dtype=dtype,
            cpu_offload=cpu_offload,
            decode_chunk_size=decode_chunk_size,
            noise_aug_strength=noise_aug_strength,
            guidance_scale=guidance_scale,
        )
