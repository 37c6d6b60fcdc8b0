"""What limits the small base model: its accuracy against the "bottom" prior on the real training and
validation sequences (never 7-Scenes), per clip, and how much a motion cue could add.

Three checks, each printed as a table:

``clips``   per 24-frame clip (one least-squares scale and shift per clip in disparity, the
            protocol's alignment), the model's AbsRel (5 Euler steps, and 1 step) against the prior
            "disparity grows linearly toward the bottom of the image" on every real sequence of
            ``depthsync_tasks.training.read_training_sets``: on training sequences a model that
            fits its data should beat the prior clearly; on the validation fragments, the gap is
            what transfers.
``motion``  the same prior against a purely geometric cue: DIS optical flow between frames ``t`` and
            ``t + k``, relative pose from the essential matrix (focal length guessed as 0.9 x width),
            inverse depth triangulated per pixel, normalised per frame; rank correlation with the
            ground-truth disparity and AbsRel after per-frame alignment. It tells whether feeding
            motion to the model could help on hand-held video.

``drift``   within-window scale drift on held-out validation walkthroughs (synthetic, seeds
            9_100_000..; never trained on, not the benchmark's): each window of 24, 48 or 90 frames
            sampled alone (5 steps), AbsRel with one scale and shift for the whole window against one
            per frame. A model whose scale holds over the window has a small gap; the gap that grows
            with the window is drift no sync between windows can see. ``--time-attention-band R``
            limits the model's temporal attention to frames at most ``R`` apart (0: all frames, as
            trained) for this check: whether the window's attention span causes the drift.
``anchors``  what known cameras would give against that drift, on the same held-out walkthroughs and
            90-frame windows: point tracks (Lucas-Kanade) triangulated with the true cameras
            (``depthsync_tasks.geometry.triangulation``), each frame's disparity fitted to the inverse
            depths of the points it sees, then one alignment for the window; and the same with the
            cameras that PnP-RANSAC on the model's own depth gives (how geometry guidance gets its
            poses), with those cameras' error (ATE after a similarity fit, relative to the path length).
``sampling`` the training runs' validation (below) of the shipped weights sampled with 1, 3 or 5 Euler
            steps, and as the mean of 4 samples (noise seeds ``+ 7919 k``) at 5 and 1 steps:
            what the number of steps and an ensemble give without training.
``val``     the training runs' validation (SUN3D fragments + held-out synthetic seeds) of each
            ``--weights`` with three sampling-noise seeds: how much of a validation gain is noise.

    python -m benchmarks.studies.small_model_diagnose.small_model_diagnose [--weights PATH]
        [--checks clips,motion,val,drift,anchors,sampling]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import data_root


def _rank_corr(a: np.ndarray, b: np.ndarray) -> float:
    ra = np.argsort(np.argsort(a)).astype(np.float64)
    rb = np.argsort(np.argsort(b)).astype(np.float64)
    return float(np.corrcoef(ra, rb)[0, 1])


def check_clips(net, seqs, clip: int = 24, max_frames: int = 240) -> dict:
    from depthsync_tasks.models.small_depth import bf16_is_fast, euler_sample
    from depthsync_tasks.training import aligned_depth_metrics, resize_rgbd

    H, W = net.cfg.height, net.cfg.width
    rows = np.linspace(0, 1, H)[:, None] * np.ones((1, W))
    out = {}
    print(f"{'sequence':32s} clips  model(5 steps)  model(1 step)  bottom prior")
    for s in seqs:
        small = [resize_rgbd(r, d, (H, W)) for r, d in zip(s.rgb[:max_frames], s.depth[:max_frames])]
        rgb = np.stack([a for a, _ in small])
        dep = np.stack([b for _, b in small])
        m5, m1, pb = [], [], []
        for a in range(0, len(rgb), clip):
            x = torch.from_numpy(rgb[a : a + clip]).permute(0, 3, 1, 2).float() / 255
            d = dep[a : a + clip]
            for steps, acc in ((5, m5), (1, m1)):
                p = euler_sample(net, x, steps, generator=torch.Generator().manual_seed(a),
                                 autocast=bf16_is_fast()).numpy()
                acc.append(aligned_depth_metrics(p, d)["abs_rel"])
            pb.append(aligned_depth_metrics(np.broadcast_to(rows, d.shape).copy(), d)["abs_rel"])
        out[s.name] = {"clips": len(m5), "model_5": float(np.nanmean(m5)), "model_1": float(np.nanmean(m1)),
                       "bottom": float(np.nanmean(pb))}
        r = out[s.name]
        print(f"{s.name:32s} {r['clips']:5d}  {r['model_5']:14.3f}  {r['model_1']:13.3f}  {r['bottom']:12.3f}",
              flush=True)
    return out


def motion_inverse_depth(g0: np.ndarray, g1: np.ndarray, focal_frac: float = 0.9):
    """Inverse depth (up to scale) of gray frame ``g0`` from DIS flow to ``g1`` and the essential
    matrix; returns (inverse depth [H,W], parallax sensitivity [H,W]) or zeros when no pose is found."""
    import cv2

    H, W = g0.shape
    K = np.array([[focal_frac * W, 0, (W - 1) / 2], [0, focal_frac * W, (H - 1) / 2], [0, 0, 1.0]])
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(g0, g1, None).reshape(-1, 2)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    src = np.stack([xx.ravel(), yy.ravel()], 1)
    dst = src + flow
    sel = np.arange(0, H * W, 5)
    E, inl = cv2.findEssentialMat(src[sel], dst[sel], K, cv2.RANSAC, 0.999, 0.5)
    if E is None or E.shape != (3, 3):
        return np.zeros((H, W)), np.zeros((H, W))
    _, R, t, _ = cv2.recoverPose(E, src[sel], dst[sel], K, mask=inl)
    pix = np.stack([src[:, 0], src[:, 1], np.ones(H * W)])
    a = K @ R @ np.linalg.inv(K) @ pix
    b = (K @ t).ravel()
    xp = dst.T
    A = a[:2] - xp * a[2]
    B = b[:2, None] - xp * b[2]
    rho = -(A * B).sum(0) / np.maximum((B * B).sum(0), 1e-9)
    return rho.reshape(H, W), np.sqrt((B * B).sum(0)).reshape(H, W)


def check_motion(seqs, ks=(4, 8), every: int = 3) -> dict:
    import cv2

    from depthsync_tasks.training import aligned_depth_metrics

    out = {}
    print(f"{'sequence':32s}  k  rank corr motion / bottom   AbsRel motion / bottom (per-frame alignment)")
    for s in seqs:
        g = [cv2.cvtColor(r, cv2.COLOR_RGB2GRAY) for r in s.rgb]
        H, W = g[0].shape
        rows = np.mgrid[0:H, 0:W][0].astype(np.float64)
        for k in ks:
            cm, cb, am, ab = [], [], [], []
            for t in range(0, len(g) - k, every):
                r1, c1 = motion_inverse_depth(g[t], g[t + k])
                r2, c2 = motion_inverse_depth(g[t], g[t - k]) if t >= k else (np.zeros_like(r1), np.zeros_like(c1))
                rho = (r1 * c1 + r2 * c2) / np.maximum(c1 + c2, 1e-9)
                d = s.depth[t]
                v = d > 0
                if v.sum() < 100:
                    continue
                cm.append(_rank_corr(rho[v], 1 / d[v]))
                cb.append(_rank_corr(rows[v], 1 / d[v]))
                pred = np.clip(rho / max(float(np.median(rho)), 1e-6), 0, 5)
                am.append(aligned_depth_metrics(pred[None], d[None])["abs_rel"])
                ab.append(aligned_depth_metrics(rows[None], d[None])["abs_rel"])
            r = {"corr_motion": float(np.nanmean(cm)), "corr_bottom": float(np.nanmean(cb)),
                 "absrel_motion": float(np.nanmean(am)), "absrel_bottom": float(np.nanmean(ab))}
            out[f"{s.name}/k{k}"] = r
            print(f"{s.name:32s} {k:2d}  {r['corr_motion']:6.3f} / {r['corr_bottom']:6.3f}          "
                  f"{r['absrel_motion']:6.3f} / {r['absrel_bottom']:6.3f}", flush=True)
    return out


@contextmanager
def banded_time_attention(radius: int):
    """Within the block, the small model's temporal attention sees only frames at most ``radius``
    apart: its own forward runs, with a band mask handed to the attention call (0: unchanged)."""
    import torch.nn.functional as F

    import depthsync_tasks.models.small_depth as M

    if radius <= 0:
        yield
        return
    orig_forward, sdpa = M.Attention.forward, F.scaled_dot_product_attention

    def banded(q, k, v, **kw):
        i = torch.arange(q.shape[-2])
        return sdpa(q, k, v, attn_mask=(i[:, None] - i[None, :]).abs() <= radius, **kw)

    def forward(self, x, T):
        if self.axis != "time":
            return orig_forward(self, x, T)
        F.scaled_dot_product_attention = banded
        try:
            return orig_forward(self, x, T)
        finally:
            F.scaled_dot_product_attention = sdpa

    M.Attention.forward = forward
    try:
        yield
    finally:
        M.Attention.forward = orig_forward


def check_drift(weights: list[str | None], lengths=(24, 48, 90), walks: int = 2, frames: int = 180) -> dict:
    from depthsync_plugins.builtin.small import SmallDepthModel

    from depthsync_tasks.models.small_depth import euler_sample
    from depthsync_tasks.training import aligned_depth_metrics
    from depthsync_tasks.training.data import validation_walks

    out = {}
    print(f"{'weights':24s} window  AbsRel one alignment / per frame   gap")
    for w in weights:
        model = SmallDepthModel(weights=w, precision="fp32")
        H, W = model.net.cfg.height, model.net.cfg.width
        seqs = validation_walks(9_100_000, walks, frames, 2, H, W)
        rows = {}
        for L in lengths:
            win, frm = [], []
            for _, rgb_u8, depth in seqs:
                for a in range(0, len(rgb_u8) - L + 1, L):
                    x = torch.from_numpy(rgb_u8[a : a + L]).permute(0, 3, 1, 2).float() / 255
                    p = euler_sample(model.net, x, 5, generator=torch.Generator().manual_seed(a)).numpy()
                    g = depth[a : a + L]
                    win.append(aligned_depth_metrics(p, g)["abs_rel"])
                    frm.append(float(np.mean([aligned_depth_metrics(p[i : i + 1], g[i : i + 1])["abs_rel"]
                                              for i in range(L)])))
            r = {"windows": len(win), "one_alignment": float(np.mean(win)), "per_frame": float(np.mean(frm))}
            r["gap"] = r["one_alignment"] - r["per_frame"]
            rows[str(L)] = r
            print(f"{model.version:24s} {L:6d}  {r['one_alignment']:13.4f} / {r['per_frame']:.4f}        "
                  f"{r['gap']:.4f}", flush=True)
        out[model.version] = {"weights": str(model.weights_path), "windows": rows}
    return out


def check_anchors(weights: str | None, walks: int = 4, frames: int = 180, L: int = 90, smooth: float = 2.0) -> dict:
    from depthsync_plugins.builtin.small import SmallDepthModel

    from depthsync_tasks.evaluation.poses import ate
    from depthsync_tasks.geometry import chain_relative_poses, invert_pose, relative_poses_pnp
    from depthsync_tasks.geometry.triangulation import anchor_values, triangulate_tracks
    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough
    from depthsync_tasks.models.small_depth import euler_sample
    from depthsync_tasks.tracking.opencv import LucasKanadeTracker
    from depthsync_tasks.training import aligned_depth_metrics

    model = SmallDepthModel(weights=weights, precision="fp32")
    H, W = model.net.cfg.height, model.net.cfg.width
    keys = ("one_alignment", "per_frame", "anchored_true_cameras", "anchored_pnp_cameras")
    rows = []
    print("window                 one alignment  per frame  anchored: true cameras  PnP cameras (ATE / path)")
    for sd in range(9_100_000, 9_100_000 + walks):
        sc = render_walkthrough(sd, num_frames=frames, height=H, width=W, rooms=2)
        K = sc.intrinsics
        for a in range(0, frames - L + 1, L):
            rgb = torch.from_numpy(sc.rgb[a : a + L]).permute(0, 3, 1, 2).float() / 255
            p = euler_sample(model.net, rgb, 5, generator=torch.Generator().manual_seed(a)).numpy()
            g = sc.depth[a : a + L]
            tr = LucasKanadeTracker().track(rgb)
            pts, vis = np.asarray(tr.points), np.asarray(tr.visible)
            r = {"walk": sd, "start": a, "one_alignment": aligned_depth_metrics(p, g)["abs_rel"],
                 "per_frame": float(np.mean([aligned_depth_metrics(p[i : i + 1], g[i : i + 1])["abs_rel"]
                                             for i in range(L)]))}
            true_w2c = invert_pose(sc.poses[a : a + L])
            depth = 1.0 / np.maximum(p, 0.01 * p.max())
            rel, _ = relative_poses_pnp(depth, tr, K)
            pnp_c2w = chain_relative_poses(rel)
            pnp_w2c = invert_pose(pnp_c2w)
            for name, w2c in (("true_cameras", true_w2c), ("pnp_cameras", pnp_w2c)):
                X, ok = triangulate_tracks(pts, vis, K, w2c)
                try:
                    q, info = anchor_values(p, pts, vis, K, w2c, X, ok, smooth_frames=smooth)
                    r[f"anchored_{name}"] = aligned_depth_metrics(q, g)["abs_rel"]
                    r[f"{name}_points_per_frame"] = float(np.median(info["points"]))
                except ValueError:  # no triangulated point: nothing to anchor to
                    r[f"anchored_{name}"] = r["one_alignment"]
                    r[f"{name}_points_per_frame"] = 0.0
            err = ate(pnp_c2w, sc.poses[a : a + L], statistic="mean")["ate"]
            path = np.linalg.norm(np.diff(sc.poses[a : a + L, :3, 3], axis=0), axis=1).sum()
            r["pnp_ate_over_path"] = float(err / max(path, 1e-9))
            rows.append(r)
            print(f"walk {sd} frames {a:3d}+{L}  {r['one_alignment']:13.4f}  {r['per_frame']:9.4f}  "
                  f"{r['anchored_true_cameras']:22.4f}  {r['anchored_pnp_cameras']:.4f} ({r['pnp_ate_over_path']:.3f})",
                  flush=True)
    mean = {k: float(np.mean([r[k] for r in rows])) for k in (*keys, "pnp_ate_over_path")}
    print("mean                   " + "  ".join(f"{k} {mean[k]:.4f}" for k in mean), flush=True)
    return {"weights": model.version, "window": L, "smooth_frames": smooth, "windows": rows, "mean": mean}


def _validation_trainer(data_root: Path, autocast: bool | None = None):
    """A Trainer holding the training runs' validation data (no synthetic training pool)."""
    import depthsync_tasks.training.depth as D

    cfg = D.TrainConfig(data_root=str(data_root), exclude_real=("sun3d_seq-01",))
    cfg.synthetic = {**cfg.synthetic, "enabled": False}
    if autocast is not None:
        cfg.autocast = autocast
    return D.Trainer(cfg, log=lambda m: None)


@contextmanager
def _validation_sampler(offset: int = 0, samples: int = 1, steps: int | None = None):
    """Within the block, the Trainer's validation samples with noise seeds offset by ``7919 * offset``,
    ``steps`` Euler steps (None: the Trainer's) and the mean of ``samples`` draws (seeds ``+ 7919 j``)."""
    import depthsync_tasks.training.depth as D

    orig = D.euler_sample

    def sample(net, rgb, n, generator=None, autocast=False):
        seed = int(generator.initial_seed()) + 7919 * offset
        draws = [orig(net, rgb, steps or n, generator=torch.Generator().manual_seed(seed + 7919 * j), autocast=autocast)
                 for j in range(samples)]
        return draws[0] if samples == 1 else sum(draws) / samples

    D.euler_sample = sample
    try:
        yield
    finally:
        D.euler_sample = orig


def check_val(weights: list[str | None], data_root: Path, offsets=(0, 1, 2)) -> dict:
    """The training runs' validation (SUN3D fragments + held-out synthetic seeds, the Trainer's own
    protocol) of each weights file, with the sampler's noise seeds offset by ``7919 * k``: offset 0
    is the figure a run records; the spread over offsets is the sampling noise of that figure."""
    from depthsync_plugins.builtin.small import SmallDepthModel

    trainer = _validation_trainer(data_root)
    out = {}
    for w in weights:
        model = SmallDepthModel(weights=w, precision="fp32")
        runs = []
        for k in offsets:
            with _validation_sampler(offset=k):
                m = trainer.validate(model.net)
            runs.append(m)
            print(f"{model.version:24s} offset {k}: real AbsRel {m['real_abs_rel']:.4f} "
                  f"synthetic {m['syn_abs_rel']:.4f} "
                  f"score {m['score']:.4f} delta1 {m['delta1']:.3f}", flush=True)
        mean = {key: float(np.mean([r[key] for r in runs]))
                for key in ("real_abs_rel", "syn_abs_rel", "score", "delta1")}
        print(f"{model.version:24s} mean: " + ", ".join(f"{k} {v:.4f}" for k, v in mean.items()), flush=True)
        out[model.version] = {"weights": str(model.weights_path), "runs": runs, "mean": mean}
    return out


def check_sampling(weights: str | None, data_root: Path,
                   variants=((5, 1), (3, 1), (1, 1), (5, 4), (1, 4))) -> dict:
    from depthsync_plugins.builtin.small import SmallDepthModel

    trainer = _validation_trainer(data_root, autocast=False)  # float32, like the model below
    model = SmallDepthModel(weights=weights, precision="fp32")
    out = {}
    for steps, k in variants:
        t0 = time.perf_counter()
        with _validation_sampler(samples=k, steps=steps):
            m = trainer.validate(model.net)
        key = f"steps{steps}_x{k}"
        out[key] = {"steps": steps, "samples": k, "seconds": time.perf_counter() - t0, **m}
        print(f"{steps:2d} steps x {k} samples: real AbsRel {m['real_abs_rel']:.4f} synthetic {m['syn_abs_rel']:.4f} "
              f"score {m['score']:.4f} ({out[key]['seconds']:.0f} s)", flush=True)
    return {"weights": model.version, "variants": out}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", default=None, action="append",
                   help="a .safetensors of depthsync-small (default: the shipped one; repeat for --checks val,drift)")
    p.add_argument("--data-root", default=None)
    p.add_argument("--checks", default="clips,motion")
    p.add_argument("--time-attention-band", type=int, default=0,
                   help="drift check: temporal attention only within R frames")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from depthsync_plugins.builtin.small import SmallDepthModel

    from depthsync_tasks.training import read_training_sets

    root = data_root(args.data_root, "small_model_diagnose")
    checks = set(args.checks.split(","))
    res: dict = {}
    if "val" in checks:
        res["val"] = check_val(args.weights or [None], root)
    if "sampling" in checks:
        res["sampling"] = check_sampling((args.weights or [None])[0], root)
    if "drift" in checks:
        if args.time_attention_band > 0:
            res["time_attention_band"] = args.time_attention_band
        with banded_time_attention(args.time_attention_band):
            res["drift"] = check_drift(args.weights or [None])
    if "anchors" in checks:
        res["anchors"] = check_anchors((args.weights or [None])[0])
    if "clips" in checks:
        model = SmallDepthModel(weights=(args.weights or [None])[0], precision="fp32")
        res["weights"] = model.version
        res["clips"] = check_clips(model.net, read_training_sets(root, size=(120, 160)))
    if "motion" in checks:
        seqs = [s for s in read_training_sets(root, size=(96, 128)) if s.name != "sun3d_seq-01" and s.dense]
        res["motion"] = check_motion(seqs)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
