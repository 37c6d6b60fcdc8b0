"""``depthsync train``: train the small base model (``depthsync-small``) on this machine.

Example (background, resumable)::

    nohup depthsync train --out train_runs/small --steps 6000 > train_runs/small.log 2>&1 &
    nohup depthsync train --out train_runs/small --resume >> train_runs/small.log 2>&1 &

The run directory holds ``last.pt`` (full state, written every ``--ckpt-minutes``),
``best.safetensors`` + ``best.json`` (EMA weights best on validation, with the model config,
validation figures and the training configuration), ``train_config.json``, ``history.json`` and
``log.txt``. ``--export`` copies ``best`` into the package as the embedded default's weights.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence


def add_parser(sub: Any) -> None:
    """``depthsync train ...``: every argument after the subcommand goes to :func:`main` (the
    command line's ``main`` hands them over before its own parser sees them)."""
    p = sub.add_parser("train", help="train a base model (depthsync_flows.cli.train)", add_help=False)
    p.add_argument("args", nargs=argparse.REMAINDER, help="the trainer's own arguments (see its --help)")


def command(args: argparse.Namespace) -> int:
    """Run the trainer on ``args.args``. The trainer's module is looked up by name at call time, so
    a stand-in registered in ``sys.modules`` (as the tests do) takes its place."""
    trainer = importlib.import_module(__name__)
    return int(trainer.main(list(args.args)) or 0)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="depthsync train", description="train the small base model (depthsync-small)")
    p.add_argument("--out", default="train_runs/small", help="run directory (checkpoints, best weights, log)")
    p.add_argument("--data-root", default=None,
                   help="the shared data folder (default: ../shared/data next to the checkout)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/last.pt with the configuration stored there")
    p.add_argument("--steps", type=int, default=None, help="total optimiser steps (default 6000)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--frames-per-batch", type=int, default=None)
    p.add_argument("--real-fraction", type=float, default=None, help="fraction of clips from real sequences")
    p.add_argument("--no-synthetic", action="store_true", help="train on the real sequences only")
    p.add_argument("--no-tum-rpy", action="store_true", help="leave TUM fr1_rpy out of training")
    p.add_argument("--val-every", type=int, default=None, help="validate every N steps")
    p.add_argument("--ckpt-minutes", type=float, default=None, help="write OUT/last.pt every N minutes")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default 1)")
    p.add_argument("--no-autocast", action="store_true",
                   help="train in float32 (default: bfloat16 autocast where the CPU has AVX-512 or AMX, float32 "
                        "elsewhere)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="any TrainConfig field, e.g. model={...}")
    p.add_argument("--init-from", default=None,
                   help="warm start from a run's last.pt (its EMA weights) or a .safetensors")
    p.add_argument("--stop-after", type=int, default=None, help="stop after this many steps in this invocation")
    p.add_argument("--export", action="store_true", help="copy OUT/best.* to the package weights and exit")
    return p


def default_data_root() -> str:
    """The shared data folder (``depthsync_tasks.inputs.shared_data``), or where it is looked for first."""
    from depthsync_tasks.inputs.shared_data import data_root_candidates, find_data_root

    return str(find_data_root() or data_root_candidates()[0])


def stored_config(cls: Any, out: Path, resume: bool, steps: int | None, prog: str) -> Any | None:
    """With ``--resume`` and ``out/last.pt`` present: the configuration stored there (``steps``, when
    given, extends the run); otherwise None, saying so when ``--resume`` found nothing to resume."""
    from depthsync_tasks.training.common import load_checkpoint_file

    ck = out / "last.pt"
    if not resume:
        return None
    if not ck.exists():
        print(f"{prog}: --resume given but {ck} does not exist: starting a new run")
        return None
    stored = load_checkpoint_file(ck).get("config")
    if not isinstance(stored, dict):
        raise ValueError(f"{ck}: refused: not a depthsync training checkpoint (no stored configuration)")
    cfg = cls.from_dict(stored)
    if steps is not None:  # allow extending a run
        cfg.steps = steps
    return cfg


def export_best(out: Path, stem: str, prog: str) -> int:
    """Copy ``out/best.{safetensors,json}`` to the package's ``weights/<stem>.*`` (exit status)."""
    from depthsync_plugins.builtin.weights import WEIGHTS_DIR

    src = out / "best"
    if not src.with_suffix(".safetensors").exists() or not src.with_suffix(".json").exists():
        print(f"{prog}: no {src}.safetensors and {src}.json to export", file=sys.stderr)
        return 2
    dst = Path(WEIGHTS_DIR) / stem
    for suffix in (".safetensors", ".json"):  # each copy lands under a temporary name first
        tmp = dst.with_name(dst.name + ".tmp" + suffix)
        shutil.copyfile(src.with_suffix(suffix), tmp)
        os.replace(tmp, dst.with_suffix(suffix))
    print(f"exported {src}.* -> {dst}.*")
    return 0


def apply_settings(cfg: Any, items: Sequence[str]) -> str | None:
    """``--set KEY=JSON`` items onto the dataclass ``cfg`` (dicts merge, lists become tuples where the
    field is a tuple); returns an error message, or None."""
    for item in items:
        if "=" not in item:
            return f"--set expects KEY=JSON, got {item!r}"
        k, v = item.split("=", 1)
        if k not in type(cfg).__dataclass_fields__:
            return f"unknown training setting {k!r}"
        try:
            val = json.loads(v)
        except json.JSONDecodeError:
            return f"--set {k}: {v!r} is not JSON"
        cur = getattr(cfg, k)
        if isinstance(cur, dict) and isinstance(val, dict):
            val = {**cur, **val}
        elif isinstance(cur, tuple) and isinstance(val, list):
            val = tuple(tuple(x) if isinstance(x, list) else x for x in val)
        setattr(cfg, k, val)
    return None


def run_logged(out: Path, body: Callable[[Callable[[str], None]], str]) -> int:
    """Run ``body(log)`` with a log that prints and appends to ``out/log.txt``; ``body`` returns the
    closing line. Bad input ends in exit status 2, Ctrl-C in 130, both logged."""
    out.mkdir(parents=True, exist_ok=True)
    log_file = open(out / "log.txt", "a", buffering=1)

    def log(msg: str) -> None:
        line = f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {msg}"
        print(line, flush=True)
        log_file.write(line + "\n")

    try:
        log(body(log))
    except (ValueError, FileNotFoundError) as exc:
        log(f"error: {exc}")
        return 2
    except KeyboardInterrupt:
        log("interrupted: resume with --resume (the last checkpoint is OUT/last.pt)")
        return 130
    finally:
        log_file.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(list(argv) if argv is not None else None)
    out = Path(args.out)

    if args.export:
        from depthsync_plugins.builtin.small import WEIGHTS_STEM

        return export_best(out, WEIGHTS_STEM, "depthsync train")

    import torch

    from depthsync_tasks.training import TrainConfig, Trainer

    threads = args.threads or 1
    torch.set_num_threads(threads)
    try:
        cfg = stored_config(TrainConfig, out, args.resume, args.steps, "depthsync train")
    except ValueError as exc:  # a checkpoint that is not plain data: refused, nothing of it ran
        print(f"depthsync train: {exc}", file=sys.stderr)
        return 2
    if cfg is None:
        cfg = TrainConfig(out_dir=str(out), data_root=args.data_root or default_data_root())
        for key, attr in (
            ("steps", "steps"),
            ("seed", "seed"),
            ("lr", "lr"),
            ("frames_per_batch", "frames_per_batch"),
            ("real_fraction", "real_fraction"),
            ("val_every", "val_every"),
            ("ckpt_minutes", "ckpt_minutes"),
        ):
            v = getattr(args, key)
            if v is not None:
                setattr(cfg, attr, v)
        if args.init_from:
            cfg.init_from = args.init_from
        if args.no_synthetic:
            cfg.synthetic = {**cfg.synthetic, "enabled": False}
        if args.no_tum_rpy:
            cfg.include_tum_rpy = False
        if args.no_autocast:
            cfg.autocast = False
        err = apply_settings(cfg, args.set)
        if err:
            print(f"depthsync train: {err}", file=sys.stderr)
            return 2
    cfg.out_dir = str(out)
    cfg.threads = threads
    if cfg.synthetic.get("cache_dir") is None:
        cfg.synthetic = {**cfg.synthetic, "cache_dir": str(out / "synthetic_cache")}

    def body(log: Callable[[str], None]) -> str:
        st = Trainer(cfg, log=log).run(resume=args.resume, stop_after=args.stop_after)
        return f"stopped at step {st.step}; best validation score {st.best:.4f} at step {st.best_step}"

    return run_logged(out, body)


if __name__ == "__main__":
    sys.exit(main())
