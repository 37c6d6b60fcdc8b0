"""The project's own small surface-normal estimator (pure torch), for geometry guidance's normal loss.

Per-frame U-Net: RGB plus two pixel-coordinate channels (the direction of a pixel's ray depends on
where it is in the image, so the same wall seen left or right of centre has different normals in
camera axes), residual blocks at 1, 1/2, 1/4, 1/8 of the resolution with spatial self-attention at
1/8, skip connections, a 3-channel head normalised to unit length. Output: unit normals
``[T,3,H,W]`` in camera axes (x right, y down, z forward) facing the camera, the convention of
``depthsync_tasks.geometry.normals_from_depth`` and of the synthetic scenes.

Trained with ``depthsync train-normals`` (``depthsync_tasks.training.normals``) on synthetic scenes,
whose normals are exact, and on normals computed from the real training sequences' ground-truth
depth. The camera's field of view is not an input: the network learns the typical one of its
training data (50-75 degrees horizontally).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from depthsync_tasks.models.small_depth import Attention, ResBlock, coord_channels


@dataclass
class SmallNormalConfig:
    """Architecture of :class:`SmallNormalNet`."""

    height: int = 96
    width: int = 128
    #: channels at 1, 1/2, 1/4, 1/8 of the resolution
    channels: tuple[int, ...] = (16, 32, 64, 96)
    blocks: tuple[int, ...] = (1, 1, 2, 2)
    heads: int = 4

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SmallNormalConfig":
        known = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)

    @property
    def resolution_multiple(self) -> int:
        return 2 ** (len(self.channels) - 1)


class SmallNormalNet(nn.Module):
    """RGB ``[N,3,H,W]`` in [0,1] -> unit normals ``[N,3,H,W]`` (H, W multiples of ``resolution_multiple``)."""

    def __init__(self, cfg: SmallNormalConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or SmallNormalConfig()
        ch = cfg.channels
        self.stem = nn.Conv2d(5, ch[0], 3, padding=1)
        self.enc = nn.ModuleList([nn.ModuleList([ResBlock(c, c) for _ in range(n)]) for c, n in zip(ch, cfg.blocks)])
        self.downs = nn.ModuleList([nn.Conv2d(ch[i], ch[i + 1], 3, stride=2, padding=1) for i in range(len(ch) - 1)])
        self.attn = Attention(ch[-1], cfg.heads, "space")
        self.ups = nn.ModuleList([ResBlock(ch[i + 1] + ch[i], ch[i]) for i in range(len(ch) - 1)])
        self.head_norm = nn.GroupNorm(8 if ch[0] % 8 == 0 else 1, ch[0])
        self.head = nn.Conv2d(ch[0], 3, 3, padding=1)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"SmallNormalNet: rgb must be [N,3,H,W], got shape {tuple(rgb.shape)}")
        N, _, H, W = rgb.shape
        m = self.cfg.resolution_multiple
        if H % m or W % m:
            raise ValueError(f"SmallNormalNet: height and width must be multiples of {m}, got {H}x{W}")
        x = self.stem(torch.cat([rgb * 2 - 1, coord_channels(N, H, W, rgb.device, rgb.dtype)], dim=1))
        skips = []
        for i, blocks in enumerate(self.enc):
            if i > 0:
                x = self.downs[i - 1](x)
            for b in blocks:
                x = b(x)
            skips.append(x)
        x = self.attn(x, 1)
        for i in range(len(self.ups) - 1, -1, -1):
            x = F.interpolate(x, size=skips[i].shape[-2:], mode="bilinear", align_corners=False)
            x = self.ups[i](torch.cat([x, skips[i]], dim=1))
        n = self.head(F.silu(self.head_norm(x))).float()
        # bias toward the camera-facing direction so that an untrained net already gives valid normals
        n = n + n.new_tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1)
        return n / n.norm(dim=1, keepdim=True).clamp_min(1e-6)


def camera_facing(like: torch.Tensor) -> torch.Tensor:
    """The reference prior: every normal facing the camera, ``(0, 0, -1)``, shaped like ``like [T,3,H,W]``."""
    out = torch.zeros_like(like)
    out[:, 2] = -1.0
    return out


def angular_errors_deg(pred: torch.Tensor | np.ndarray, gt: torch.Tensor | np.ndarray, valid=None) -> np.ndarray:
    """Angles in degrees between unit normals ``[T,3,H,W]`` at the valid pixels (a flat array)."""
    p = torch.as_tensor(np.asarray(pred) if not isinstance(pred, torch.Tensor) else pred).float()
    g = torch.as_tensor(np.asarray(gt) if not isinstance(gt, torch.Tensor) else gt).float()
    if p.shape != g.shape or p.ndim != 4 or p.shape[1] != 3:
        raise ValueError("angular_errors_deg: pred and gt must both be [T,3,H,W], "
                         f"got {tuple(p.shape)} and {tuple(g.shape)}")
    cos = (p * g).sum(1).clamp(-1.0, 1.0)
    ang = torch.rad2deg(torch.acos(cos))
    if valid is not None:
        ang = ang[torch.as_tensor(np.asarray(valid) if not isinstance(valid, torch.Tensor) else valid).bool()]
    return ang.flatten().numpy()


def normal_metrics(pred, gt, valid=None) -> dict[str, float]:
    """The usual normal-estimation figures: mean and median angle (degrees), fraction within 11.25,
    22.5 and 30 degrees."""
    a = angular_errors_deg(pred, gt, valid)
    if a.size == 0:
        raise ValueError("normal_metrics: no valid pixels")
    return {
        "mean_deg": float(a.mean()),
        "median_deg": float(np.median(a)),
        "within_11.25": float((a < 11.25).mean()),
        "within_22.5": float((a < 22.5).mean()),
        "within_30": float((a < 30.0).mean()),
    }


def predict_normals(net: SmallNormalNet, rgb: torch.Tensor, chunk: int = 16, autocast: bool = False) -> torch.Tensor:
    """RGB ``[T,3,H,W]`` in [0,1] at any size -> unit normals ``[T,3,H,W]`` float32.

    Frames are resized to the network's training size (``cfg.height x cfg.width``; other sizes
    with the same aspect work too, but the network was only validated there), predicted, resized
    back bilinearly and renormalised; ``chunk`` frames at a time.
    """
    if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4 or rgb.shape[1] != 3:
        shape = tuple(rgb.shape) if hasattr(rgb, "shape") else type(rgb).__name__
        raise ValueError(f"predict_normals: rgb must be a torch.Tensor [T,3,H,W] in [0,1], got {shape}")
    T, _, H, W = rgb.shape
    h, w = net.cfg.height, net.cfg.width
    m = net.cfg.resolution_multiple
    if abs(H / W - h / w) > 0.05:  # keep the aspect: nearest multiples of m at about the training area
        s = math.sqrt(h * w / (H * W))
        h, w = max(m, int(round(H * s / m)) * m), max(m, int(round(W * s / m)) * m)
    dev = next(net.parameters()).device
    out = torch.empty((T, 3, H, W), dtype=torch.float32)
    with torch.no_grad():
        for a in range(0, T, max(1, int(chunk))):
            x = rgb[a : a + chunk].to(dev, torch.float32)
            if (H, W) != (h, w):
                x = F.interpolate(x, size=(h, w), mode="area" if H > h else "bilinear",
                                  **({} if H > h else {"align_corners": False}))
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=autocast):
                n = net(x).float()
            if (H, W) != (h, w):
                n = F.interpolate(n, size=(H, W), mode="bilinear", align_corners=False)
                n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-6)
            out[a : a + len(x)] = n.cpu()
    return out
