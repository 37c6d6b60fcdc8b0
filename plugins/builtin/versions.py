"""Versions of the built-in components, importable without their (heavy) libraries, so that
building the registry imports neither diffusers nor torch. Bump a version whenever its component's output
changes: it is part of every cache key that uses the component."""
from __future__ import annotations

from pathlib import Path

from depthsync_plugins.builtin.weights import weights_version

TOY_SVD_VERSION = "1.0"
DEPTHCRAFTER_VERSION = "1.0"

#: ``depthsync-small``'s wrapper (``small``); the registered version adds a digest of the shipped weights
SMALL_CODE_VERSION = "1"
WEIGHTS_STEM = "depthsync-small"

#: the ``none`` normal estimator, and the small estimator's wrapper (``normals``; its version adds the weights')
NO_NORMALS_VERSION = "1"
SMALL_NORMALS_CODE_VERSION = "1"
NORMALS_WEIGHTS_STEM = "depthsync-small-normals"


def small_version(weights: str | Path | None = None) -> str:
    """``depthsync-small``'s version: ``"<code version>+<sha256[:12] of the weights>"`` (``+noweights`` when the
    file is absent)."""
    return weights_version(SMALL_CODE_VERSION, weights, WEIGHTS_STEM)


def small_normals_version(weights: str | Path | None = None) -> str:
    """``depthsync-small-normals``'s version, as :func:`small_version`."""
    return weights_version(SMALL_NORMALS_CODE_VERSION, weights, NORMALS_WEIGHTS_STEM)


SMALL_VERSION = small_version()
