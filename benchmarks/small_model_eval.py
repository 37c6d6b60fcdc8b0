"""Accuracy and speed of the small base model (``depthsync-small``) on the real sequences.

Single-model windowed baseline (DepthCrafter's procedure: overlap initialised from the previous
window, latents blended linearly, no guidance) through ``depthsync_tasks.method.sampler``, on the first
``--frames`` frames of 7-Scenes RedKitchen (evaluation only) and TUM fr1_rpy (used in training of
the shipped weights: its figures are training-set figures) and, with ``--datasets sun3d1,sun3d2``, the
SUN3D fragments that the training runs validate on (held out of training). Prediction at the model's
resolution, upsampled bilinearly to the ground truth's 480x640, then the protocol of docs/usage.md
(Evaluation): one least-squares scale and shift per video in disparity space (prediction to
1/GT), depth clipped to [1e-3, max depth], AbsRel and delta1 (and the per-window alignment variant).

Reference priors through the same alignment: ``constant`` (the same disparity everywhere, i.e. the
mean-disparity depth) and ``bottom`` (disparity growing linearly toward the bottom of the image).
Beside AbsRel / delta1: the per-frame correlation with the true disparity and the frame scale spread
(``depthsync_tasks.evaluation.metrics.consistency``); a prior that follows the image rows can score
well on AbsRel and still correlates poorly frame by frame.

    python -m benchmarks.small_model_eval --frames 300 --out runs/small_eval.json
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from benchmarks.common import data_root, load_sequence, write_json


def _resize_rgb(rgb_u8: np.ndarray, hw: tuple[int, int]) -> torch.Tensor:
    import cv2

    h, w = hw
    out = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in rgb_u8])
    return torch.from_numpy(out).permute(0, 3, 1, 2).float() / 255.0  # [T,3,h,w]


def run_windowed(model, rgb: torch.Tensor, window: int, overlap: int, seed: int = 0):
    """Baseline windowed sampling -> (values [T,H,W] numpy, windows, seconds, sampler used)."""
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.windows import plan_windows

    T = rgb.shape[0]
    windows = plan_windows(T, window, overlap)
    t0 = time.perf_counter()
    from depthsync_tasks.method.video import run_windows

    values = run_windows(model, rgb, get_preset("baseline"), windows=windows, seed=seed).values
    used = "depthsync_tasks.method.video.run_windows"
    seconds = time.perf_counter() - t0
    return values.numpy(), windows, seconds, used


def _upsample(values: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    return np.stack([cv2.resize(v.astype(np.float32), (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR) for v in values])


def priors(T: int, hw: tuple[int, int]) -> dict[str, np.ndarray]:
    H, W = hw
    rows = np.linspace(0.0, 1.0, H, dtype=np.float32)[:, None] * np.ones((1, W), np.float32)
    return {
        "constant": np.ones((T, H, W), np.float32),
        "bottom": np.broadcast_to(rows, (T, H, W)).copy(),
    }


def _nearest(gt: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    return np.stack([cv2.resize(g, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST) for g in gt])


def _corr(pred_disp: np.ndarray, gt: np.ndarray, corr_hw: tuple[int, int] = (96, 128)) -> dict:
    """Per-frame Pearson correlation with the true disparity and the frame scale spread
    (``depthsync_tasks.evaluation.metrics.consistency``), at ``corr_hw`` (the processing
    resolution: prediction area-resized, ground truth by nearest neighbour, as the benchmark does;
    at 480x640 a 600-frame video needs more memory than these machines have)."""
    import cv2

    from depthsync_tasks.evaluation.metrics import consistency

    if pred_disp.shape[1:] != tuple(corr_hw):
        pred_disp = np.stack([cv2.resize(p.astype(np.float32), (corr_hw[1], corr_hw[0]), interpolation=cv2.INTER_AREA)
                              for p in pred_disp])
        gt = _nearest(gt, corr_hw)
    c = consistency(pred_disp, gt, pred_space="disparity")
    return {"disparity_corr": c["disparity_corr"], "frame_scale_spread": c["frame_scale_spread"]}


def evaluate(pred_disp: np.ndarray, gt: np.ndarray, windows=None) -> dict:
    from depthsync_tasks.evaluation.metrics import evaluate_depth

    corr = _corr(pred_disp, gt)
    try:
        r = evaluate_depth(pred_disp, gt, pred_space="disparity", windows=windows)
        return {
            "abs_rel": r["abs_rel"],
            "delta1": r["delta1"],
            **corr,
            **({"per_window": {k: r["per_window"][k] for k in ("abs_rel", "delta1")}} if windows else {}),
        }
    except ValueError:
        # a constant prediction: the scale is undetermined; the least-squares fit is the shift alone
        valid = gt > 0
        md = float(gt[valid].max())
        shift = float(np.mean(1.0 / gt[valid]))
        depth = np.clip(1.0 / max(shift, 1.0 / md), 1e-3, md)
        gv = gt[valid]
        rel = float(np.mean(np.abs(depth - gv) / gv))
        d1 = float(np.mean(np.maximum(depth / gv, gv / depth) < 1.25))
        return {"abs_rel": rel, "delta1": d1, **corr}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=300, help="first N frames of each sequence")
    p.add_argument("--datasets", default="7scenes,tum")
    p.add_argument("--data-root", default=None)
    p.add_argument("--weights", default=None, help="a .safetensors of depthsync-small (default: the shipped one)")
    p.add_argument("--window", type=int, default=90)
    p.add_argument("--overlap", type=int, default=25)
    p.add_argument("--precision", default="auto")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--flip-tta", action="store_true",
                   help="average each clean prediction with the mirrored window's (the model option flip_tta)")
    p.add_argument("--resolution", choices=("native", "processing"), default="native",
                   help="native: prediction upsampled bilinearly to the ground truth's 480x640; processing: "
                   "ground truth resized by nearest neighbour to the model's resolution (the benchmark's convention; "
                   "needed for 600 frames within 24 GB)")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    root = data_root(args.data_root, "small_model_eval")

    from depthsync_plugins.builtin.small import SmallDepthModel

    model = SmallDepthModel(weights=args.weights, precision=args.precision, flip_tta=args.flip_tta)
    hw = model.default_resolution
    report = {
        "model": model.name,
        "version": model.version,
        "weights": str(model.weights_path),
        "resolution": list(hw),
        "window": args.window,
        "overlap": args.overlap,
        "frames": args.frames,
        "precision": "bf16 autocast" if model._autocast else "fp32",
        "threads": args.threads,
        "evaluation_resolution": args.resolution,
        "protocol": "global least-squares scale+shift per video in disparity space (pred to 1/GT), "
        "depth clipped to [1e-3, max depth]",
        "results": {},
    }
    for name in args.datasets.split(","):
        seq = load_sequence(name, root, args.frames)
        gt = seq.depth  # [T,480,640] metres
        rgb = _resize_rgb(seq.rgb, hw)
        del seq
        values, windows, seconds, used = run_windowed(model, rgb, args.window, args.overlap, args.seed)
        if args.resolution == "processing":
            gt = _nearest(gt, hw)
            pred = values.astype(np.float32)
        else:
            pred = _upsample(values, gt.shape[1:])
        res = {
            "frames": int(len(gt)),
            "sampler": used,
            "seconds": seconds,
            "fps": len(gt) / seconds,
            "model": evaluate(pred, gt, windows),
            "note": {
                "7scenes": "evaluation only, never used for training or selection",
                "tum": "TUM fr1_rpy was part of the training data",
            }.get(name, "SUN3D validation fragment: held out of training, used for selection"),
        }
        for pname, pd in priors(len(gt), gt.shape[1:]).items():
            res[f"prior_{pname}"] = evaluate(pd, gt)
        report["results"][name] = res
        m = res["model"]
        print(
            f"{name}: {len(gt)} frames, AbsRel {m['abs_rel']:.4f} delta1 {m['delta1']:.3f} "
            f"corr {m['disparity_corr']:.3f} "
            f"(per-window alignment AbsRel {m['per_window']['abs_rel']:.4f}); "
            f"priors AbsRel / delta1 / corr: constant {res['prior_constant']['abs_rel']:.4f} / "
            f"{res['prior_constant']['delta1']:.3f} / "
            f"{res['prior_constant']['disparity_corr']:.3f}, bottom {res['prior_bottom']['abs_rel']:.4f} / "
            f"{res['prior_bottom']['delta1']:.3f} / {res['prior_bottom']['disparity_corr']:.3f}; "
            f"{res['fps']:.2f} frames/s ({used})",
            flush=True,
        )
    if args.out:
        write_json(args.out, report, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
