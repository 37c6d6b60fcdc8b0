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
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Sequence


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="depthsync train", description="train the small base model (depthsync-small)")
    p.add_argument("--out", default="train_runs/small", help="run directory (checkpoints, best weights, log)")
    p.add_argument("--data-root", default=None, help="the shared data folder (default: ../shared/data next to the checkout)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt with the configuration stored there")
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
    p.add_argument("--no-autocast", action="store_true", help="train in float32 instead of bfloat16 autocast")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="any TrainConfig field, e.g. model={...}")
    p.add_argument("--init-from", default=None, help="warm start from a run's last.pt (its EMA weights) or a .safetensors")
    p.add_argument("--stop-after", type=int, default=None, help="stop after this many steps in this invocation")
    p.add_argument("--export", action="store_true", help="copy OUT/best.* to the package weights and exit")
    return p


def _default_data_root() -> str:
    here = Path(__file__).resolve().parent.parent
    for cand in (here.parent / "shared" / "data", Path.cwd().parent / "shared" / "data"):
        if cand.exists():
            return str(cand)
    return str(here.parent / "shared" / "data")


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(list(argv) if argv is not None else None)
    out = Path(args.out)

    if args.export:
        from depthsync_plugins.builtin.small import WEIGHTS_DIR, WEIGHTS_STEM

        src = out / "best"
        if not src.with_suffix(".safetensors").exists():
            print(f"depthsync train: no {src}.safetensors to export", file=sys.stderr)
            return 2
        dst = Path(WEIGHTS_DIR) / WEIGHTS_STEM
        shutil.copyfile(src.with_suffix(".safetensors"), dst.with_suffix(".safetensors"))
        shutil.copyfile(src.with_suffix(".json"), dst.with_suffix(".json"))
        print(f"exported {src}.* -> {dst}.*")
        return 0

    import torch

    from depthsync_tasks.training import TrainConfig, Trainer

    threads = args.threads or 1
    torch.set_num_threads(threads)
    if args.resume and (out / "last.pt").exists():
        stored = torch.load(out / "last.pt", map_location="cpu", weights_only=False)["config"]
        cfg = TrainConfig.from_dict(stored)
        if args.steps is not None:  # allow extending a run
            cfg.steps = args.steps
    else:
        if args.resume:
            print(f"depthsync train: --resume given but {out / 'last.pt'} does not exist: starting a new run")
        cfg = TrainConfig(out_dir=str(out), data_root=args.data_root or _default_data_root())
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
        for item in args.set:
            if "=" not in item:
                print(f"depthsync train: --set expects KEY=JSON, got {item!r}", file=sys.stderr)
                return 2
            k, v = item.split("=", 1)
            if k not in TrainConfig.__dataclass_fields__:
                print(f"depthsync train: unknown training setting {k!r}", file=sys.stderr)
                return 2
            val = json.loads(v)
            cur = getattr(cfg, k)
            if isinstance(cur, dict) and isinstance(val, dict):
                val = {**cur, **val}
            elif isinstance(cur, tuple):
                val = tuple(tuple(x) if isinstance(x, list) else x for x in val)
            setattr(cfg, k, val)
    cfg.out_dir = str(out)
    cfg.threads = threads
    if cfg.synthetic.get("cache_dir") is None:
        cfg.synthetic = {**cfg.synthetic, "cache_dir": str(out / "synthetic_cache")}
    out.mkdir(parents=True, exist_ok=True)
    log_file = open(out / "log.txt", "a", buffering=1)

    def log(msg: str) -> None:
        line = f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {msg}"
        print(line, flush=True)
        log_file.write(line + "\n")

    try:
        trainer = Trainer(cfg, log=log)
        st = trainer.run(resume=args.resume, stop_after=args.stop_after)
        log(f"stopped at step {st.step}; best validation score {st.best:.4f} at step {st.best_step}")
    except (ValueError, FileNotFoundError) as exc:
        log(f"error: {exc}")
        return 2
    except KeyboardInterrupt:
        log("interrupted: resume with --resume (the last checkpoint is OUT/last.pt)")
        return 130
    finally:
        log_file.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
