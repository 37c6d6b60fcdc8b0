"""Shipped weight files of the built-in components: where they are and the version they give.

A built-in trained here ships ``plugins/weights/<stem>.safetensors`` with ``<stem>.json`` beside it
(model configuration, training configuration, validation figures). Its registered version is
``"<code version>+<sha256[:12] of the weights>"``, so replacing the weights invalidates every
cached result that used them.
"""
from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"


def weight_files(weights: str | Path | None, default_stem: str) -> tuple[Path, Path]:
    """(``.safetensors``, ``.json``) of ``weights`` (a path with or without suffix), or of the shipped
    ``default_stem`` when ``weights`` is None."""
    stem = Path(weights) if weights is not None else WEIGHTS_DIR / default_stem
    if stem.suffix in (".safetensors", ".json"):
        stem = stem.with_suffix("")
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")


@lru_cache(maxsize=8)
def _digest(path: str, mtime: float) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:12]


def weights_version(code_version: str, weights: str | Path | None, default_stem: str) -> str:
    """``"<code version>+<sha256[:12] of the weights>"`` (``+noweights`` when the file is absent)."""
    st, _ = weight_files(weights, default_stem)
    if not st.exists():
        return f"{code_version}+noweights"
    return f"{code_version}+{_digest(str(st), st.stat().st_mtime)}"
