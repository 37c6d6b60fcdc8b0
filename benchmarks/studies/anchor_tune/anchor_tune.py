"""Settings of ``post.anchor`` (the ``known-cameras`` preset) on the held-out validation walkthroughs
(synthetic seeds 9_100_000..9_100_003, 180 frames, two 90-frame windows each; never trained on, not
the benchmark's seed 910001): for each smoothing width and prior weight, the windows' AbsRel after
anchoring to the tracks triangulated with the true cameras, the frame-to-frame jitter of the
per-frame scale to the ground truth (std of its log differences) and its spread (std of its log),
against the model's own. With ``--cache DIR`` the predictions and tracks are kept there for the next run.

``--geometry`` measures instead what the post geometry adds to the anchored windows (``known-cameras``
with ``post.geometry``): the geometry losses on the anchored depth under the true poses
(``geometry.poses=input``) or under PnP poses, with AbsRel, MFC (ground-truth poses, each window aligned
on its own) and the scale jitter.

    python -m benchmarks.studies.anchor_tune.anchor_tune [--weights PATH] [--cache DIR] [--out FILE]
        [--geometry [--set KEY=JSON] [--poses input,pnp]]
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path

import numpy as np
import torch


def _windows(weights, cache: Path | None, walks: int = 4, frames: int = 180, L: int = 90):
    path = cache / "anchor_tune_windows_rgb.pkl" if cache is not None else None
    if path is not None and path.exists():
        return pickle.loads(path.read_bytes())
    from depthsync_plugins.builtin.small import SmallDepthModel

    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough
    from depthsync_tasks.models.small_depth import euler_sample
    from depthsync_tasks.tracking.opencv import LucasKanadeTracker

    model = SmallDepthModel(weights=weights, precision="fp32")
    H, W = model.net.cfg.height, model.net.cfg.width
    items = []
    for sd in range(9_100_000, 9_100_000 + walks):
        sc = render_walkthrough(sd, num_frames=frames, height=H, width=W, rooms=2)
        for a in range(0, frames - L + 1, L):
            rgb = torch.from_numpy(sc.rgb[a : a + L]).permute(0, 3, 1, 2).float() / 255
            p = euler_sample(model.net, rgb, 5, generator=torch.Generator().manual_seed(a)).numpy()
            tr = LucasKanadeTracker().track(rgb)
            items.append((p, np.asarray(tr.points), np.asarray(tr.visible), sc.intrinsics,
                          np.linalg.inv(sc.poses[a : a + L]), sc.depth[a : a + L], sc.rgb[a : a + L]))
    if path is not None:
        cache.mkdir(parents=True, exist_ok=True)
        path.write_bytes(pickle.dumps(items))
    return items


def _scale_jitter(q: np.ndarray, g: np.ndarray) -> tuple[float, float]:
    """(std of the frame-to-frame log differences, std) of the per-frame scale of ``q`` to ``1/g``
    after one alignment of the window."""
    v = g > 0
    (a, b), *_ = np.linalg.lstsq(np.stack([q[v], np.ones(v.sum())], 1), 1 / g[v], rcond=None)
    al = a * q + b
    ls = np.array([np.median(np.log(np.maximum(al[t][v[t]], 1e-6) * g[t][v[t]])) for t in range(len(q))])
    return float(np.std(np.diff(ls))), float(np.std(ls))


def _window_mfc(q: np.ndarray, g: np.ndarray, c2w: np.ndarray, K: np.ndarray) -> float:
    """MFC (ground-truth poses) of disparity ``q`` after one alignment of the window to ``1/g``."""
    from depthsync_tasks.evaluation.alignment import align_disparity_global
    from depthsync_tasks.evaluation.metrics import mfc

    return float(mfc(align_disparity_global(q, g)[0], c2w, K)["mfc"])


def _geometry(items, out: str | None, overrides: dict | None = None, poses: tuple[str, ...] = ("input", "pnp")) -> int:
    """The anchored windows with and without the post geometry (true poses, PnP poses), the
    configuration ``known-cameras`` with ``overrides``."""
    from depthsync_tasks.method import guidance
    from depthsync_tasks.method.anchoring import anchor_window
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.protocols import Tracks
    from depthsync_tasks.training import aligned_depth_metrics

    cfg = get_preset("known-cameras").override({"post.geometry": True, **(overrides or {})})
    lr = float(cfg.geometry.lr["-1"])
    variants = {"model": None, "anchored": "none", "anchored + geometry, true poses": "input",
                "anchored + geometry, PnP poses": "pnp"}
    variants = {k: v for k, v in variants.items() if v in (None, "none", *poses)}
    sums: dict[str, list] = {}
    for pred, pts, vis, K, w2c, g, rgb8 in items:
        c2w = np.linalg.inv(w2c)
        rgb = torch.from_numpy(rgb8).permute(0, 3, 1, 2).double() / 255
        tracks = Tracks(pts, vis)
        values = torch.from_numpy(np.asarray(pred, dtype=np.float64))
        for name, mode in variants.items():
            if mode is None:
                q = values.numpy()
            else:
                def refine(v, known=(c2w if mode == "input" else None)):
                    return guidance.optimize_values(v, "disparity", rgb, K, tracks, None, cfg.geometry, lr,
                                                    cfg.post.geometry_iters, poses=known)
                q = anchor_window(values, "disparity", tracks, K, c2w, cfg.post, None,
                                  refine=None if mode == "none" else refine)[0].numpy()
            sums.setdefault(name, []).append((aligned_depth_metrics(q, g)["abs_rel"], _window_mfc(q, g, c2w, K),
                                              *_scale_jitter(q, g)))
    rows = []
    for name, m in sums.items():
        r = dict(zip(("abs_rel", "mfc", "scale_jitter", "scale_spread"), np.mean(m, 0).tolist()))
        rows.append({"variant": name, **r})
        print(f"{name:34s} AbsRel {r['abs_rel']:.4f}  MFC {r['mfc']:.4f}  scale jitter {r['scale_jitter']:.4f}  "
              f"spread {r['scale_spread']:.4f}", flush=True)
    if out:
        Path(out).write_text(json.dumps({"windows": len(items), "lr": lr, "iters": cfg.post.geometry_iters,
                                         "overrides": overrides or {}, "rows": rows}, indent=1))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", default=None)
    p.add_argument("--cache", default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--geometry", action="store_true", help="measure the post geometry on anchored windows")
    p.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                   help="with --geometry: override a configuration value of known-cameras (value as JSON)")
    p.add_argument("--poses", default="input,pnp", help="with --geometry: which poses to run (input, pnp)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from depthsync_tasks.geometry.triangulation import anchor_values, triangulate_tracks
    from depthsync_tasks.training import aligned_depth_metrics

    items = _windows(args.weights, Path(args.cache) if args.cache else None)
    if args.geometry:
        overrides = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.set)}
        return _geometry(items, args.out, overrides, tuple(args.poses.split(",")))
    model = [(aligned_depth_metrics(it[0], it[5])["abs_rel"], *_scale_jitter(it[0], it[5])) for it in items]
    rows = [{"variant": "model", **dict(zip(("abs_rel", "scale_jitter", "scale_spread"), np.mean(model, 0).tolist()))}]
    print(f"model                    AbsRel {rows[0]['abs_rel']:.4f}  scale jitter {rows[0]['scale_jitter']:.4f}  "
          f"spread {rows[0]['scale_spread']:.4f}")
    for smooth in (0, 1, 2, 4, 8):
        for prior in (0, 8):
            m = []
            for pred, pts, vis, K, w2c, g, _ in items:
                X, ok = triangulate_tracks(pts, vis, K, w2c)
                q, _ = anchor_values(pred, pts, vis, K, w2c, X, ok, smooth_frames=smooth, prior_points=prior)
                m.append((aligned_depth_metrics(q, g)["abs_rel"], *_scale_jitter(q, g)))
            r = dict(zip(("abs_rel", "scale_jitter", "scale_spread"), np.mean(m, 0).tolist()))
            rows.append({"variant": "anchored", "smooth_frames": smooth, "prior_points": prior, **r})
            print(f"smooth {smooth:2d} prior {prior:2d}       AbsRel {r['abs_rel']:.4f}  scale jitter "
                  f"{r['scale_jitter']:.4f}  spread {r['scale_spread']:.4f}", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"windows": len(items), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
