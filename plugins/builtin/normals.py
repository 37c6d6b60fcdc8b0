"""Built-in normal estimators."""
from __future__ import annotations

import logging

import torch

NO_NORMALS_VERSION = "1"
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
