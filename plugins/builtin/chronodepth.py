"""ChronoDepth (Shao et al., CVPR 2025) through diffusers: the SVD family of DepthCrafter, built on
the DepthCrafter plugin's machinery (:class:`~depthsync_plugins.builtin.depthcrafter.DepthCrafterFamilyModel`:
v-prediction preconditioning of SVD-xt's Euler scheduler, Karras sigmas, encode / decode of depth
latents, CPU offload, chunking). Only what ChronoDepth does differently is here:

* **checkpoint layout**: the UNet is ``jhshao/ChronoDepth-v1`` with ``config.json`` at the repo
  root (``unet/`` accepted too); VAE, CLIP image encoder, feature extractor and scheduler come
  from ``stabilityai/stable-video-diffusion-img2vid-xt``, as in ChronoDepth's ``run_infer.py``.
  Its UNet class (per-frame timesteps and embeddings) equals
  :class:`~depthsync_plugins.builtin.depthcrafter.DepthCrafterUNet` when every frame of a window
  is at the same noise level, which is how DepthSync's sampler runs it;
* **conditioning**: the input is ``cat([rgb latents, c_in * z])`` (RGB first; DepthCrafter puts
  the noisy latents first); RGB latents are a VAE *sample* times the scaling factor (DepthCrafter:
  the unscaled mode), drawn from ``seed``; the CLIP image features are discarded: every frame gets
  the embedding of an all-zero image ("discard=True"), and the added time ids are
  ``(fps - 1 = 6, motion bucket 127, noise aug 0)``;
* **schedule**: SVD-xt's Euler scheduler as loaded; ChronoDepth's evaluation uses 5 steps;
* **window defaults**: ChronoDepth's evaluation runs 10-frame clips advancing by 5
  (``n_tokens 10``, ``chunk_size 5``): ``--window 10 --overlap 5``
  (:data:`WINDOW`, :data:`OVERLAP`); its own sliding window keeps context frames clean
  (``sigma_epsilon``) where DepthSync's sampler re-noises the overlap as DepthCrafter does.

Output: ``[0,1]`` affine-invariant depth (ChronoDepth's pipeline calls it depth), not clipped.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from depthsync_plugins.builtin.depthcrafter import (
    SVD_REPO,
    DepthCrafterCondition,
    DepthCrafterFamilyModel,
    DepthCrafterUNet,
    precondition,
)
from depthsync_plugins.builtin.locate import find_weights, folder_digest, library_version, not_found
from depthsync_tasks.protocols import SigmaSchedule

UNET_REPO = "jhshao/ChronoDepth-v1"
CHRONODEPTH_VERSION = "1.0"
LIBRARY = "diffusers"
WINDOW, OVERLAP, NUM_STEPS = 10, 5, 5
FPS_ID, MOTION_BUCKET_ID = 7 - 1, 127
SVD_REQUIRED = ["vae/config.json", "image_encoder/config.json", "feature_extractor/preprocessor_config.json",
                "scheduler/scheduler_config.json"]


def _bool(v: Any) -> bool:
    return v if isinstance(v, bool) else str(v).lower() in ("1", "true", "yes")


def locate(unet_path: Any = None, svd_path: Any = None, local_files_only: bool = True) -> tuple[Path, Path]:
    """(folder holding the UNet's ``config.json``, SVD-xt folder)."""
    tried: list[str] = []
    unet = None
    if unet_path is not None and (Path(unet_path) / "unet" / "config.json").is_file():
        unet = find_weights("ChronoDepth", Path(unet_path) / "unet", UNET_REPO, ["config.json"], "unet_path=DIR",
                            local_files_only, tried)
    else:
        unet = find_weights("ChronoDepth", unet_path, UNET_REPO, ["config.json"], "unet_path=DIR",
                            local_files_only, tried)
    svd = find_weights("ChronoDepth", svd_path, SVD_REPO, SVD_REQUIRED, "svd_path=DIR", local_files_only, tried)
    if unet is None or svd is None:
        raise not_found("ChronoDepth", tried,
                        f"get them with `huggingface-cli download {UNET_REPO}` and "
                        f"`huggingface-cli download {SVD_REPO}` (into the hub cache) or pass "
                        "--model-option unet_path=DIR (the UNet's config.json and weights) "
                        "and --model-option svd_path=DIR (vae/, image_encoder/, feature_extractor/, scheduler/)")
    return unet, svd


def version_for(unet_path: Any = None, svd_path: Any = None, local_files_only: Any = True, **_: Any) -> str:
    unet, svd = locate(unet_path, svd_path, _bool(local_files_only))
    return f"{CHRONODEPTH_VERSION}+{folder_digest(unet)}{folder_digest(svd)[:6]}"


class ChronoDepthModel(DepthCrafterFamilyModel):
    """``chronodepth``: DepthCrafter's family model with ChronoDepth's conditioning (see the module)."""

    name = "chronodepth"
    version = CHRONODEPTH_VERSION
    output_space = "depth"
    invariance = "affine"
    default_window = (WINDOW, OVERLAP)

    @torch.no_grad()
    def encode_condition(self, rgb: torch.Tensor) -> DepthCrafterCondition:
        video = rgb.to(self.device, torch.float32) * 2.0 - 1.0  # [T,3,H,W] in [-1,1]
        n = self.decode_chunk_size
        # discarded CLIP features: the embedding of an all-zero image in [0,1], normalised, for every frame
        zeros = torch.zeros(1, 3, self.clip_size, self.clip_size, device=self.device)
        pix = (zeros - self.image_mean.to(zeros)) / self.image_std.to(zeros)
        with self._on_device(self.image_encoder) as enc:
            emb = enc(pix.to(self.dtype)).image_embeds.expand(len(video), -1)  # [T,D]
        if self.noise_aug_strength > 0:
            g = torch.Generator(device="cpu").manual_seed(self.seed)
            video = video + self.noise_aug_strength * torch.randn(video.shape, generator=g).to(video)
        g = torch.Generator(device=self.device).manual_seed(self.seed)
        with self._on_device(self.vae) as vae:
            lat = torch.cat([vae.encode(video[i:i + n].to(self.dtype)).latent_dist.sample(generator=g)
                             for i in range(0, len(video), n)])
        ids = torch.tensor([[FPS_ID, MOTION_BUCKET_ID, self.noise_aug_strength]], dtype=self.dtype, device=self.device)
        return DepthCrafterCondition(rgb_latents=lat * self.scaling_factor, embeddings=emb, added_time_ids=ids)

    @torch.no_grad()
    def predict_clean(self, z: torch.Tensor, sigma: float, cond: DepthCrafterCondition) -> torch.Tensor:
        c_in, c_noise, c_skip, c_out = precondition(float(sigma))
        zd = z.to(self.device, torch.float32)
        inp = torch.cat([cond.rgb_latents.float(), zd * c_in], dim=1)[None]  # [1,T,2C,h,w], RGB first
        t = torch.tensor([c_noise], dtype=torch.float32, device=self.device)
        with self._on_device(self.unet) as unet:
            v = unet(inp.to(self.dtype), t, cond.embeddings[None], cond.added_time_ids, return_dict=False)[0]
        return (c_skip * zd + c_out * v[0].float()).to(z.device)

    @classmethod
    def from_pretrained(cls, unet_path: Any = None, svd_path: Any = None, local_files_only: Any = True, device=None,
                        dtype=None, cpu_offload: Any = False, decode_chunk_size: Any = 8, noise_aug_strength: Any = 0.0,
                        seed: Any = 0, default_resolution: tuple[int, int] = (576, 768)) -> "ChronoDepthModel":
        """Load the weights (ChronoDepth's UNet, SVD-xt's other components).

        Raises:
            WeightsNotFoundError: one line naming every path tried and how to get the weights.
        """
        from diffusers import AutoencoderKLTemporalDecoder
        from transformers import CLIPVisionModelWithProjection

        from depthsync_plugins.builtin.depthcrafter import weights_variant

        unet_dir, svd_root = locate(unet_path, svd_path, _bool(local_files_only))
        from diffusers.utils import logging as dlog
        from transformers.utils import logging as tlog

        dlog.disable_progress_bar()
        tlog.disable_progress_bar()
        if isinstance(dtype, str):
            dtype = getattr(torch, {"fp16": "float16", "fp32": "float32", "bf16": "bfloat16"}.get(dtype, dtype))
        dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        dtype = dtype or (torch.float16 if dev.type == "cuda" else torch.float32)
        unet = DepthCrafterUNet.from_pretrained(unet_dir, torch_dtype=dtype, variant=weights_variant(unet_dir, dtype))
        vae = AutoencoderKLTemporalDecoder.from_pretrained(svd_root / "vae", torch_dtype=dtype,
                                                           variant=weights_variant(svd_root / "vae", dtype))
        enc = CLIPVisionModelWithProjection.from_pretrained(svd_root / "image_encoder", torch_dtype=dtype,
                                                            variant=weights_variant(svd_root / "image_encoder", dtype))
        fe = json.loads((svd_root / "feature_extractor" / "preprocessor_config.json").read_text())
        sched = json.loads((svd_root / "scheduler" / "scheduler_config.json").read_text())
        if sched.get("prediction_type", "v_prediction") != "v_prediction":
            raise ValueError(f"scheduler at {svd_root / 'scheduler'} must use v_prediction, "
                             f"got {sched.get('prediction_type')!r}")
        schedule = SigmaSchedule(float(sched.get("sigma_min", 0.002)), float(sched.get("sigma_max", 700.0)), 7.0)
        out = cls(unet, vae, enc, fe["image_mean"], fe["image_std"], schedule, default_resolution=default_resolution,
                  device=dev, dtype=dtype, cpu_offload=_bool(cpu_offload), decode_chunk_size=int(decode_chunk_size),
                  noise_aug_strength=float(noise_aug_strength), seed=int(seed))
        out.version = version_for(unet_path, svd_path, local_files_only)  # = the registration's version_for
        return out


def save_toy(root: str | Path, seed: int = 0) -> tuple[Path, Path]:
    """The toy SVD-family networks (:func:`~depthsync_plugins.builtin.svd.toy_components`) in
    ChronoDepth's layout: ``root/chronodepth/{config.json, weights}`` (UNet at the root, as
    ``jhshao/ChronoDepth-v1``) and ``root/svd/`` (SVD-xt's layout). Returns ``(unet_path, svd_path)``."""
    from depthsync_plugins.builtin.svd import ToySVDDepthModel

    root = Path(root)
    _, svd = ToySVDDepthModel(seed=int(seed)).save_pretrained(root)
    toy = ToySVDDepthModel(seed=int(seed))
    toy.unet.save_pretrained(root / "chronodepth")
    return root / "chronodepth", svd


LIBRARY_VERSION = library_version(LIBRARY)
