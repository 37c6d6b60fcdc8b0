"""Export the EMA weights of a training checkpoint (``RUN/last.pt``) as ``STEM.safetensors`` + ``STEM.json``.

A run saves ``best.safetensors`` only when a validation beats every earlier one; the weights at the end of
its schedule live in ``last.pt``. This writes them in the shipped format, so that
``benchmarks/small_model_diagnose.py --checks val --weights STEM.safetensors`` and ``--model-option
weights=STEM.safetensors`` can use them.

    python benchmarks/export_checkpoint.py RUN_DIR STEM
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a training run's folder (holding last.pt) or a last.pt file")
    p.add_argument("stem", help="output path without suffix")
    a = p.parse_args(argv)
    ck_path = Path(a.run)
    if ck_path.is_dir():
        ck_path = ck_path / "last.pt"
    if not ck_path.is_file():
        p.error(f"{a.run}: expected a training run's folder with last.pt (or the file itself), found none")
    import torch

    from depthsync_tasks.models.small_depth import SmallModelConfig, SmallVideoDepthNet
    from depthsync_tasks.training.common import export_weights

    ck = torch.load(ck_path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or "ema" not in ck or "config" not in ck:
        p.error(f"{ck_path}: not a depthsync train checkpoint (no 'ema' / 'config')")
    net = SmallVideoDepthNet(SmallModelConfig.from_dict(ck["config"]["model"]))
    net.load_state_dict(ck["ema"])
    hist = ck["history"]
    last = hist[-1] if hist and hist[-1].get("step") == ck["step"] else None  # a validation of these weights, not earlier ones
    export_weights(net, {"step": ck["step"], "validation": last, "train_config": ck["config"]}, a.stem)
    print(f"{ck_path}: step {ck['step']} -> {a.stem}.safetensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
