"""Toy SVD-family video depth model: DepthCrafter's real code path at toy size, for tests.

The networks are the real diffusers / transformers classes built from small configurations with
seeded random weights: :class:`~depthsync_plugins.builtin.depthcrafter.DepthCrafterUNet`
(``UNetSpatioTemporalConditionModel`` with per-frame embeddings; 2 levels of 32/64 channels),
``AutoencoderKLTemporalDecoder`` (4 latent channels, scale factor 8) and
``CLIPVisionModelWithProjection`` (1 layer, 32x32 input, 32-d projection). Preconditioning,
conditioning, encode and decode are those of
:class:`~depthsync_plugins.builtin.depthcrafter.DepthCrafterFamilyModel`, shared with the real
model. Its output is meaningless as depth; it exists so the sampler, guidance and loading code
run on the real classes in seconds on a CPU (8 frames at 64x64: well under a second per call).

:meth:`ToySVDDepthModel.save_pretrained` writes the weights in the folder layout of
``tencent/DepthCrafter`` (``unet/``) and ``stabilityai/stable-video-diffusion-img2vid-xt``
(``vae/``, ``image_encoder/``, ``feature_extractor/``, ``scheduler/``), which
``DepthCrafterModel.from_pretrained`` loads.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from depthsync_plugins.builtin.depthcrafter import DepthCrafterFamilyModel, DepthCrafterUNet
from depthsync_plugins.builtin.versions import TOY_SVD_VERSION  # noqa: E402,F401
from diffusers import AutoencoderKLTemporalDecoder, EulerDiscreteScheduler

from depthsync_tasks.protocols import SigmaSchedule

#: SVD-xt's scheduler configuration (the fields that matter for sampling)
SVD_SCHEDULER_CONFIG: dict[str, Any] = {
    "num_train_timesteps": 1000,
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "prediction_type": "v_prediction",
    "interpolation_type": "linear",
    "use_karras_sigmas": True,
    "sigma_min": 0.002,
    "sigma_max": 700.0,
    "timestep_spacing": "leading",
    "timestep_type": "continuous",
    "steps_offset": 1,
}
CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]


def toy_components(seed: int = 0) -> dict[str, Any]:
    """The three toy networks, built with ``torch.manual_seed(seed)`` (the global RNG state is
    restored afterwards)."""
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    cross_dim, latent_channels = 32, 4
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        unet = DepthCrafterUNet(
            sample_size=8,
            in_channels=2 * latent_channels,  # noisy depth latents + RGB latents
            out_channels=latent_channels,
            down_block_types=("CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"),
            up_block_types=("UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"),
            block_out_channels=(32, 64),
            addition_time_embed_dim=16,
            projection_class_embeddings_input_dim=3 * 16,  # fps, motion bucket, noise aug
            layers_per_block=1,
            cross_attention_dim=cross_dim,
            num_attention_heads=(2, 4),
            num_frames=8,
        )
        vae = AutoencoderKLTemporalDecoder(
            in_channels=3,
            out_channels=3,
            down_block_types=("DownEncoderBlock2D",) * 4,
            block_out_channels=(32, 32, 32, 32),  # scale factor 2**3 = 8, as SVD
            layers_per_block=1,
            latent_channels=latent_channels,
            sample_size=64,
            scaling_factor=0.18215,
        )
        image_encoder = CLIPVisionModelWithProjection(
            CLIPVisionConfig(
                hidden_size=32,
                intermediate_size=64,
                num_hidden_layers=1,
                num_attention_heads=2,
                image_size=32,
                patch_size=8,
                projection_dim=cross_dim,
            )
        )
    return {"unet": unet, "vae": vae, "image_encoder": image_encoder}


class ToySVDDepthModel(DepthCrafterFamilyModel):
    """DepthCrafter-family model at toy size with seeded random weights (``name = "toy-svd"``).

    Options: ``seed`` (weights), ``device`` (default CPU: the toy is for CPU tests), ``dtype``,
    ``cpu_offload``, ``decode_chunk_size``, ``noise_aug_strength`` (default 0), ``guidance_scale``.
    Processing height and width must be multiples of 16 (VAE x8, one UNet downsample).
    """

    name = "toy-svd"
    version = TOY_SVD_VERSION

    def __init__(
        self,
        seed: int = 0,
        device: str | torch.device | None = "cpu",
        dtype: torch.dtype | None = torch.float32,
        cpu_offload: bool = False,
        decode_chunk_size: int = 8,
        noise_aug_strength: float = 0.0,
        guidance_scale: float = 1.0,
    ):
        parts = toy_components(int(seed))
        super().__init__(
            parts["unet"],
            parts["vae"],
            parts["image_encoder"],
            CLIP_MEAN,
            CLIP_STD,
            SigmaSchedule(SVD_SCHEDULER_CONFIG["sigma_min"], SVD_SCHEDULER_CONFIG["sigma_max"], 7.0),
            default_resolution=(64, 64),
            device=device,
            dtype=dtype,
            cpu_offload=bool(cpu_offload),
            decode_chunk_size=int(decode_chunk_size),
            noise_aug_strength=float(noise_aug_strength),
            guidance_scale=float(guidance_scale),
        )

    def save_pretrained(self, root: str | Path) -> tuple[Path, Path]:
        """Write ``root/depthcrafter/unet`` and ``root/svd/{vae,image_encoder,feature_extractor,scheduler}``
        (the hub layouts of DepthCrafter and SVD-xt). Returns ``(unet_path, svd_path)``."""
        from transformers import CLIPImageProcessor

        root = Path(root)
        unet_path, svd_path = root / "depthcrafter", root / "svd"
        self.unet.save_pretrained(unet_path / "unet")
        self.vae.save_pretrained(svd_path / "vae")
        self.image_encoder.save_pretrained(svd_path / "image_encoder")
        CLIPImageProcessor(
            size={"shortest_edge": self.clip_size},
            crop_size={"height": self.clip_size, "width": self.clip_size},
            image_mean=CLIP_MEAN,
            image_std=CLIP_STD,
        ).save_pretrained(svd_path / "feature_extractor")
        EulerDiscreteScheduler(**SVD_SCHEDULER_CONFIG).save_pretrained(svd_path / "scheduler")
        return unet_path, svd_path
