"""Speed of the geometry guidance (``losses.optimize_depth``) per AdamW iteration.

    python -m benchmarks.geometry_guidance_speed [--frames 24 90] [--height 96] [--width 128] [--iters 10]
                                                 [--threads 1] [--seed 0] [--memory]

For each window length T: a synthetic scene (``synthetic.render_scene``), tracks from
``tracking.LucasKanadeTracker``, the true depth perturbed by a smooth relative error as the
input, the scene's normals as the normal estimate. After a 2-iteration warm-up,
``optimize_depth`` runs once with ``iters=0`` (setup only: PnP poses, pair composition,
precomputation, final loss) and once with ``--iters``; the time per iteration is the difference
divided by ``--iters``. The last column is the cost of one window of T frames with the paper's
schedule (2 guided steps of 80 iterations, setup included). Prints a table; times
depend on the machine and its load (run it on an otherwise idle core for comparable numbers).

``--presets paper,fast``: instead, one window's whole geometry guidance under each named preset
(its guided steps, each with that step's lr, iterations, grid and refinement), timed end to end
``--repeats`` times (median reported), interleaved so that a change of the machine's load hits
every preset alike; the speed-up is against the first preset named.

``DEPTHSYNC_NO_C_KERNELS=1`` times the pure-torch fallback of the losses instead of their C loops.

``--memory``: instead, the paper's window (90 frames at 448x640; 16 rendered frames played back
and forth, so rendering stays short) through 2 iterations, and the process's peak resident
memory before and after ``optimize_depth`` (Linux ``ru_maxrss``).
"""
from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import torch

from depthsync_tasks.inputs.synthetic import render_scene
from depthsync_tasks.method.config import GeometryGuidanceConfig
from depthsync_tasks.method.losses import optimize_depth
from depthsync_tasks.tracking import LucasKanadeTracker


def make_inputs(T: int, H: int, W: int, seed: int, unique: int | None = None):
    """Scene of ``T`` frames (``unique``: render that many and play them back and forth)."""
    scene = render_scene(seed, num_frames=T if unique is None else unique, height=H, width=W)
    order = np.arange(T)
    if unique is not None:
        period = 2 * (unique - 1)
        order = np.minimum(order % period, period - order % period)
    rgb = scene.rgb_float()[order]
    tracks = LucasKanadeTracker().track(rgb)
    depth = torch.from_numpy(scene.depth[order]).float()
    g = torch.Generator().manual_seed(seed)
    coarse = torch.randn(T, 1, 3, 4, generator=g)
    rel_err = torch.nn.functional.interpolate(coarse, size=(H, W), mode="bilinear", align_corners=True)[:, 0]
    noisy = depth * (1.0 + 0.05 * rel_err).clamp_min(0.5)
    normals = torch.from_numpy(scene.normals[order]).float()
    return noisy, rgb, torch.as_tensor(scene.intrinsics), tracks, normals


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def memory_check(seed: int) -> None:
    depth, rgb, K, tracks, normals = make_inputs(90, 448, 640, seed, unique=16)
    before = peak_rss_gb()
    t0 = time.perf_counter()
    _, info = optimize_depth(depth, rgb, K, tracks, normals, GeometryGuidanceConfig(), lr=0.01, iters=2)
    print(f"90 frames at 448x640, {info['pairs']} pairs, 2 iterations in {time.perf_counter() - t0:.1f} s: "
          f"peak RSS {before:.2f} GB before optimize_depth (inputs), {peak_rss_gb():.2f} GB after")


def time_one(T: int, H: int, W: int, iters: int, seed: int) -> dict:
    depth, rgb, K, tracks, normals = make_inputs(T, H, W, seed)
    cfg = GeometryGuidanceConfig()
    optimize_depth(depth, rgb, K, tracks, normals, cfg, lr=0.01, iters=2)  # warm-up (allocator, first calls)
    t0 = time.perf_counter()
    _, info0 = optimize_depth(depth, rgb, K, tracks, normals, cfg, lr=0.01, iters=0)
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, info = optimize_depth(depth, rgb, K, tracks, normals, cfg, lr=0.01, iters=iters)
    full = time.perf_counter() - t0
    per_iter = max(full - setup, 0.0) / max(iters, 1)
    return {
        "T": T, "pairs": info["pairs"], "poses": f"{info['poses_found']}/{info['pose_pairs']}",
        "setup_s": setup, "per_iter_s": per_iter,
        "loss0": info["initial"]["total"], "loss": info["final"]["total"],
        "window_s": 2 * (setup + cfg.iters * per_iter),
    }


def time_presets(names: list[str], T: int, H: int, W: int, seed: int, repeats: int) -> list[dict]:
    from depthsync_tasks.method.presets import get_preset

    depth, rgb, K, tracks, normals = make_inputs(T, H, W, seed)
    cfgs = {n: get_preset(n).geometry for n in names}
    optimize_depth(depth, rgb, K, tracks, normals, cfgs[names[0]], lr=0.01, iters=2)  # warm-up
    times: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(repeats):
        for n, cfg in cfgs.items():
            t0 = time.perf_counter()
            for step in cfg.steps:
                optimize_depth(depth, rgb, K, tracks, normals, cfg, lr=float(cfg.lr[str(step)]))
            times[n].append(time.perf_counter() - t0)
    ref = float(np.median(times[names[0]]))
    out = []
    for n in names:
        med = float(np.median(times[n]))
        cfg = cfgs[n]
        out.append({"preset": n, "T": T, "steps": len(cfg.steps), "iters": cfg.iters,
                    "resolution_factor": cfg.resolution_factor, "refine_iters": cfg.refine_iters,
                    "window_s": med, "all_s": times[n], "speedup": ref / med})
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[24, 90])
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--memory", action="store_true", help="peak memory at the paper's size instead")
    ap.add_argument("--presets", default=None, help="comma-separated presets: time one window's geometry guidance")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.presets:
        names = [n.strip() for n in args.presets.split(",") if n.strip()]
        print(f"one window's geometry guidance at {args.height}x{args.width}, {torch.get_num_threads()} thread(s), "
              f"median of {args.repeats}")
        print(f"{'preset':>10} {'T':>4} {'steps':>5} {'iters':>5} {'grid':>4} {'refine':>6} {'s':>8} {'speed-up':>8}")
        for T in args.frames:
            for r in time_presets(names, T, args.height, args.width, args.seed, args.repeats):
                print(f"{r['preset']:>10} {r['T']:>4} {r['steps']:>5} {r['iters']:>5} {r['resolution_factor']:>4} "
                      f"{r['refine_iters']:>6} {r['window_s']:>8.2f} {r['speedup']:>8.1f}", flush=True)
        return
    if args.memory:
        memory_check(args.seed)
        return
    print(f"optimize_depth at {args.height}x{args.width}, {args.iters} iterations, "
          f"{torch.get_num_threads()} thread(s), torch {torch.__version__}")
    print(f"{'T':>4} {'pairs':>6} {'poses':>7} {'setup s':>8} {'s/iter':>8} {'loss0':>9} {'loss':>9} "
          f"{'2 steps x 80 it, s':>18}")
    for T in args.frames:
        r = time_one(T, args.height, args.width, args.iters, args.seed)
        print(f"{r['T']:>4} {r['pairs']:>6} {r['poses']:>7} {r['setup_s']:>8.3f} {r['per_iter_s']:>8.4f} "
              f"{r['loss0']:>9.4f} {r['loss']:>9.4f} {r['window_s']:>18.1f}", flush=True)


if __name__ == "__main__":
    main()
