"""CoTracker3 (Karaev et al., 2024), the paper's tracker, through ``torch.hub`` from a local clone.

Its code is not a registry package: clone https://github.com/facebookresearch/co-tracker and
download a checkpoint (``scaled_offline.pth`` or ``scaled_online.pth``), then::

    depthsync run VIDEO --tracker cotracker3 --tracker-option repo=PATH/co-tracker \
        --tracker-option checkpoint=PATH/scaled_offline.pth

The model is built with ``torch.hub.load(repo, entry, source="local", pretrained=False)`` (so
the hub never downloads) and the checkpoint loaded into it (``model.model.load_state_dict``, the
``"model"`` key when present, as ``CoTrackerPredictor`` does). Called as CoTracker3's predictor:
``model(video [B,T,3,H,W] float 0-255, grid_size=G, grid_query_frame=0)`` ->
``(tracks [B,T,N,2] pixel (x, y), visibility [B,T,N])``. A window longer than ``chunk`` frames is
tracked in consecutive chunks sharing one frame, each with its own grid (the points of a chunk are
invisible outside it), so memory stays bounded; points outside the image are marked invisible.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from depthsync_plugins.builtin.locate import WeightsNotFoundError
from depthsync_tasks.protocols import Tracks

COTRACKER_VERSION = "1.0"
LIBRARY = "torch.hub (facebookresearch/co-tracker, local clone)"
ENTRY = "cotracker3_offline"
HOW = ("clone https://github.com/facebookresearch/co-tracker and download a CoTracker3 checkpoint "
       "(https://huggingface.co/facebook/cotracker3, scaled_offline.pth), then pass --tracker-option repo=DIR "
       "and --tracker-option checkpoint=FILE")


def locate(repo: Any = None, checkpoint: Any = None) -> tuple[Path, Path]:
    tried, ok = [], True
    r = Path(repo).expanduser() if repo is not None else None
    if r is None:
        tried.append("repo not given (--tracker-option repo=DIR)")
        ok = False
    elif not (r / "hubconf.py").is_file():
        tried.append(f"{r} (repo; no hubconf.py)")
        ok = False
    c = Path(checkpoint).expanduser() if checkpoint is not None else None
    if c is None:
        tried.append("checkpoint not given (--tracker-option checkpoint=FILE)")
        ok = False
    elif not c.is_file():
        tried.append(f"{c} (checkpoint; no such file)")
        ok = False
    if not ok:
        raise WeightsNotFoundError(f"CoTracker3 code or weights not found; tried: {'; '.join(tried)}; {HOW}",
                                   str(r if r is not None and not (r / "hubconf.py").is_file() else c or r or "repo"))
    return r, c


def version_for(repo: Any = None, checkpoint: Any = None, **_: Any) -> str:
    r, c = locate(repo, checkpoint)
    h = hashlib.sha256((r / "hubconf.py").read_bytes())
    h.update(f"{c.name}:{c.stat().st_size}".encode())
    return f"{COTRACKER_VERSION}+{h.hexdigest()[:12]}"


class CoTracker3:
    """``cotracker3``: :class:`~depthsync_tasks.protocols.PointTracker`.

    Args: repo (local clone), checkpoint (``.pth``), entry (hub entry point, default
    ``cotracker3_offline``), grid_size (points per side, default 30), chunk (frames per call,
    default 60 = CoTracker3 offline's window), device.
    """

    name = "cotracker3"
    version = COTRACKER_VERSION

    def __init__(self, repo: Any = None, checkpoint: Any = None, entry: str = ENTRY, grid_size: Any = 30,
                 chunk: Any = 60, device: Any = None):
        r, c = locate(repo, checkpoint)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model = torch.hub.load(str(r), entry, source="local", pretrained=False, trust_repo=True)
        state = torch.load(c, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "model" in state:
            state = state["model"]
        getattr(self.model, "model", self.model).load_state_dict(state)
        self.model = self.model.eval().to(self.device)
        self.version = version_for(repo, checkpoint)  # = the registration's version_for
        self.grid_size, self.chunk = int(grid_size), int(chunk)
        if self.grid_size < 1 or self.chunk < 2:
            raise ValueError(f"cotracker3: grid_size must be >= 1 and chunk >= 2, got {grid_size}, {chunk}")

    @torch.no_grad()
    def track(self, rgb: torch.Tensor) -> Tracks:
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"rgb must be [T,3,H,W], got {tuple(rgb.shape)}")
        T, _, H, W = rgb.shape
        points, visible = [], []
        starts = list(range(0, max(T - 1, 1), self.chunk - 1)) if T > self.chunk else [0]
        for s in starts:
            e = min(s + self.chunk, T)
            video = (rgb[s:e].to(self.device, torch.float32).clamp(0, 1) * 255.0)[None]  # [1,t,3,H,W] 0-255
            tr, vis = self.model(video, grid_size=self.grid_size, grid_query_frame=0)
            tr = tr[0].float().cpu()  # [t,N,2]
            vis = vis[0].cpu()
            vis = vis > 0.5 if vis.dtype.is_floating_point else vis.bool()  # [t,N]
            inside = (tr[..., 0] >= 0) & (tr[..., 0] <= W - 1) & (tr[..., 1] >= 0) & (tr[..., 1] <= H - 1)
            n = tr.shape[1]
            p = np.zeros((n, T, 2), np.float32)
            v = np.zeros((n, T), bool)
            p[:, s:e] = tr.permute(1, 0, 2).numpy()
            v[:, s:e] = (vis & inside).T.numpy()
            points.append(p)
            visible.append(v)
            if e == T:
                break
        return Tracks(np.concatenate(points), np.concatenate(visible))
