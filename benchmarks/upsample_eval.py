"""Joint bilateral and guided vs bilinear upsampling of the default model's prediction to the input's 480x640,
against ground truth on the shared 7-Scenes RedKitchen and TUM fr1_rpy frames.

The prediction: the ``baseline`` preset with the default model (``depthsync-small``, 96x128),
windows 90 / overlap 25, through ``depthsync_tasks.method.sampler`` on the first ``--frames``
frames. The same disparity is then upsampled two ways to 480x640:

* ``bilinear``: ``depthsync_tasks.outputs.upsample.upsample_bilinear``;
* ``joint_bilateral``: ``upsample_joint_bilateral`` at ``JBU_DEFAULTS`` (what the export uses:
  gated, bilinear on smooth surfaces; its parameters were chosen on training sequences by
  ``benchmarks/studies/upsample_tune``);
* ``joint_bilateral_plain``: the same without the gate (``gate_tau=None``), Kopf et al.'s method;
* ``guided``: ``upsample_guided``, the colour guided filter's coefficients applied to the
  full-resolution RGB (radius 4, eps 1e-3), for comparison.

The same three upsamplers are also applied to the **oracle**: the ground-truth disparity
area-averaged to the model's resolution (what a perfect model would give), which shows what each
upsampler does where the low-resolution input has real depth edges.

Besides the two real sequences, ``--synthetic N`` (default 2) held-out synthetic rooms rendered at
480x640 (seeds 9,200,000 + i, far from the training scenes), whose depth is exactly registered to
the RGB; the real sensors' is not. ``registration`` reports, per sequence, where the ground-truth
depth edges best meet the image edges: the shift (dx, dy) of the depth-edge pixels, within
+-25 px, that maximises the mean image gradient magnitude there (normalised by the frame's mean),
and that mean at the best shift and at no shift. An RGB-guided upsampler puts depth edges on the
image edges, so where the sensor's depth is offset from the image, the ground truth marks its
edges as errors.

Metrics, for each: the standard global alignment (one least-squares scale and shift per video in
disparity space, ``evaluation.metrics.align_disparity_global``), then AbsRel and delta1 over all
valid pixels, and the **edge AbsRel**: AbsRel over the valid pixels within 2 px (a 5x5
neighbourhood) of a ground-truth depth edge, an edge being a pair of 4-neighbours whose valid
GT depths differ by more than 10 %.

    python -m benchmarks.upsample_eval --frames 80 --out benchmarks/results/upsample_eval.json
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

from benchmarks.common import data_root, write_json

SEQUENCES = {"7scenes_redkitchen": "7scenes_redkitchen", "tum_fr1_rpy": "tum_fr1_rpy"}


def edge_band(gt: np.ndarray, jump: float = 0.10, radius: int = 2) -> np.ndarray:
    """bool ``[T,H,W]``: valid GT pixels within ``radius`` px of a depth edge (4-neighbours
    whose valid depths differ by more than ``jump``, relative to the nearer one)."""
    import cv2

    valid = np.isfinite(gt) & (gt > 0)
    edges = np.zeros(gt.shape, bool)
    for axis in (1, 2):
        a = np.take(gt, range(0, gt.shape[axis] - 1), axis=axis)
        b = np.take(gt, range(1, gt.shape[axis]), axis=axis)
        va = np.take(valid, range(0, gt.shape[axis] - 1), axis=axis)
        vb = np.take(valid, range(1, gt.shape[axis]), axis=axis)
        with np.errstate(divide="ignore", invalid="ignore"):
            e = va & vb & (np.abs(a - b) / np.minimum(a, b) > jump)
        sl_a = [slice(None)] * 3
        sl_b = [slice(None)] * 3
        sl_a[axis] = slice(0, gt.shape[axis] - 1)
        sl_b[axis] = slice(1, gt.shape[axis])
        edges[tuple(sl_a)] |= e
        edges[tuple(sl_b)] |= e
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    band = np.stack([cv2.dilate(f.astype(np.uint8), kernel) > 0 for f in edges])
    return band & valid


def oracle_disparity(depth: np.ndarray, h: int, w: int) -> np.ndarray:
    """GT disparity ``[T,H,W]`` area-averaged to ``h x w`` over valid pixels (holes in-filled by
    the valid pixels' mean of the same low-resolution cell, or the frame mean)."""
    valid = depth > 0
    disp = np.where(valid, 1.0 / np.where(valid, depth, 1.0), 0.0).astype(np.float32)
    d = F.adaptive_avg_pool2d(torch.from_numpy(disp)[:, None], (h, w))[:, 0]
    c = F.adaptive_avg_pool2d(torch.from_numpy(valid.astype(np.float32))[:, None], (h, w))[:, 0]
    out = d / c.clamp_min(1e-6)
    frame_mean = (d.sum((1, 2)) / c.sum((1, 2)).clamp_min(1e-6))[:, None, None]
    return torch.where(c > 0, out, frame_mean).numpy()


def metrics(pred_disp: np.ndarray, gt: np.ndarray, band: np.ndarray) -> dict:
    from depthsync_tasks.evaluation.alignment import align_disparity_global
    from depthsync_tasks.evaluation.metrics import abs_rel, delta1

    aligned, params = align_disparity_global(pred_disp, gt, None, "disparity", None)
    valid = np.isfinite(gt) & (gt > 0) & (gt <= params["max_depth"])
    return {"abs_rel": abs_rel(aligned, gt, valid), "delta1": delta1(aligned, gt, valid),
            "edge_abs_rel": abs_rel(aligned, gt, band & valid), "edge_delta1": delta1(aligned, gt, band & valid)}


def registration(frames_u8: np.ndarray, gt: np.ndarray, radius: int = 25, every: int = 6) -> dict:
    """Where the GT depth edges best meet the image edges (see the module docstring), over every
    ``every``-th frame: ``{"best_shift": [dx, dy], "gradient_at_best": g, "gradient_at_zero": g0}``."""
    import cv2

    idx = np.arange(0, len(frames_u8), every)
    band = edge_band(gt[idx], radius=0)
    R = radius
    acc = np.zeros((2 * R + 1, 2 * R + 1))
    for k, t in enumerate(idx):
        g = cv2.cvtColor(frames_u8[t], cv2.COLOR_RGB2GRAY).astype(np.float32)
        mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
        mag /= mag.mean() + 1e-6
        ys, xs = np.nonzero(band[k])
        H, W = g.shape
        for i, dy in enumerate(range(-R, R + 1)):
            for j, dx in enumerate(range(-R, R + 1)):
                y, x = ys + dy, xs + dx
                ok = (y >= 0) & (y < H) & (x >= 0) & (x < W)
                if ok.any():
                    acc[i, j] += mag[y[ok], x[ok]].mean()
    acc /= max(len(idx), 1)
    i, j = np.unravel_index(int(acc.argmax()), acc.shape)
    return {"best_shift": [int(j - R), int(i - R)], "gradient_at_best": round(float(acc[i, j]), 3),
            "gradient_at_zero": round(float(acc[R, R]), 3)}


def synthetic_sequences(n: int, frames: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``n`` held-out synthetic rooms at 480x640: (name, rgb uint8, depth)."""
    from depthsync_tasks.inputs.synthetic import render_scene

    out = []
    for i in range(n):
        sc = render_scene(9_200_000 + i, num_frames=frames, height=480, width=640)
        out.append((f"synthetic_{9_200_000 + i}", sc.rgb, sc.depth.astype(np.float32)))
    return out


def predict(model, frames_u8: np.ndarray, window: int, overlap: int) -> tuple[np.ndarray, float]:
    """Baseline windowed prediction at the model's resolution -> (disparity [T,h,w], seconds)."""
    import cv2

    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.video import run_windows
    from depthsync_tasks.method.windows import plan_windows

    h, w = model.default_resolution
    small = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames_u8])
    rgb = torch.from_numpy(small).permute(0, 3, 1, 2).float() / 255.0
    windows = plan_windows(rgb.shape[0], window, overlap)
    t0 = time.perf_counter()
    values = run_windows(model, rgb, get_preset("baseline"), windows=windows, seed=0).values.numpy()
    return values, time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=80, help="first N frames of each sequence (default 80)")
    p.add_argument("--data-root", default=None)
    p.add_argument("--window", type=int, default=90)
    p.add_argument("--overlap", type=int, default=25)
    p.add_argument("--radius", type=int, default=None,
                   help="guided filter radius in processing pixels (default: the export's)")
    p.add_argument("--eps", type=float, default=None, help="guided filter eps (default: the export's)")
    p.add_argument("--synthetic", type=int, default=2,
                   help="held-out synthetic rooms at 480x640 (default 2; 0 for none)")
    p.add_argument("--synthetic-frames", type=int, default=24, help="frames of each synthetic room (default 24)")
    p.add_argument("--out", default="benchmarks/results/upsample_eval.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    root = data_root(args.data_root, "upsample_eval")

    from depthsync_plugins.builtin.small import SmallDepthModel

    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.outputs.upsample import (
        GUIDED_DEFAULTS,
        JBU_DEFAULTS,
        upsample_bilinear,
        upsample_guided,
        upsample_joint_bilateral,
    )

    model = SmallDepthModel()
    eps = GUIDED_DEFAULTS["eps"] if args.eps is None else args.eps
    report = {"command": "python -m benchmarks.upsample_eval " + " ".join(sys.argv[1:] if argv is None else argv),
              "model": f"{model.name} {model.version}", "preset": "baseline",
              "processing": list(model.default_resolution),
              "window": args.window, "overlap": args.overlap, "frames": args.frames,
              "alignment": "global least-squares scale+shift in disparity space per method",
              "edge": "valid GT pixels within 2 px of a 4-neighbour GT depth jump > 10 %", "results": {}}
    def sequences():
        for name, folder in SEQUENCES.items():
            vi = open_input(root / folder, max_frames=args.frames)
            yield name, vi.frames, vi.gt_depth
        yield from synthetic_sequences(args.synthetic, args.synthetic_frames)

    for name, frames, gt in sequences():
        H, W = frames.shape[1:3]
        disp, seconds = predict(model, frames, args.window, args.overlap)
        band = edge_band(gt)
        radius = GUIDED_DEFAULTS["radius"] if args.radius is None else args.radius
        t0 = time.perf_counter()
        bil = upsample_bilinear(disp, H, W)
        t_bil = time.perf_counter() - t0
        t0 = time.perf_counter()
        gui = upsample_guided(disp, frames, radius=radius, eps=eps)
        t_gui = time.perf_counter() - t0
        t0 = time.perf_counter()
        jbu = upsample_joint_bilateral(disp, frames)
        t_jbu = time.perf_counter() - t0
        jbp = upsample_joint_bilateral(disp, frames, gate_tau=None)
        res = {"frames": int(gt.shape[0]), "resolution": [int(H), int(W)], "edge_pixels": int(band.sum()),
               "predict_seconds": round(seconds, 1), "radius": radius, "eps": eps, "jbu": dict(JBU_DEFAULTS),
               "bilinear": {**metrics(bil, gt, band), "seconds": round(t_bil, 2)},
               "joint_bilateral": {**metrics(jbu, gt, band), "seconds": round(t_jbu, 2)},
               "joint_bilateral_plain": metrics(jbp, gt, band),
               "guided": {**metrics(gui, gt, band), "seconds": round(t_gui, 2)},
               "registration": registration(frames, gt)}
        h, w = disp.shape[1:]
        oracle = oracle_disparity(gt, h, w)
        res["oracle"] = {"bilinear": metrics(upsample_bilinear(oracle, H, W), gt, band),
                         "joint_bilateral": metrics(upsample_joint_bilateral(oracle, frames), gt, band),
                         "joint_bilateral_plain": metrics(upsample_joint_bilateral(oracle, frames, gate_tau=None),
                                                          gt, band),
                         "guided": metrics(upsample_guided(oracle, frames, radius=radius, eps=eps), gt, band)}
        report["results"][name] = res
        print(f"{name}: GT depth edges meet the image edges best at shift {res['registration']['best_shift']} px "
              f"(gradient {res['registration']['gradient_at_best']} there, "
              f"{res['registration']['gradient_at_zero']} at no shift)")
        for label, rows in (("model", res), ("oracle", res["oracle"])):
            for method in ("bilinear", "joint_bilateral", "joint_bilateral_plain", "guided"):
                m = rows[method]
                print(f"{name} {H}x{W} {res['frames']} frames  {label:6s} {method:21s}  AbsRel {m['abs_rel']:.5f}  "
                      f"d1 {m['delta1']:.4f}  edge AbsRel {m['edge_abs_rel']:.5f}  edge d1 {m['edge_delta1']:.4f}",
                      flush=True)
    if args.out:
        write_json(args.out, report, indent=2)
        print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
