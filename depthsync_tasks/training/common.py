"""What both trainers (the small depth model's and the normal estimator's) share: the learning-rate
schedule, per-step seeded generators, atomic checkpoint writes, EMA, sampling weights, configs from
their stored JSON, and the export of weights as ``.safetensors`` + ``.json``.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn


# ============================================================================ the loop
def lr_at(step: int, cfg: Any) -> float:
    """Linear warm-up over ``cfg.warmup`` steps, then cosine from ``cfg.lr`` to ``cfg.lr * cfg.min_lr_frac``
    at ``cfg.steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (cfg.min_lr_frac + (1 - cfg.min_lr_frac) * 0.5 * (1 + math.cos(math.pi * t)))


def step_generators(seed: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    rng = np.random.default_rng([seed, step])
    gen = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step) + 17)
    return rng, gen


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temporary name, then rename: a killed process never leaves a partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def plain_data(obj: Any) -> Any:
    """``obj`` as plain JSON data (dicts, lists, str, float, int, bool, None): what a checkpoint stores
    beside its tensors, so that it loads without pickle. numpy scalars become Python numbers; anything
    JSON cannot hold raises ``TypeError`` at save time, not at resume time."""

    def default(x: Any) -> Any:
        if isinstance(x, np.generic):
            return x.item()
        raise TypeError(f"a checkpoint stores plain data only, not {type(x).__name__}")

    return json.loads(json.dumps(obj, default=default))


def load_checkpoint_file(path: str | Path) -> dict[str, Any]:
    """A checkpoint written by :func:`atomic_torch_save`, read with ``torch.load(weights_only=True)``:
    tensors and plain data only, so a file cannot run code when it is read. A file that needs full
    pickle (an older checkpoint, or a crafted one) is refused with a one-line ``ValueError`` saying what
    to do; nothing in it is executed."""
    import pickle
    import warnings

    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError) as exc:
        needs_pickle = "Weights only load failed" in str(exc)
        why = "needs Python pickle to load, which can run code" if needs_pickle else "is not a readable checkpoint"
        raise ValueError(
            f"{path}: refused: the file {why}; only checkpoints of tensors and plain data are read. "
            "Start a new run without --resume/--init-from (or move the file away); "
            "a checkpoint you trust from an older version can be exported by that version to .safetensors"
        ) from None
    if not isinstance(ck, dict):
        raise ValueError(f"{path}: refused: not a depthsync training checkpoint (a {type(ck).__name__}, not a dict)")
    return ck


def ema_update_(ema: nn.Module, net: nn.Module, step: int, max_decay: float) -> None:
    """In place: ``ema <- decay * ema + (1 - decay) * net`` with the warm-up decay
    ``min(max_decay, (1 + step) / (10 + step))``; buffers are copied."""
    decay = min(max_decay, (1 + step) / (10 + step))
    with torch.no_grad():
        for pe, pn in zip(ema.parameters(), net.parameters()):
            pe.lerp_(pn, 1 - decay)
        for be, bn in zip(ema.buffers(), net.buffers()):
            be.copy_(bn)


def sampling_probabilities(items: list[Any]) -> np.ndarray:
    """Probabilities proportional to each item's ``weight`` (an empty array for no items)."""
    w = np.array([x.weight for x in items], dtype=np.float64)
    return w / w.sum() if len(w) else w


def config_from_dict(cls, d: dict[str, Any]):
    """A config dataclass from its stored JSON form (lists back to tuples; unknown keys ignored)."""
    kw = {}
    for f in cls.__dataclass_fields__.values():
        if f.name in d:
            v = d[f.name]
            kw[f.name] = tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
    return cls(**kw)


def export_weights(net: nn.Module, meta: dict[str, Any], stem: str | Path) -> None:
    """Write ``stem.safetensors`` (fp32 state dict) and ``stem.json`` (model config + ``meta``)."""
    from safetensors.torch import save_file

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().clone() for k, v in net.state_dict().items()}
    tmp = stem.with_name(stem.name + ".tmp.safetensors")
    save_file(tensors, str(tmp))
    os.replace(tmp, stem.with_suffix(".safetensors"))
    info = {"model": net.cfg.to_dict(), **meta}
    stem.with_suffix(".json").write_text(json.dumps(info, indent=2, sort_keys=True))
