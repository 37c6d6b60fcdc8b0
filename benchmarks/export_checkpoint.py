"""Export the EMA weights of a training checkpoint (``RUN/last.pt``) as ``STEM.safetensors`` + ``STEM.json``.

A run saves ``best.safetensors`` only when a validation beats every earlier one; the weights at the end of
its schedule live in ``last.pt``. This writes them in the shipped format
(``depthsync_tasks.training.checkpoint_export.export_checkpoint``), so that
``python -m benchmarks.studies.small_model_diagnose.small_model_diagnose --checks val --weights STEM.safetensors``
and ``--model-option weights=STEM.safetensors`` can use them.

    python -m benchmarks.export_checkpoint RUN_DIR STEM
"""
from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    from depthsync_tasks.training.checkpoint_export import export_checkpoint

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a training run's folder (holding last.pt) or a last.pt file")
    p.add_argument("stem", help="output path without suffix")
    a = p.parse_args(argv)
    try:
        ck_path, step = export_checkpoint(a.run, a.stem)
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    print(f"{ck_path}: step {step} -> {a.stem}.safetensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
