"""``depthsync train-normals``: train the small normal estimator (``depthsync-small-normals``).

Example (background, resumable)::

    nohup depthsync train-normals --out train_runs/normals --steps 1500 > train_runs/normals.log 2>&1 &
    nohup depthsync train-normals --out train_runs/normals --resume >> train_runs/normals.log 2>&1 &
    depthsync train-normals --out train_runs/normals --export

The run directory holds ``last.pt`` (full state, every ``--ckpt-minutes`` and at the end),
``best.safetensors`` + ``best.json`` (EMA weights best on validation, with the model config, the
validation figures and the training configuration), ``train_config.json``, ``history.json`` and
``log.txt``. ``--export`` copies ``best`` into the package as the built-in estimator's weights.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from depthsync_flows.cli.train import apply_settings, default_data_root, export_best, run_logged, stored_config


def add_parser(sub: Any) -> None:
    """``depthsync train-normals ...``: every argument after the subcommand goes to :func:`main`."""
    p = sub.add_parser("train-normals", help="train the small normal estimator (depthsync_flows.cli.train_normals)",
                       add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER, help="the trainer's own arguments (see its --help)")


def command(args: argparse.Namespace) -> int:
    """Run the trainer on ``args.args`` (looked up by module name at call time, as ``train`` does)."""
    trainer = importlib.import_module(__name__)
    return int(trainer.main(list(args.args)) or 0)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="depthsync train-normals",
                                description="train the small normal estimator (depthsync-small-normals)")
    p.add_argument("--out", default="train_runs/normals", help="run directory (checkpoints, best weights, log)")
    p.add_argument("--data-root", default=None,
                   help="the shared data folder (default: ../shared/data next to the checkout)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/last.pt with the configuration stored there")
    p.add_argument("--steps", type=int, default=None, help="total optimiser steps (default 2000)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--batch", type=int, default=None, help="frames per batch (default 16)")
    p.add_argument("--real-fraction", type=float, default=None, help="fraction of frames from real sequences")
    p.add_argument("--no-real", action="store_true", help="train on synthetic scenes only")
    p.add_argument("--val-every", type=int, default=None)
    p.add_argument("--ckpt-minutes", type=float, default=None)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="any NormalTrainConfig field")
    p.add_argument("--stop-after", type=int, default=None, help="stop after this many steps in this invocation")
    p.add_argument("--export", action="store_true", help="copy OUT/best.* to the package weights and exit")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(list(argv) if argv is not None else None)
    out = Path(args.out)
    if args.export:
        from depthsync_plugins.builtin.normals import NORMALS_WEIGHTS_STEM

        return export_best(out, NORMALS_WEIGHTS_STEM, "depthsync train-normals")

    import torch

    from depthsync_tasks.training.normals import NormalTrainConfig, NormalTrainer

    threads = args.threads or 1
    torch.set_num_threads(threads)
    try:
        cfg = stored_config(NormalTrainConfig, out, args.resume, args.steps, "depthsync train-normals")
    except ValueError as exc:  # a checkpoint that is not plain data: refused, nothing of it ran
        print(f"depthsync train-normals: {exc}", file=sys.stderr)
        return 2
    if cfg is None:
        cfg = NormalTrainConfig(out_dir=str(out), data_root=args.data_root or default_data_root())
        for name in ("steps", "seed", "lr", "batch", "real_fraction", "val_every", "ckpt_minutes"):
            v = getattr(args, name)
            if v is not None:
                setattr(cfg, name, v)
        if args.no_real:
            cfg.use_real = False
        err = apply_settings(cfg, args.set)
        if err:
            print(f"depthsync train-normals: {err}", file=sys.stderr)
            return 2
    cfg.out_dir = str(out)
    cfg.threads = threads

    def body(log: Callable[[str], None]) -> str:
        tr = NormalTrainer(cfg, log=log).run(resume=args.resume, stop_after=args.stop_after)
        return f"stopped at step {tr.step}; best validation score {tr.best:.3f} deg at step {tr.best_step}"

    return run_logged(out, body)


if __name__ == "__main__":
    sys.exit(main())
