"""``depthsync export-weights RUN STEM``: a training run's weights in the shipped format.

A run of ``depthsync train`` keeps ``best.safetensors`` only when a validation beats every earlier
one; the weights at the end of its schedule are the EMA in ``RUN/last.pt``. This writes those as
``STEM.safetensors`` + ``STEM.json`` (:func:`depthsync_tasks.training.checkpoint_export.export_checkpoint`),
which ``--model-option weights=STEM.safetensors`` loads.
"""
from __future__ import annotations

import argparse
from typing import Any

from depthsync_flows.cli.common import UsageError


def add_parser(sub: Any) -> None:
    p = sub.add_parser("export-weights", help="a training run's EMA weights (RUN/last.pt) in the shipped format")
    p.add_argument("run", help="a training run's folder (holding last.pt) or a last.pt file")
    p.add_argument("stem", help="the output path without suffix (STEM.safetensors and STEM.json are written)")
    p.add_argument("--debug", action="store_true")


def command(args: argparse.Namespace) -> int:
    from depthsync_tasks.training.checkpoint_export import export_checkpoint

    try:
        ck_path, step = export_checkpoint(args.run, args.stem)
    except (FileNotFoundError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    print(f"{ck_path}: step {step} -> {args.stem}.safetensors")
    return 0
