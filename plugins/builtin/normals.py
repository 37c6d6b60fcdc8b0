"""Built-in normal estimators.

* ``none``: disables the normal loss of geometry guidance (the default).
* ``depthsync-small-normals``: the project's own small per-frame normal estimator
  (``depthsync_tasks.models.small_normals``), trained with ``depthsync train-normals`` on synthetic scenes
  (exact normals) and on normals of the real training sequences' ground-truth depth; weights ship
  in the package (``depthsync_plugins/weights/depthsync-small-normals.safetensors`` and its
  ``.json``: model and training configuration, validation figures) and load with no network.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from depthsync_plugins.builtin.versions import (  # noqa: F401 (re-exported)
    NO_NORMALS_VERSION,
    NORMALS_WEIGHTS_STEM,
    SMALL_NORMALS_CODE_VERSION,
    small_normals_version,
)
from depthsync_plugins.builtin.weights import WEIGHTS_DIR, weight_files  # noqa: F401 (WEIGHTS_DIR: re-exported)

log = logging.getLogger("depthsync.normals")


class NoNormals:
    """Disables the surface-normal loss: ``estimate`` returns ``None`` and says so once in the log."""

    name = "none"
    version = NO_NORMALS_VERSION
    _told = False

    def estimate(self, rgb: torch.Tensor) -> torch.Tensor | None:
        if not NoNormals._told:
            log.info("normal estimator 'none': the surface-normal loss of geometry guidance is disabled")
            NoNormals._told = True
        return None


def small_normals_paths(weights: str | Path | None = None) -> tuple[Path, Path]:
    """(``.safetensors``, ``.json``) of ``weights`` or of the shipped estimator."""
    return weight_files(weights, NORMALS_WEIGHTS_STEM)


class SmallNormals:
    """``depthsync-small-normals``: RGB ``[T,3,H,W]`` in [0,1] -> unit normals ``[T,3,H,W]`` in camera
    axes facing the camera. Options: ``weights`` (a ``.safetensors`` with its ``.json`` beside it;
    default the shipped ones), ``chunk`` (frames per forward pass, default 16), ``precision``
    (``fp32``, default, or ``bf16``)."""

    name = "depthsync-small-normals"

    def __init__(self, weights: str | Path | None = None, chunk: int = 16, precision: str = "fp32"):
        from safetensors.torch import load_file

        from depthsync_tasks.models.small_normals import SmallNormalConfig, SmallNormalNet

        st, js = small_normals_paths(weights)
        if not st.exists() or not js.exists():
            raise FileNotFoundError(
                f"depthsync-small-normals: weights not found ({st} and {js}); train them with "
                "`depthsync train-normals` and export with `depthsync train-normals --out RUN --export`, "
                "or pass weights=PATH"
            )
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"depthsync-small-normals: precision must be 'fp32' or 'bf16', got {precision!r}")
        try:
            chunk = int(chunk)
        except (TypeError, ValueError):
            raise ValueError(f"depthsync-small-normals: chunk must be a positive integer, got {chunk!r}") from None
        if chunk < 1:
            raise ValueError(f"depthsync-small-normals: chunk must be a positive integer, got {chunk}")
        self.meta: dict[str, Any] = json.loads(js.read_text())
        self.net = SmallNormalNet(SmallNormalConfig.from_dict(self.meta["model"]))
        missing, unexpected = self.net.load_state_dict(load_file(str(st), device="cpu"), strict=False)
        if missing or unexpected:
            raise ValueError(f"depthsync-small-normals: {st} does not match its config: missing {missing[:5]}, "
                             f"unexpected {unexpected[:5]}")
        self.net.eval().requires_grad_(False)
        self.chunk = chunk
        self.autocast = precision == "bf16"
        self.version = small_normals_version(weights)

    def estimate(self, rgb: torch.Tensor) -> torch.Tensor | None:
        from depthsync_tasks.models.small_normals import predict_normals

        return predict_normals(self.net, rgb, chunk=self.chunk, autocast=self.autocast)
