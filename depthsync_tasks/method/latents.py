"""The latent spaces the sampler, the post-processing and the stitches decode through.

* :class:`ValueLatents`: a regression model's latent space, the values themselves
  (``[T,H,W] <-> [T,1,H,W]``, exact);
* :class:`TimedVAE`: a diffusion model's own VAE, with the time of every call added up;
* :func:`decoder`: the one to decode a model's latents with.
"""
from __future__ import annotations

import time
from typing import Any

import torch

from depthsync_tasks.protocols import BaseDepthModel, is_regression

__all__ = ["TimedVAE", "ValueLatents", "decoder"]


class TimedVAE:
    """Passes everything through to the model and adds the time of ``encode`` / ``decode`` calls
    to ``timing["vae"]``, so guidance can call the VAE without knowing about timing."""

    def __init__(self, model: BaseDepthModel, timing: dict[str, float]):
        self._model = model
        self._timing = timing

    def __getattr__(self, name: str) -> Any:
        return getattr(self._model, name)

    def encode(self, values: torch.Tensor) -> torch.Tensor:
        t0 = time.perf_counter()
        out = self._model.encode(values)
        self._timing["vae"] += time.perf_counter() - t0
        return out

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        t0 = time.perf_counter()
        out = self._model.decode(latents)
        self._timing["vae"] += time.perf_counter() - t0
        return out


class ValueLatents:
    """The latent space of a regression model: the values themselves, ``[T,H,W] <-> [T,1,H,W]``
    (exact, so post-processing and stitching see no reconstruction error)."""

    def __init__(self, model: Any, timing: dict[str, float] | None = None):
        self._model = model

    def __getattr__(self, name: str) -> Any:
        return getattr(self._model, name)

    @staticmethod
    def encode(values: torch.Tensor) -> torch.Tensor:
        return values[:, None]

    @staticmethod
    def decode(latents: torch.Tensor) -> torch.Tensor:
        return latents[:, 0]


def decoder(model: Any) -> Any:
    """What decodes ``model``'s latents: its identity latent space for a regression model, else the model."""
    return ValueLatents(model) if is_regression(model) else model
