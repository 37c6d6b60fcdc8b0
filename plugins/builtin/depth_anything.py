"""Depth Anything V2 (Yang et al., 2024) through transformers: a per-frame regression base model.

``transformers.DepthAnythingForDepthEstimation`` (DINOv2 backbone + DPT head) loaded with
``from_pretrained`` from a local folder or the hub cache (``depth-anything/Depth-Anything-V2-Small-hf``
by default; ``-Base-hf``, ``-Large-hf`` and the metric variants have the same layout:
``config.json``, ``model.safetensors``, ``preprocessor_config.json``). Preprocessing follows the
checkpoint's ``DPTImageProcessor`` configuration on tensors: resize (bicubic) keeping the aspect
ratio to its ``size`` with sides multiples of ``ensure_multiple_of`` (14, the patch size), then
ImageNet normalisation; the prediction is resized (bilinear) back to the frame size.

It has no diffusion schedule: it satisfies :class:`~depthsync_tasks.protocols.RegressionDepthModel`
(``schedule = None``, ``predict``), so the windowed flows run it with the baseline and the
post-processing presets; in-loop guidance is refused (``sampler.check_guidance_applies``).
Relative checkpoints predict affine-invariant disparity; metric ones (``depth_estimation_type:
metric``) metric depth. Values are not clipped or normalised per window (that would change the
scale between windows that post-scale is there to fix).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from depthsync_plugins.builtin.locate import find_weights, folder_digest, library_version, not_found

REPO = "depth-anything/Depth-Anything-V2-Small-hf"
DEPTH_ANYTHING_VERSION = "1.0"
LIBRARY = "transformers"
REQUIRED = ["config.json", "preprocessor_config.json"]


def locate(path: str | os.PathLike | None = None, repo: str = REPO, local_files_only: bool = True) -> Path:
    tried: list[str] = []
    root = find_weights("Depth Anything V2", path, repo, REQUIRED, "path=DIR", local_files_only, tried)
    if root is None:
        raise not_found(
            "Depth Anything V2", tried,
            f"get them with `huggingface-cli download {repo}` (into the hub cache) or pass --model-option path=DIR "
            "(a folder with config.json, model.safetensors, preprocessor_config.json)")
    return root


def version_for(path: str | None = None, repo: str = REPO, local_files_only: bool | str = True, **_: Any) -> str:
    """The registered version plus a digest of the weights folder found (raises when none is)."""
    root = locate(path, repo, _bool(local_files_only))
    return f"{DEPTH_ANYTHING_VERSION}+{folder_digest(root)}"


def _bool(v: Any) -> bool:
    return v if isinstance(v, bool) else str(v).lower() in ("1", "true", "yes")


def _multiple(x: float, m: int) -> int:
    """DPT's ``constrain_to_multiple_of`` (rounding to the nearest multiple, at least ``m``)."""
    return max(m, int(round(x / m) * m))


class DepthAnythingModel:
    """``depth-anything-v2``: a :class:`~depthsync_tasks.protocols.RegressionDepthModel`.

    Args:
        model: ``DepthAnythingForDepthEstimation``. processor: its ``preprocessor_config.json`` as a dict.
        device / dtype: default CUDA when available; fp16 on CUDA, fp32 on CPU. chunk: frames per forward pass.
    """

    name = "depth-anything-v2"
    version = DEPTH_ANYTHING_VERSION
    schedule = None
    resolution_multiple = 2
    latent_channels, latent_scale = 1, 1  # the sampler's latents of a regression model: the values [T,1,H,W]

    def __init__(self, model: Any, processor: dict[str, Any], device=None, dtype=None, chunk: int = 8,
                 default_resolution: tuple[int, int] = (384, 512)):
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.dtype = dtype or (torch.float16 if self.device.type == "cuda" else torch.float32)
        self.net = model.eval().requires_grad_(False).to(self.device, self.dtype)
        size = processor.get("size", {"height": 518, "width": 518})
        self.size = (int(size.get("height", size.get("shortest_edge", 518))),
                     int(size.get("width", size.get("shortest_edge", 518))))
        self.keep_aspect_ratio = bool(processor.get("keep_aspect_ratio", True))
        self.multiple = int(processor.get("ensure_multiple_of", 14))
        self.mean = torch.tensor(processor.get("image_mean", [0.485, 0.456, 0.406])).view(1, 3, 1, 1)
        self.std = torch.tensor(processor.get("image_std", [0.229, 0.224, 0.225])).view(1, 3, 1, 1)
        self.chunk = int(chunk)
        if self.chunk < 1:
            raise ValueError(f"depth-anything-v2: chunk must be >= 1, got {chunk}")
        metric = getattr(model.config, "depth_estimation_type", "relative") == "metric"
        self.output_space = "depth" if metric else "disparity"
        self.invariance = "metric" if metric else "affine"
        self.default_resolution = tuple(default_resolution)

    def input_size(self, H: int, W: int) -> tuple[int, int]:
        """The network's input size for ``H x W`` frames (DPTImageProcessor's resize rule)."""
        sh, sw = self.size[0] / H, self.size[1] / W
        if self.keep_aspect_ratio:
            if abs(1 - sw) < abs(1 - sh):
                sh = sw
            else:
                sw = sh
        return _multiple(sh * H, self.multiple), _multiple(sw * W, self.multiple)

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor) -> torch.Tensor:
        """RGB ``[T,3,H,W]`` in ``[0,1]`` -> ``[T,H,W]`` disparity (relative) or depth (metric)."""
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be [T,3,H,W], got {tuple(rgb.shape)}")
        T, _, H, W = rgb.shape
        h, w = self.input_size(H, W)
        out = []
        for i in range(0, T, self.chunk):
            x = rgb[i:i + self.chunk].to(self.device, torch.float32)
            x = F.interpolate(x, size=(h, w), mode="bicubic", align_corners=False).clamp(0, 1)
            x = (x - self.mean.to(x)) / self.std.to(x)
            pred = self.net(pixel_values=x.to(self.dtype)).predicted_depth.float()  # [t,h',w']
            out.append(F.interpolate(pred[:, None], size=(H, W), mode="bilinear", align_corners=False)[:, 0])
        return torch.cat(out).to(rgb.device)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike | None = None, repo: str = REPO,
                        local_files_only: bool | str = True, device=None, dtype=None,
                        chunk: int | str = 8) -> "DepthAnythingModel":
        """Load from ``path`` (a folder in the hub layout) or the hub cache of ``repo``.

        Raises:
            WeightsNotFoundError: one line naming every path tried and how to get the weights.
        """
        import json

        from transformers import AutoModelForDepthEstimation

        root = locate(path, repo, _bool(local_files_only))
        dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if isinstance(dtype, str):
            dtype = getattr(torch, {"fp16": "float16", "fp32": "float32", "bf16": "bfloat16"}.get(dtype, dtype))
        dtype = dtype or (torch.float16 if dev.type == "cuda" else torch.float32)
        from transformers.utils import logging as tlog

        tlog.disable_progress_bar()
        model = AutoModelForDepthEstimation.from_pretrained(root, local_files_only=True, dtype=dtype)
        processor = json.loads((root / "preprocessor_config.json").read_text())
        out = cls(model, processor, device=dev, dtype=dtype, chunk=int(chunk))
        out.version = f"{DEPTH_ANYTHING_VERSION}+{folder_digest(root)}"  # = the registration's version_for
        out.weights = str(root)
        return out


# ---------------------------------------------------------------------- toy model (tests)
def toy_depth_anything(seed: int = 0, metric: bool = False):
    """``DepthAnythingForDepthEstimation`` at toy size (DINOv2 backbone of 4 layers, 32 wide,
    patch 14) with seeded weights, and its DPTImageProcessor, as the real checkpoint has them."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
    from transformers import DPTImageProcessorPil as DPTImageProcessor

    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            patch_size=14, image_size=56, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False, apply_layernorm=True)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                                 fusion_hidden_size=16, head_hidden_size=8, patch_size=14,
                                 depth_estimation_type="metric" if metric else "relative",
                                 max_depth=20 if metric else 1, initializer_range=0.1)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = DepthAnythingForDepthEstimation(config).eval()
        with torch.no_grad():  # a positive output of order 1 (the random head's ReLU output is ~0 otherwise)
            model.head.conv3.bias.fill_(1.0)
    processor = DPTImageProcessor(do_resize=True, size={"height": 56, "width": 56}, keep_aspect_ratio=True,
                                  ensure_multiple_of=14, resample=3, do_rescale=True, do_normalize=True,
                                  image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225], do_pad=False)
    return model, processor


def save_toy(root: str | Path, seed: int = 0, metric: bool = False) -> Path:
    """Write the toy in the hub layout of ``depth-anything/Depth-Anything-V2-Small-hf``."""
    model, processor = toy_depth_anything(seed, metric)
    root = Path(root)
    model.save_pretrained(root)
    processor.save_pretrained(root)
    return root


LIBRARY_VERSION = library_version(LIBRARY)
