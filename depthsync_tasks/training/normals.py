"""Training of the small normal estimator (``depthsync train-normals``), pure torch + numpy.

Data
    * synthetic scenes (``depthsync_tasks.inputs.synthetic``), whose normals are exact: scene ``i`` is
      rendered from seed ``seed_offset + i`` (``i < synthetic_scenes``) the first time a batch
      draws it and kept in memory;
    * the real training sequences of ``depthsync_tasks.training.read_training_sets`` (never
      7-Scenes), with normals computed from their ground-truth depth: depth median-filtered (3x3),
      normals by ``geometry.normals_from_depth`` at the sequence's intrinsics, kept only where the
      3x3 neighbourhood has valid depth and no depth edge (relative depth difference over 5 %).
    Augmentation: aspect-preserving random crop (normals in camera axes do not change under a
    crop or an isotropic resize), horizontal flip (``n_x -> -n_x``), colour jitter, blur.

Loss: ``mean(1 - cos(n_hat, n))`` over valid pixels. Validation: mean angle and fraction within
22.5 degrees on the held-out real sequences (SUN3D fragments) and on held-out synthetic seeds;
selection score = mean of the real and the synthetic mean angle. Every batch is drawn from
generators seeded by ``(seed, step)``, so a resumed run continues exactly where it stopped.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import torch

from depthsync_tasks.geometry import normals_from_depth
from depthsync_tasks.models.small_depth import bf16_is_fast
from depthsync_tasks.models.small_normals import SmallNormalConfig, SmallNormalNet, normal_metrics, predict_normals
from depthsync_tasks.training.common import (
    lr_at,
    step_generators,
    atomic_torch_save,
    load_checkpoint_file,
    plain_data,
    config_from_dict,
    ema_update_,
    export_weights,
    sampling_probabilities,
)
from depthsync_tasks.training.data import (
    AugmentConfig,
    colour_jitter,
    synthetic_scene_options,
)
from depthsync_tasks.training.readers import (
    RGBDSequence,
    read_training_sets,
)


# ============================================================================ data
def normals_from_gt_depth(depth: np.ndarray, K: np.ndarray, edge: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth-like normals of sensor depth ``[T,H,W]`` (metres, 0 = invalid) at intrinsics
    ``K`` -> (unit normals float32 ``[T,3,H,W]``, valid bool ``[T,H,W]``)."""
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 3:
        raise ValueError(f"normals_from_gt_depth: depth must be [T,H,W], got shape {depth.shape}")
    sm = np.stack([cv2.medianBlur(d, 3) for d in depth])
    valid0 = (depth > 0) & (sm > 0)
    fill = np.where(valid0, sm, 1.0).astype(np.float32)
    n = normals_from_depth(torch.from_numpy(fill), K).numpy()
    ok = valid0.copy()
    kernel = np.ones((3, 3), np.uint8)
    for t in range(len(depth)):
        ok[t] &= cv2.erode(valid0[t].astype(np.uint8), kernel) > 0
        d = fill[t]
        gx = np.abs(np.roll(d, -1, 1) - np.roll(d, 1, 1))
        gy = np.abs(np.roll(d, -1, 0) - np.roll(d, 1, 0))
        rough = np.maximum(gx, gy) / np.maximum(d, 1e-6)
        ok[t] &= cv2.dilate((rough > edge).astype(np.uint8), kernel) == 0
    ok[:, [0, -1], :] = False
    ok[:, :, [0, -1]] = False
    ok &= np.isfinite(n).all(axis=1)
    return n.astype(np.float32), ok


@dataclass
class NormalSample:
    """Frames with normals: rgb uint8 ``[T,H,W,3]``, normals float16/32 ``[T,3,H,W]``, valid bool ``[T,H,W]``."""

    name: str
    rgb: np.ndarray
    normals: np.ndarray
    valid: np.ndarray
    weight: float = 1.0


def prepare_real(seq: RGBDSequence) -> NormalSample:
    n, ok = normals_from_gt_depth(seq.depth, seq.intrinsics)
    return NormalSample(seq.name, seq.rgb, n.astype(np.float16), ok, float(np.sqrt(len(seq))))


def render_synthetic_normals(seed: int, frames: int, height: int, width: int) -> NormalSample:
    from depthsync_tasks.inputs.synthetic import render_scene

    opts = synthetic_scene_options(seed)
    movers = opts.pop("moving_objects")
    sc = render_scene(seed, num_frames=frames, height=height, width=width, moving_objects=movers, **opts)
    return NormalSample(f"synthetic_{seed}", sc.rgb, sc.normals.astype(np.float16), np.ones(sc.depth.shape, bool))


def sample_frame(s: NormalSample, t: int, rng: np.random.Generator, out_hw: tuple[int, int], aug: AugmentConfig | None):
    """One augmented frame -> (rgb float32 [3,H,W], normals float32 [3,H,W], valid bool [H,W])."""
    H0, W0 = s.rgb.shape[1:3]
    h, w = out_hw
    if aug is not None:
        frac = rng.uniform(aug.min_crop, 1.0)
        ch, cw = int(round(H0 * frac)), int(round(W0 * frac))
        y0, x0 = int(rng.integers(0, H0 - ch + 1)), int(rng.integers(0, W0 - cw + 1))
        flip = rng.random() < aug.flip
    else:
        ch, cw, y0, x0, flip = H0, W0, 0, 0, False
    r = s.rgb[t, y0 : y0 + ch, x0 : x0 + cw]
    n = s.normals[t, :, y0 : y0 + ch, x0 : x0 + cw].astype(np.float32).transpose(1, 2, 0)
    v = s.valid[t, y0 : y0 + ch, x0 : x0 + cw]
    if (ch, cw) != (h, w):
        interp = cv2.INTER_AREA if ch > h else cv2.INTER_LINEAR
        r = cv2.resize(r, (w, h), interpolation=interp)
        n = cv2.resize(n, (w, h), interpolation=interp)
        v = cv2.resize(v.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR) > 0.99
    norm = np.linalg.norm(n, axis=2, keepdims=True)
    v = v & (norm[..., 0] > 0.5)
    n = n / np.maximum(norm, 1e-6)
    rgb = r.astype(np.float32) / 255.0
    if flip:
        rgb, n, v = rgb[:, ::-1], n[:, ::-1] * np.array([-1.0, 1.0, 1.0], np.float32), v[:, ::-1]
    if aug is not None:
        rgb = colour_jitter(rgb[None], rng, aug)[0]
        if rng.random() < aug.blur:
            rgb = cv2.GaussianBlur(rgb, (0, 0), float(rng.uniform(0.4, 1.0)))
    return (
        np.ascontiguousarray(rgb.transpose(2, 0, 1)),
        np.ascontiguousarray(n.transpose(2, 0, 1)),
        np.ascontiguousarray(v),
    )


# ============================================================================ config and state
@dataclass
class NormalTrainConfig:
    """Everything a normal-estimator training run reads (stored beside the weights)."""

    out_dir: str = "train_runs/normals"
    data_root: str = "../shared/data"
    seed: int = 0
    steps: int = 2000
    lr: float = 1e-3
    min_lr_frac: float = 0.05
    warmup: int = 100
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema: float = 0.999
    batch: int = 16
    height: int = 96
    width: int = 128
    real_fraction: float = 0.3
    use_real: bool = True
    include_tum_rpy: bool = True
    real_base_size: tuple[int, int] = (120, 160)
    val_real: tuple[str, ...] = ("sun3d_fragment-1-rgbd-frames", "sun3d_fragment-2-rgbd-frames")
    val_synthetic: int = 4
    val_synthetic_seed: int = 9_000_000
    val_every: int = 250
    ckpt_minutes: float = 5.0
    log_every: int = 20
    synthetic_scenes: int = 600
    synthetic_frames: int = 8
    synthetic_size: tuple[int, int] = (120, 160)
    seed_offset: int = 500_000
    threads: int = 1
    autocast: bool = field(default_factory=bf16_is_fast)  # bfloat16 only where it is fast
    model: dict[str, Any] = field(default_factory=lambda: SmallNormalConfig().to_dict())
    augment: dict[str, Any] = field(
        default_factory=lambda: {**asdict(AugmentConfig()), "min_crop": 0.7, "aspect_jitter": 0.0}
    )

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NormalTrainConfig":
        return config_from_dict(cls, d)


def normal_loss_train(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``mean(1 - cos)`` over valid pixels; pred, gt ``[N,3,H,W]`` unit, valid ``[N,H,W]``."""
    cos = (pred * gt).sum(1)
    m = valid.float()
    return ((1.0 - cos) * m).sum() / m.sum().clamp_min(1.0)


class NormalTrainer:
    """Data, state and loop of one run; :meth:`run` trains until ``cfg.steps`` or ``stop_after``."""

    def __init__(
        self,
        cfg: NormalTrainConfig,
        real: list[NormalSample] | None = None,
        val_real: list[NormalSample] | None = None,
        log: Callable[[str], None] = print,
    ):
        self.cfg = cfg
        self.log = log
        self.aug = AugmentConfig(**cfg.augment)
        if real is None and cfg.use_real:
            real, val_real = self._load_real()
        self.real = list(real or [])
        self._real_p = sampling_probabilities(self.real)
        self.val_real = list(val_real or [])
        self.val_syn = [
            render_synthetic_normals(cfg.val_synthetic_seed + i, cfg.synthetic_frames, cfg.height, cfg.width)
            for i in range(cfg.val_synthetic)
        ]
        self.scenes: dict[int, NormalSample] = {}
        torch.manual_seed(cfg.seed)
        self.mcfg = SmallNormalConfig.from_dict(cfg.model)
        self.net = SmallNormalNet(self.mcfg)
        self.ema = SmallNormalNet(self.mcfg)
        self.ema.load_state_dict(self.net.state_dict())
        self.ema.requires_grad_(False)
        decay = [p for p in self.net.parameters() if p.ndim > 1]
        no_decay = [p for p in self.net.parameters() if p.ndim <= 1]
        self.opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=cfg.lr, betas=(0.9, 0.99),
        )
        self.step = 0
        self.best = float("inf")
        self.best_step = -1
        self.history: list[dict[str, Any]] = []
        self.elapsed = 0.0

    def _load_real(self):
        cfg = self.cfg
        seqs = read_training_sets(cfg.data_root, size=tuple(cfg.real_base_size), include_tum_rpy=cfg.include_tum_rpy)
        train, val = [], []
        for s in seqs:
            p = prepare_real(s)
            (val if s.name in cfg.val_real else train).append(p)
        self.log("real training sequences: " + ", ".join(f"{p.name}({len(p.rgb)})" for p in train))
        self.log("real validation sequences: " + ", ".join(f"{p.name}({len(p.rgb)})" for p in val))
        return train, val

    def _scene(self, i: int) -> NormalSample:
        if i not in self.scenes:
            c = self.cfg
            self.scenes[i] = render_synthetic_normals(c.seed_offset + i, c.synthetic_frames, *c.synthetic_size)
        return self.scenes[i]

    def batch(self, step: int):
        cfg = self.cfg
        rng, _ = step_generators(cfg.seed, step)
        rgbs, ns, vs = [], [], []
        for _ in range(cfg.batch):
            if self.real and rng.random() < cfg.real_fraction:
                s = self.real[int(rng.choice(len(self.real), p=self._real_p))]
            else:
                s = self._scene(int(rng.integers(0, cfg.synthetic_scenes)))
            t = int(rng.integers(0, len(s.rgb)))
            r, n, v = sample_frame(s, t, rng, (cfg.height, cfg.width), self.aug)
            rgbs.append(r)
            ns.append(n)
            vs.append(v)
        return torch.from_numpy(np.stack(rgbs)), torch.from_numpy(np.stack(ns)), torch.from_numpy(np.stack(vs))

    def validate(self, net: SmallNormalNet) -> dict[str, float]:
        cfg = self.cfg
        net.eval()
        out: dict[str, float] = {}
        parts: dict[str, list[float]] = {"real": [], "syn": []}
        for kind, items in (("real", self.val_real), ("syn", self.val_syn)):
            for s in items:
                rgb = torch.from_numpy(s.rgb).permute(0, 3, 1, 2).float() / 255.0
                pred = predict_normals(net, rgb, autocast=cfg.autocast)
                m = normal_metrics(pred, torch.from_numpy(s.normals.astype(np.float32)), torch.from_numpy(s.valid))
                out[f"{s.name}/mean_deg"] = m["mean_deg"]
                out[f"{s.name}/within_22.5"] = m["within_22.5"]
                parts[kind].append(m["mean_deg"])
        out["real_mean_deg"] = float(np.mean(parts["real"])) if parts["real"] else float("nan")
        out["syn_mean_deg"] = float(np.mean(parts["syn"])) if parts["syn"] else float("nan")
        vals = [v for v in (out["real_mean_deg"], out["syn_mean_deg"]) if not math.isnan(v)]
        out["score"] = float(np.mean(vals)) if vals else float("nan")
        return out

    # ------------------------------------------------------------------ checkpoints
    def save(self, path: str | Path) -> None:
        atomic_torch_save(
            {"net": self.net.state_dict(), "ema": self.ema.state_dict(), "opt": self.opt.state_dict(),
             "step": self.step, "best": self.best, "best_step": self.best_step, "history": plain_data(self.history),
             "elapsed": float(self.elapsed), "config": self.cfg.to_dict()},
            path,
        )

    def load(self, path: str | Path) -> None:
        ck = load_checkpoint_file(path)
        self.net.load_state_dict(ck["net"])
        self.ema.load_state_dict(ck["ema"])
        self.opt.load_state_dict(ck["opt"])
        self.step, self.best, self.best_step = int(ck["step"]), float(ck["best"]), int(ck["best_step"])
        self.history, self.elapsed = list(ck["history"]), float(ck.get("elapsed", 0.0))

    # ------------------------------------------------------------------ loop
    def run(self, resume: bool = False, stop_after: int | None = None) -> "NormalTrainer":
        cfg = self.cfg
        torch.set_num_threads(cfg.threads)
        out = Path(cfg.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        ck = out / "last.pt"
        if resume and ck.exists():
            self.load(ck)
            self.log(f"resumed from {ck} at step {self.step} (best score {self.best:.3f} at step {self.best_step})")
        (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        nparam = sum(p.numel() for p in self.net.parameters())
        self.log(f"normal estimator: {nparam / 1e6:.2f} M parameters; steps {self.step} -> {cfg.steps}; "
                 f"{cfg.batch} frames per batch at {cfg.height}x{cfg.width}")
        last_ck = t_run = t_log = time.time()
        acc, nacc = 0.0, 0
        end = cfg.steps if stop_after is None else min(cfg.steps, self.step + stop_after)
        while self.step < end:
            step = self.step
            rgb, gt, valid = self.batch(step)
            for g in self.opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            self.net.train()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.autocast):
                pred = self.net(rgb)
            loss = normal_loss_train(pred.float(), gt, valid)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip)
            if torch.isfinite(gn):
                self.opt.step()
            ema_update_(self.ema, self.net, step, cfg.ema)
            self.step += 1
            acc += float(loss.detach())
            nacc += 1
            now = time.time()
            if self.step % cfg.log_every == 0 or self.step == end:
                self.log(f"step {self.step}/{cfg.steps} loss {acc / nacc:.4f} "
                         f"(acos(1 - loss) {math.degrees(math.acos(max(-1.0, 1 - acc / nacc))):.1f} deg) "
                         f"lr {lr_at(step, cfg):.2e} {(now - t_log) / nacc:.2f} s/step "
                         f"elapsed {(self.elapsed + now - t_run) / 60:.1f} min")
                t_log, acc, nacc = now, 0.0, 0
            if cfg.val_every and (self.step % cfg.val_every == 0 or self.step == cfg.steps):
                tv = time.time()
                m = self.validate(self.ema)
                self.history.append({"step": self.step, **m})
                improved = m["score"] < self.best
                if improved:
                    self.best, self.best_step = m["score"], self.step
                    export_weights(self.ema, {"step": self.step, "validation": m, "train_config": cfg.to_dict()},
                                   out / "best")
                (out / "history.json").write_text(json.dumps(self.history, indent=1))
                self.log(f"val step {self.step}: real {m['real_mean_deg']:.2f} deg, "
                         f"synthetic {m['syn_mean_deg']:.2f} deg, "
                         f"score {m['score']:.2f}{' (best, saved)' if improved else ''} [{time.time() - tv:.0f} s]")
            if time.time() - last_ck > cfg.ckpt_minutes * 60 or self.step == end:
                self.elapsed += time.time() - t_run
                t_run = time.time()
                self.save(ck)
                last_ck = time.time()
        return self

