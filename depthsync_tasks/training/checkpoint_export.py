"""A training checkpoint's EMA weights in the shipped format.

A run saves ``best.safetensors`` only when a validation beats every earlier one; the weights at the end
of its schedule live in ``last.pt``. :func:`export_checkpoint` writes those as ``STEM.safetensors`` +
``STEM.json`` (what ``--model-option weights=STEM.safetensors`` loads)."""
from __future__ import annotations

from pathlib import Path


def export_checkpoint(run: str | Path, stem: str | Path) -> tuple[Path, int]:
    """Export the EMA of ``run`` (a training run's folder holding ``last.pt``, or that file) to
    ``stem.safetensors`` and ``stem.json``; the metadata carries the step, the validation of exactly
    these weights when the run's last one was at that step (else None) and the training configuration.
    Returns the checkpoint read and its step. Raises ``FileNotFoundError`` when there is no checkpoint
    and ``ValueError`` when the file is not a ``depthsync train`` checkpoint."""
    from depthsync_tasks.models.small_depth import SmallModelConfig, SmallVideoDepthNet
    from depthsync_tasks.training.common import export_weights, load_checkpoint_file

    ck_path = Path(run)
    if ck_path.is_dir():
        ck_path = ck_path / "last.pt"
    if not ck_path.is_file():
        raise FileNotFoundError(f"{run}: expected a training run's folder with last.pt (or the file itself), "
                                "found none")
    ck = load_checkpoint_file(ck_path)
    if not isinstance(ck, dict) or "ema" not in ck or "config" not in ck:
        raise ValueError(f"{ck_path}: not a depthsync train checkpoint (no 'ema' / 'config')")
    net = SmallVideoDepthNet(SmallModelConfig.from_dict(ck["config"]["model"]))
    net.load_state_dict(ck["ema"])
    hist = ck["history"]
    # a validation of these weights, not earlier ones
    last = hist[-1] if hist and hist[-1].get("step") == ck["step"] else None
    export_weights(net, {"step": ck["step"], "validation": last, "train_config": ck["config"]}, stem)
    return ck_path, int(ck["step"])
