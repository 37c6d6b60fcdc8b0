"""Training of the small base model (``depthsync train``; pure torch / numpy / opencv).

* the loss (EDM-weighted denoising MSE + multi-scale gradient matching, both masked to valid depth).
* :class:`Trainer`: the loop (AdamW, warm-up + cosine, EMA, validation with 5-step Euler sampling,
  best-on-validation weights, checkpoints every few minutes, exact resume).

Determinism: the data and noise of step ``n`` are drawn from generators seeded by ``(seed, n)``
only, so a run resumed from a checkpoint reproduces the uninterrupted run step for step.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file as _load_file

from depthsync_tasks.evaluation.alignment import MIN_DEPTH
from depthsync_tasks.evaluation.metrics import delta_hits, relative_errors
from depthsync_tasks.models.small_depth import (
    SmallModelConfig,
    SmallVideoDepthNet,
    bf16_is_fast,
    count_parameters,
    euler_sample,
)
from depthsync_tasks.training.common import (
    lr_at,
    step_generators,
    atomic_torch_save,
    config_from_dict,
    load_checkpoint_file,
    plain_data,
    ema_update_,
    export_weights,
    sampling_probabilities,
)
from depthsync_tasks.training.data import (
    AugmentConfig,
    SyntheticConfig,
    SyntheticPool,
    PreparedSequence,
    prepare_sequence,
    sample_clip_from,
    validation_rooms,
    validation_walks,
)
from depthsync_tasks.training.readers import (
    read_training_sets,
    resize_rgbd,
)


# ============================================================================ training configuration
@dataclass
class TrainConfig:
    """Everything a training run reads (stored beside the weights)."""

    out_dir: str = "train_runs/small"
    data_root: str = "../shared/data"
    seed: int = 0
    steps: int = 6000
    lr: float = 6e-4
    min_lr_frac: float = 0.05
    warmup: int = 200
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema: float = 0.999
    frames_per_batch: int = 24
    clip_lengths: tuple[int, ...] = (4, 6, 8, 12)
    height: int = 96
    width: int = 128
    real_fraction: float = 0.5
    #: read the real training sequences (False: synthetic scenes only)
    use_real: bool = True
    include_tum_rpy: bool = True
    real_base_size: tuple[int, int] = (120, 160)
    #: generic-format sets under data/train to train on (None: all of GENERIC_TRAINING_SETS that
    #: exist; [] for the first generation's data)
    generic_real: tuple[str, ...] | None = None
    #: real sequences left out of training altogether (e.g. ``sun3d_seq-01``: 5 frames of the
    #: validation fragments' room)
    exclude_real: tuple[str, ...] = ()
    #: validate the initial (``init_from``) weights before the first step: step 0 of the history,
    #: and the score a saved ``best`` must beat
    val_initial: bool = False
    #: real sequences held out for validation (names as in read_training_sets)
    val_real: tuple[str, ...] = ("sun3d_fragment-1-rgbd-frames", "sun3d_fragment-2-rgbd-frames")
    val_synthetic: int = 4
    val_synthetic_seed: int = 9_000_000
    #: held-out walkthroughs (``render_walkthrough``), sampled in ``val_window``-frame chunks like
    #: the real sequences but each chunk aligned on its own (what a window of that length gets
    #: right, not the drift between independent chunks); 0 for none
    val_walkthrough: int = 0
    val_walk_seed: int = 9_100_000
    val_walk_frames: int = 240
    val_walk_rooms: int = 2
    val_every: int = 250
    val_window: int = 24
    ckpt_minutes: float = 5.0
    log_every: int = 10
    grad_weight: float = 0.5
    #: weight of the scale-and-shift-invariant MSE (see diffusion_loss)
    ssi_weight: float = 0.0
    #: probability of training at exactly sigma_max (the sampler's first step)
    p_sigma_max: float = 0.25
    pretrained_lr_factor: float = 0.1  #: lr of the encoder's trained blocks (model.pretrained_tune) relative to lr
    autocast: bool = field(default_factory=bf16_is_fast)  # bfloat16 only where it is fast
    threads: int = 1
    model: dict[str, Any] = field(default_factory=lambda: SmallModelConfig(precond="x0").to_dict())
    #: warm start: a checkpoint (last.pt) or .safetensors whose network weights initialise this run
    init_from: str | None = None
    augment: dict[str, Any] = field(default_factory=lambda: asdict(AugmentConfig()))
    synthetic: dict[str, Any] = field(default_factory=lambda: asdict(SyntheticConfig()))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return json.loads(json.dumps(d))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        return config_from_dict(cls, d)


# ============================================================================ loss
def sample_sigmas(gen: torch.Generator, n: int, mcfg: SmallModelConfig, p_max: float) -> torch.Tensor:
    """Training noise levels ``[n]``: log-uniform on [sigma_min, sigma_max], with probability
    ``p_max`` exactly sigma_max (where the 5-step sampler starts)."""
    u = torch.rand(n, generator=gen)
    lo, hi = math.log(mcfg.sigma_min), math.log(mcfg.sigma_max)
    s = torch.exp(lo + u * (hi - lo))
    pick = torch.rand(n, generator=gen) < p_max
    return torch.where(pick, torch.full_like(s, mcfg.sigma_max), s)


def _grad_loss(diff: torch.Tensor, mask: torch.Tensor, scales: int = 3) -> torch.Tensor:
    """Multi-scale gradient matching of ``diff = pred - target`` ``[N,1,H,W]`` over valid ``mask``."""
    total = diff.new_zeros(())
    d, m = diff, mask
    for s in range(scales):
        if s > 0:
            d = F.avg_pool2d(d, 2)
            m = (F.avg_pool2d(m, 2) > 0.99).float()
        gx = (d[..., :, 1:] - d[..., :, :-1]).abs() * m[..., :, 1:] * m[..., :, :-1]
        gy = (d[..., 1:, :] - d[..., :-1, :]).abs() * m[..., 1:, :] * m[..., :-1, :]
        total = total + (gx.sum() + gy.sum()) / m.sum().clamp_min(1.0)
    return total / scales


def diffusion_loss(
    net: SmallVideoDepthNet,
    rgb: torch.Tensor,
    values: torch.Tensor,
    valid: torch.Tensor,
    sigma: torch.Tensor,
    noise: torch.Tensor,
    grad_weight: float = 0.5,
    autocast: bool = False,
    ssi_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """EDM loss of one batch.

    rgb ``[B,T,3,H,W]``, values ``[B,T,H,W]`` in [0,1], valid ``[B,T,H,W]`` bool, sigma ``[B]``,
    noise ``[B,T,C,h,w]``. ``lambda(sigma) |x0_hat - x0|^2`` (= unit-weighted F-target MSE) over
    valid pixels, plus ``grad_weight * min(lambda, lambda(sigma_data))`` times the gradient-matching loss,
    plus ``ssi_weight * sigma^2 / (sigma^2 + 1)`` times the scale-and-shift-invariant MSE (MiDaS): the
    prediction of each clip is aligned to the target by least squares (differentiably) before the
    MSE, so at high noise, where the normalisation of a clip cannot be guessed from RGB and plain MSE
    rewards low-contrast hedging, the loss rewards the relative structure that the evaluation measures.
    """
    cfg = net.cfg
    B, T, H, W = values.shape
    s = cfg.latent_scale
    x0 = F.pixel_unshuffle((values * 2 - 1).reshape(B * T, 1, H, W), s).view(B, T, s * s, H // s, W // s)
    z = x0 + sigma.view(B, 1, 1, 1, 1) * noise
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        x0_hat = net(z, sigma, rgb)
    pred = F.pixel_shuffle(x0_hat.float().reshape(B * T, s * s, H // s, W // s), s)  # [BT,1,H,W]
    tgt = (values * 2 - 1).reshape(B * T, 1, H, W)
    m = valid.reshape(B * T, 1, H, W).float()
    sd = cfg.sigma_data
    if cfg.precond == "x0":
        lam = torch.full_like(sigma, 1.0 / sd**2)  # [B] = 1 / c_out^2
    else:
        lam = (sigma**2 + sd**2) / (sigma * sd) ** 2  # [B] = 1 / c_out^2
    lam_t = lam.view(B, 1).expand(B, T).reshape(B * T, 1, 1, 1)
    se = (pred - tgt) ** 2 * m
    per = se.flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1.0)
    mse = (per * lam_t.flatten()).mean()
    gw = torch.clamp(lam_t, max=2.0 / sd**2)
    g = _grad_loss((pred - tgt) * gw.sqrt(), m) if grad_weight > 0 else pred.new_zeros(())
    loss = mse + grad_weight * g
    parts = {"mse": float(mse.detach()), "grad": float(g.detach()), "x0_mse": float(per.detach().mean())}
    if ssi_weight > 0:
        pc, tc, mc = pred.reshape(B, -1), tgt.reshape(B, -1), m.reshape(B, -1)
        n = mc.sum(1).clamp_min(1.0)
        mp, mt = (pc * mc).sum(1) / n, (tc * mc).sum(1) / n
        dp, dt = (pc - mp[:, None]) * mc, (tc - mt[:, None]) * mc
        scale = (dp * dt).sum(1) / (dp * dp).sum(1).clamp_min(1e-6)
        res = (scale[:, None] * dp - dt) * mc
        ssi = (res**2).sum(1) / n  # [B]
        w = sigma**2 / (sigma**2 + 1.0)
        ssi_loss = (w * ssi).mean()
        loss = loss + ssi_weight * ssi_loss
        parts["ssi"] = float(ssi_loss.detach())
    return loss, parts


# ============================================================================ metrics for validation
def aligned_depth_metrics(pred_disp: np.ndarray, gt_depth: np.ndarray,
                          max_depth: float | None = None) -> dict[str, float]:
    """One least-squares scale + shift of predicted disparity ``[T,H,W]`` to ``1/gt`` over the pixels
    with gt > 0 of the clip, then depth = 1 / aligned disparity clipped to [1e-3, max depth]; AbsRel
    and delta1 by the evaluation's per-pixel terms (``evaluation.metrics``). The fit is validation's
    own quick one (``np.linalg.lstsq``, no validity mask beyond gt > 0), not ``evaluation.alignment``'s."""
    valid = gt_depth > 0
    if valid.sum() < 16:
        return {"abs_rel": float("nan"), "delta1": float("nan")}
    p = pred_disp[valid].astype(np.float64)
    g = 1.0 / gt_depth[valid].astype(np.float64)
    A = np.stack([p, np.ones_like(p)], 1)
    (a, b), *_ = np.linalg.lstsq(A, g, rcond=None)
    md = float(gt_depth[valid].max()) if max_depth is None else max_depth
    aligned = a * p + b
    depth = np.clip(1.0 / np.maximum(aligned, 1e-8), MIN_DEPTH, md)
    gd = gt_depth[valid].astype(np.float64)
    return {"abs_rel": float(np.mean(relative_errors(depth, gd))), "delta1": float(np.mean(delta_hits(depth, gd)))}


@dataclass
class TrainState:
    net: SmallVideoDepthNet
    ema: SmallVideoDepthNet
    opt: torch.optim.Optimizer
    step: int = 0
    best: float = float("inf")
    best_step: int = -1
    history: list[dict[str, Any]] = field(default_factory=list)
    elapsed: float = 0.0


def build_state(cfg: TrainConfig) -> TrainState:
    torch.manual_seed(cfg.seed)
    mcfg = SmallModelConfig.from_dict(cfg.model)
    net = SmallVideoDepthNet(mcfg)
    ema = SmallVideoDepthNet(mcfg)
    ema.load_state_dict(net.state_dict())
    ema.requires_grad_(False)
    decay, no_decay, tuned = [], [], []
    for n, p in net.named_parameters():
        (tuned if n.startswith("encoder.pre_tuned.") else no_decay if p.ndim <= 1 else decay).append(p)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay, "lr_factor": 1.0},
              {"params": no_decay, "weight_decay": 0.0, "lr_factor": 1.0}]
    if tuned:  # the pretrained encoder's trained blocks: a smaller step, no decay away from ImageNet's weights
        groups.append({"params": tuned, "weight_decay": 0.0, "lr_factor": cfg.pretrained_lr_factor})
    opt = torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.99))
    return TrainState(net, ema, opt)


def save_checkpoint(state: TrainState, cfg: TrainConfig, path: str | Path) -> None:
    atomic_torch_save(
        {
            "net": state.net.state_dict(),
            "ema": state.ema.state_dict(),
            "opt": state.opt.state_dict(),
            "step": state.step,
            "best": state.best,
            "best_step": state.best_step,
            "history": plain_data(state.history),
            "elapsed": float(state.elapsed),
            "config": cfg.to_dict(),
        },
        path,
    )


def load_checkpoint(state: TrainState, path: str | Path) -> dict[str, Any]:
    ck = load_checkpoint_file(path)
    state.net.load_state_dict(ck["net"])
    state.ema.load_state_dict(ck["ema"])
    state.opt.load_state_dict(ck["opt"])
    state.step = int(ck["step"])
    state.best = float(ck["best"])
    state.best_step = int(ck["best_step"])
    state.history = list(ck["history"])
    state.elapsed = float(ck.get("elapsed", 0.0))
    return ck["config"]


def init_weights(state: TrainState, path: str | Path) -> None:
    """Warm start: network (and EMA) weights from a ``last.pt`` checkpoint (its EMA) or a ``.safetensors``.
    Only a pretrained encoder's zero-initialised projections and trained blocks
    (``encoder.pre_proj/pre_tuned.*``) may be missing."""
    path = Path(path)
    if path.suffix == ".safetensors":
        sd = _load_file(str(path))
    else:
        ck = load_checkpoint_file(path)
        if "ema" not in ck:
            raise ValueError(f"init_from {path}: not a depthsync train checkpoint (no 'ema')")
        sd = ck["ema"]
    for net in (state.net, state.ema):
        missing, unexpected = net.load_state_dict(sd, strict=False)
        bad = [k for k in missing if not k.startswith(("encoder.pre_proj.", "encoder.pre_tuned."))]
        if bad or unexpected:
            raise ValueError(f"init_from {path}: does not match the model: missing {bad[:5]}, "
                             f"unexpected {unexpected[:5]}")


def _walk_text(metrics: dict[str, float]) -> str:
    return f" walkthrough AbsRel {metrics['walk_abs_rel']:.4f}" if "walk_abs_rel" in metrics else ""



class Trainer:
    """Holds the data and the state; :meth:`run` trains until ``cfg.steps`` or ``stop_after``."""

    def __init__(
        self,
        cfg: TrainConfig,
        real: list[PreparedSequence] | None = None,
        val_real: list[tuple[str, np.ndarray, np.ndarray]] | None = None,
        log: Callable[[str], None] = print,
    ):
        self.cfg = cfg
        self.log = log
        self.mcfg = SmallModelConfig.from_dict(cfg.model)
        self.aug = AugmentConfig(**cfg.augment)
        self.syn_cfg = SyntheticConfig(**cfg.synthetic)
        self.pool = SyntheticPool(self.syn_cfg) if self.syn_cfg.enabled else None
        if not cfg.use_real:
            real = [] if real is None else real
            val_real = [] if val_real is None else val_real
        if real is None or val_real is None:
            real_seqs, val_seqs = self._load_real()
            real = real if real is not None else real_seqs
            val_real = val_real if val_real is not None else val_seqs
        self.real = real
        self._real_p = sampling_probabilities(real)
        self.val_real = val_real
        self.val_syn = validation_rooms(cfg.val_synthetic_seed, cfg.val_synthetic, cfg.val_window, cfg.height,
                                        cfg.width)
        self.val_walk = validation_walks(cfg.val_walk_seed, cfg.val_walkthrough, cfg.val_walk_frames,
                                         cfg.val_walk_rooms, cfg.height, cfg.width)
        self.state = build_state(cfg)

    def _load_real(self):
        cfg = self.cfg
        generic = None if cfg.generic_real is None else tuple(cfg.generic_real)
        seqs = read_training_sets(
            cfg.data_root, size=tuple(cfg.real_base_size), include_tum_rpy=cfg.include_tum_rpy, generic=generic
        )
        train, val = [], []
        for s in seqs:
            if s.name in cfg.exclude_real and s.name not in cfg.val_real:
                continue
            if s.name in cfg.val_real:
                small = [resize_rgbd(r, d, (cfg.height, cfg.width)) for r, d in zip(s.rgb, s.depth)]
                val.append((s.name, np.stack([a for a, _ in small]), np.stack([b for _, b in small])))
            else:
                train.append(prepare_sequence(s, weight=float(np.sqrt(len(s)))))
        self.log("real training sequences: " + ", ".join(f"{p.name}({len(p.rgb)})" for p in train))
        self.log("real validation sequences: " + ", ".join(f"{n}({len(r)})" for n, r, _ in val))
        return train, val

    # ------------------------------------------------------------------ batches
    def batch(self, step: int):
        cfg = self.cfg
        rng, gen = step_generators(cfg.seed, step)
        T = int(rng.choice(cfg.clip_lengths))
        B = max(1, cfg.frames_per_batch // T)
        syn_range = self.pool.advance(step) if self.pool is not None else (0, 0)
        rgbs, vals, valids = [], [], []
        for _ in range(B):
            use_real = self.real and (syn_range[1] <= syn_range[0] or rng.random() < cfg.real_fraction)
            if use_real:
                seq = self.real[int(rng.choice(len(self.real), p=self._real_p))]
            else:
                seq = self.pool.scenes[int(rng.integers(syn_range[0], syn_range[1]))]
            r, v, m = sample_clip_from(seq, rng, T, (cfg.height, cfg.width), self.aug)
            rgbs.append(r)
            vals.append(v)
            valids.append(m)
        rgb = torch.from_numpy(np.stack(rgbs))
        values = torch.from_numpy(np.stack(vals))
        valid = torch.from_numpy(np.stack(valids))
        sigma = sample_sigmas(gen, B, self.mcfg, cfg.p_sigma_max)
        s = self.mcfg.latent_scale
        noise = torch.randn((B, T, s * s, cfg.height // s, cfg.width // s), generator=gen)
        return rgb, values, valid, sigma, noise

    # ------------------------------------------------------------------ validation
    def validate(self, net: SmallVideoDepthNet) -> dict[str, float]:
        cfg = self.cfg
        net.eval()
        out: dict[str, float] = {}
        rels: dict[str, list[float]] = {"real": [], "syn": [], "walk": []}
        d1 = []
        for kind, items in (("real", self.val_real), ("syn", self.val_syn), ("walk", self.val_walk)):
            for name, rgb_u8, depth in items:
                n = len(rgb_u8)
                preds = []
                for a in range(0, n, cfg.val_window):
                    b = min(n, a + cfg.val_window)
                    rgb = torch.from_numpy(rgb_u8[a:b]).permute(0, 3, 1, 2).float() / 255.0
                    g = torch.Generator().manual_seed(1234 + a)
                    preds.append(euler_sample(net, rgb, 5, generator=g, autocast=cfg.autocast).numpy())
                if kind == "walk":  # each chunk aligned on its own: the model's competence per window
                    ms = [aligned_depth_metrics(q, depth[i * cfg.val_window : i * cfg.val_window + len(q)])
                          for i, q in enumerate(preds)]
                    m = {k: float(np.nanmean([x[k] for x in ms])) for k in ("abs_rel", "delta1")}
                else:
                    m = aligned_depth_metrics(np.concatenate(preds), depth)
                out[f"{name}/abs_rel"] = m["abs_rel"]
                rels[kind].append(m["abs_rel"])
                d1.append(m["delta1"])
        out["real_abs_rel"] = float(np.mean(rels["real"])) if rels["real"] else float("nan")
        out["syn_abs_rel"] = float(np.mean(rels["syn"])) if rels["syn"] else float("nan")
        if rels["walk"]:
            out["walk_abs_rel"] = float(np.mean(rels["walk"]))
        # selection score: each kind of held-out data present (real sequences, synthetic rooms,
        # walkthroughs) counts as much as each other
        parts = [x for x in (out["real_abs_rel"], out["syn_abs_rel"], out.get("walk_abs_rel", float("nan")))
                 if not math.isnan(x)]
        out["score"] = float(np.mean(parts)) if parts else float("nan")
        out["delta1"] = float(np.mean(d1)) if d1 else float("nan")
        return out

    # ------------------------------------------------------------------ loop
    def run(self, resume: bool = False, stop_after: int | None = None) -> TrainState:
        cfg = self.cfg
        torch.set_num_threads(cfg.threads)
        out = Path(cfg.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        ck = out / "last.pt"
        st = self.state
        if resume and ck.exists():
            load_checkpoint(st, ck)
            self.log(f"resumed from {ck} at step {st.step} (best score {st.best:.4f} at step {st.best_step})")
        elif cfg.init_from:
            init_weights(st, cfg.init_from)
            self.log(f"network initialised from {cfg.init_from}")
        (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
        self.log(
            f"model: {count_parameters(st.net) / 1e6:.2f} M parameters; steps {st.step} -> {cfg.steps}; "
            f"{cfg.frames_per_batch} frames per batch at {cfg.height}x{cfg.width}"
        )
        if cfg.val_initial and cfg.val_every and st.step == 0 and not st.history:
            tv = time.time()
            metrics = self.validate(st.ema)
            st.history.append({"step": 0, "initial": True, **metrics})
            st.best, st.best_step = metrics["score"], 0
            (out / "history.json").write_text(json.dumps(st.history, indent=1))
            self.log(
                f"val step 0 (initial weights): real AbsRel {metrics['real_abs_rel']:.4f} synthetic AbsRel "
                f"{metrics['syn_abs_rel']:.4f}{_walk_text(metrics)} delta1 {metrics['delta1']:.3f} "
                f"score {metrics['score']:.4f} [{time.time() - tv:.0f} s]"
            )
        last_ck = time.time()
        t_run = time.time()
        t_log = time.time()
        acc: dict[str, float] = {}
        nacc = 0
        end = cfg.steps if stop_after is None else min(cfg.steps, st.step + stop_after)
        while st.step < end:
            step = st.step
            rgb, values, valid, sigma, noise = self.batch(step)
            for g in st.opt.param_groups:
                g["lr"] = lr_at(step, cfg) * g.get("lr_factor", 1.0)
            st.net.train()
            loss, parts = diffusion_loss(
                st.net, rgb, values, valid, sigma, noise, cfg.grad_weight, cfg.autocast, cfg.ssi_weight
            )
            st.opt.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(st.net.parameters(), cfg.grad_clip)
            if torch.isfinite(gn):
                st.opt.step()
            ema_update_(st.ema, st.net, step, cfg.ema)
            st.step += 1
            for k, v in {"loss": float(loss.detach()), **parts}.items():
                acc[k] = acc.get(k, 0.0) + v
            nacc += 1
            now = time.time()
            if st.step % cfg.log_every == 0 or st.step == end:
                dt = now - t_log
                t_log = now
                msg = " ".join(f"{k} {v / nacc:.4f}" for k, v in acc.items())
                self.log(
                    f"step {st.step}/{cfg.steps} {msg} lr {lr_at(step, cfg):.2e} "
                    f"{dt / nacc:.2f} s/step elapsed {(st.elapsed + now - t_run) / 60:.1f} min"
                )
                acc, nacc = {}, 0
            if cfg.val_every and (st.step % cfg.val_every == 0 or st.step == cfg.steps):
                tv = time.time()
                metrics = self.validate(st.ema)
                rec = {"step": st.step, **metrics}
                st.history.append(rec)
                improved = metrics["score"] < st.best
                if improved:
                    st.best, st.best_step = metrics["score"], st.step
                    export_weights(
                        st.ema,
                        {"step": st.step, "validation": metrics, "train_config": cfg.to_dict()},
                        out / "best",
                    )
                (out / "history.json").write_text(json.dumps(st.history, indent=1))
                self.log(
                    f"val step {st.step}: real AbsRel {metrics['real_abs_rel']:.4f} synthetic AbsRel "
                    f"{metrics['syn_abs_rel']:.4f}{_walk_text(metrics)} delta1 {metrics['delta1']:.3f} "
                    f"score {metrics['score']:.4f}"
                    f"{' (best, saved)' if improved else ''} [{time.time() - tv:.0f} s]"
                )
            if time.time() - last_ck > cfg.ckpt_minutes * 60 or st.step == end:
                st.elapsed += time.time() - t_run
                t_run = time.time()
                save_checkpoint(st, cfg, ck)
                last_ck = time.time()
        return st
