"""The benchmark report: markdown tables in the shape of the paper's Tables 1, 3 and 6, and the
pictures people would rather look at than read.

``write_report(results, out_dir, visuals)`` takes the JSON-able ``results`` of
``depthsync_flows.benchmark`` and, per dataset, the arrays of ``visuals`` (image columns over time
and one frame's absolute-error maps) and writes ``README.md`` plus PNGs into ``out_dir``.
"""
from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np

#: metric columns of the length table: (key in a length entry, header, lower is better)
LENGTH_COLUMNS = [
    ("abs_rel", "AbsRel↓", True),
    ("delta1", "δ1↑", False),
    ("abs_rel_pw", "AbsRel per-window↓", True),
    ("drift", "drift (global − per-window)↓", True),
    ("scale_spread", "window scale spread↓", True),
    ("mfc", "MFC↓", True),
    ("frame_scale_spread", "frame scale spread↓", True),
    ("disparity_corr", "disparity r↑", False),
]
ABLATION_COLUMNS = [
    ("abs_rel", "AbsRel↓", True),
    ("delta1", "δ1↑", False),
    ("mfc", "MFC↓", True),
    ("frame_scale_spread", "frame scale spread↓", True),
    ("disparity_corr", "disparity r↑", False),
    ("ate", "ATE↓", True),
    ("rpe_trans", "RPE t↓", True),
    ("rpe_rot", "RPE r (deg)↓", True),
    ("scale_spread", "scale spread↓", True),
    ("drift", "drift↓", True),
]


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _best(values: list[Any], lower: bool) -> Any:
    nums = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    if not nums:
        return None
    return min(nums) if lower else max(nums)


def scale_spread(scales: list[float | None]) -> float | None:
    """Spread of the per-window fitted scales: std / mean (coefficient of variation)."""
    s = np.array([x for x in scales if x is not None and math.isfinite(x)], dtype=np.float64)
    if s.size < 2 or abs(s.mean()) < 1e-12:
        return None
    return float(s.std() / abs(s.mean()))


def derived(entry: dict[str, Any]) -> dict[str, Any]:
    """A length entry with the figures computed from it: ``scale_spread`` of its per-window scales
    and ``drift``, global minus per-window AbsRel (the error that only cross-window scale drift adds)."""
    out = dict(entry)
    out["scale_spread"] = scale_spread(entry.get("window_scales") or [])
    g, pw = entry.get("abs_rel"), entry.get("abs_rel_pw")
    out["drift"] = float(g - pw) if isinstance(g, (int, float)) and isinstance(pw, (int, float)) else None
    return out


def length_table(results: dict[str, Any], dataset: str) -> str:
    """Markdown: rows preset x video length (the paper's Table 1 layout)."""
    presets = list(results["datasets"][dataset]["presets"])
    lengths = results["datasets"][dataset]["lengths"]
    header = "| length | windows | preset | " + " | ".join(h for _, h, _ in LENGTH_COLUMNS) + " |"
    lines = [header, "|" + "---|" * (3 + len(LENGTH_COLUMNS))]
    for L in lengths:
        rows = [derived(results["datasets"][dataset]["presets"][p]["lengths"].get(str(L), {})) for p in presets]
        best = {k: _best([r.get(k) for r in rows], lower) for k, _, lower in LENGTH_COLUMNS}
        for i, (p, r) in enumerate(zip(presets, rows)):
            cells = []
            for k, _, _ in LENGTH_COLUMNS:
                v = r.get(k)
                text = _fmt(v, 4 if k in ("scale_spread", "drift") else 3)
                cells.append(f"**{text}**" if v is not None and v == best[k] and len(presets) > 1 else text)
            first = f"{L}" if i == 0 else ""
            wins = f"{r.get('windows', '–')}" if i == 0 else ""
            lines.append(f"| {first} | {wins} | {p} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ablation_table(results: dict[str, Any], dataset: str, length: int) -> str:
    """Markdown: one row per preset at one length (the paper's Table 3 layout)."""
    presets = list(results["datasets"][dataset]["presets"])
    rows = []
    for p in presets:
        rows.append(derived(results["datasets"][dataset]["presets"][p]["lengths"].get(str(length), {})))
    best = {k: _best([r.get(k) for r in rows], lower) for k, _, lower in ABLATION_COLUMNS}
    lines = ["| preset | " + " | ".join(h for _, h, _ in ABLATION_COLUMNS) + " |",
             "|" + "---|" * (1 + len(ABLATION_COLUMNS))]
    for p, r in zip(presets, rows):
        cells = []
        for k, _, _ in ABLATION_COLUMNS:
            v = r.get(k)
            text = _fmt(v, 4 if k in ("mfc", "scale_spread", "frame_scale_spread", "rpe_trans", "drift") else 3)
            cells.append(f"**{text}**" if v is not None and v == best[k] and len(presets) > 1 else text)
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cost_table(results: dict[str, Any], dataset: str) -> str:
    """Markdown: wall time and peak memory per preset (the paper's Table 6 analogue)."""
    presets = results["datasets"][dataset]["presets"]
    lines = ["| preset | frames | wall time (s) | s / frame | denoiser (s) | VAE (s) | scale guidance (s) | "
             "geometry guidance (s) | guidance per window (s) | post (s) | peak RSS (MB) |", "|" + "---|" * 11]
    for p, d in presets.items():
        c = d.get("cost", {})
        frames = c.get("frames") or 0
        wall = c.get("wall_s")
        per = wall / frames if wall is not None and frames else None
        t = c.get("timing", {})
        n_win = c.get("windows")
        guid = float(t.get("scale_guidance") or 0.0) + float(t.get("geometry_guidance") or 0.0)
        per_win = guid / n_win if n_win else None
        lines.append(
            f"| {p} | {frames} | {_fmt(wall, 1)} | {_fmt(per, 3)} | {_fmt(t.get('denoiser'), 1)} | "
            f"{_fmt(t.get('vae'), 1)} | {_fmt(t.get('scale_guidance'), 1)} | {_fmt(t.get('geometry_guidance'), 1)} | "
            f"{_fmt(per_win, 2)} | {_fmt(t.get('post'), 1)} | {_fmt(c.get('peak_rss_mb'), 0)} |"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------- pictures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_lengths(results: dict[str, Any], dataset: str, path: str) -> None:
    """AbsRel and δ1 against video length, one line per preset."""
    plt = _plt()
    d = results["datasets"][dataset]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, (k, title) in zip(axes, [("abs_rel", "AbsRel (global alignment) ↓"), ("delta1", "δ1 (global alignment) ↑"),
                                     ("abs_rel_pw", "AbsRel (per-window alignment) ↓")]):
        for p, pd in d["presets"].items():
            xs, ys = [], []
            for L in d["lengths"]:
                v = pd["lengths"].get(str(L), {}).get(k)
                if v is not None:
                    xs.append(L)
                    ys.append(v)
            ax.plot(xs, ys, marker="o", label=p)
        ax.set_xlabel("video length (frames)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{dataset}: accuracy against video length", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_window_scales(results: dict[str, Any], dataset: str, length: int, path: str) -> None:
    """Per-window fitted scale (each window aligned to GT on its own, relative to the global fit)
    against window index: the cross-window drift that scale guidance removes."""
    plt = _plt()
    d = results["datasets"][dataset]
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for p, pd in d["presets"].items():
        sc = pd["lengths"].get(str(length), {}).get("window_scales") or []
        if sc:
            ax.plot(range(len(sc)), sc, marker="o", label=f"{p} (spread {_fmt(scale_spread(sc), 3)})")
    ax.axhline(1.0, color="k", lw=0.8, ls=":")
    ax.set_xlabel("window index")
    ax.set_ylabel("per-window scale / global scale")
    ax.set_title(f"{dataset}, {length} frames: per-window fitted scale", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_time_slice(visual: dict[str, Any], dataset: str, path: str) -> None:
    """One image column over time (the paper's Fig. 4): colour, ground truth, each preset."""
    plt = _plt()
    rows = [("colour", visual["rgb_slice"], None)] + [("ground truth", visual["gt_slice"], "depth")]
    rows += [(p, s, "depth") for p, s in visual["pred_slices"].items()]
    gt = np.asarray(visual["gt_slice"], np.float32)
    valid = gt[gt > 0]
    vmin, vmax = (float(np.percentile(valid, 2)), float(np.percentile(valid, 98))) if valid.size else (None, None)
    fig, axes = plt.subplots(len(rows), 1, figsize=(10, 1.25 * len(rows) + 0.6))
    for ax, (name, img, kind) in zip(np.atleast_1d(axes), rows):
        img = np.asarray(img)
        if kind is None:
            ax.imshow(img, aspect="auto")
        else:
            ax.imshow(np.where(img > 0, img, np.nan), aspect="auto", cmap="turbo", vmin=vmin, vmax=vmax)
        ax.set_ylabel(name, rotation=0, ha="right", va="center", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    np.atleast_1d(axes)[-1].set_xlabel(f"frame (column x={visual['column']} of every frame, left to right = time)")
    fig.suptitle(f"{dataset}: time slice, depth after one global alignment per video", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_error_maps(visual: dict[str, Any], dataset: str, path: str) -> None:
    """Absolute relative error |d - d_gt| / d_gt of one frame per preset."""
    plt = _plt()
    maps = visual["error_maps"]
    n = len(maps) + 1
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n, 2.4))
    axes = np.atleast_1d(axes)
    axes[0].imshow(visual["rgb_frame"])
    axes[0].set_title(f"frame {visual['frame']}", fontsize=8)
    im = None
    for ax, (p, m) in zip(axes[1:], maps.items()):
        m = np.asarray(m, np.float32)
        im = ax.imshow(np.where(np.isfinite(m), m, np.nan), cmap="magma", vmin=0, vmax=0.5)
        ax.set_title(f"{p}\nmean {np.nanmean(m):.3f}", fontsize=8)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if im is not None:
        fig.colorbar(im, ax=axes.tolist(), fraction=0.02, label="abs. rel. error")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def write_report(results: dict[str, Any], out_dir: str, visuals: dict[str, dict[str, Any]] | None = None) -> str:
    """Write ``README.md``, ``results.json`` and the PNGs into ``out_dir``; returns the markdown path."""
    os.makedirs(out_dir, exist_ok=True)
    visuals = visuals or {}
    md = ["# depthsync benchmark", ""]
    md.append(f"Produced by: `{results.get('command', '')}`")
    md.append("")
    meta = results.get("meta", {})
    if meta:
        md.append("| setting | value |")
        md.append("|---|---|")
        for k, v in meta.items():
            md.append(f"| {k} | {v} |")
        md.append("")
    md.append(
        "Depth metrics after one least-squares scale and shift per video in disparity space (prediction "
        "to 1/GT), then AbsRel and δ1 in depth clipped to [1e-3, max depth]. *Per-window* aligns each window "
        "on its own (the paper's Fig. 3): the gap between the two is cross-window scale drift. MFC: each "
        "frame's aligned depth warped to its neighbour with ground-truth poses, mean relative difference. "
        "ATE / RPE: poses from the predicted depth and the tracks (PnP-RANSAC per adjacent pair, chained) "
        "against ground truth, similarity-aligned. Scale spread: std / mean of the per-window fitted scales. "
        "Frame scale spread: std over frames of the log of each frame's own scale to GT after the global "
        "alignment (a flat prediction, which MFC rewards, cannot win it). Disparity r: mean over frames of "
        "the Pearson correlation of predicted and true disparity (a constant frame counts 0). "
        "Drift: global minus per-window AbsRel. Window scale spread: the scale spread at that length. "
        "Best value per length in bold."
    )
    md.append("")
    for ds, d in results["datasets"].items():
        slug = "".join(c if c.isalnum() else "_" for c in ds)
        longest = max(d["lengths"])
        md.append(f"## {ds}")
        md.append("")
        if d.get("note"):
            md.append(d["note"])
            md.append("")
        md.append("### Accuracy against video length (the paper's Table 1)")
        md.append("")
        md.append(length_table(results, ds))
        md.append("")
        md.append(f"### Presets at {longest} frames (the paper's Table 3)")
        md.append("")
        md.append(ablation_table(results, ds, longest))
        md.append("")
        md.append("### Cost (the paper's Table 6 analogue)")
        md.append("")
        md.append(cost_table(results, ds))
        md.append("")
        plot_lengths(results, ds, os.path.join(out_dir, f"{slug}_lengths.png"))
        plot_window_scales(results, ds, longest, os.path.join(out_dir, f"{slug}_window_scales.png"))
        md.append(f"![metrics against length]({slug}_lengths.png)")
        md.append("")
        md.append(f"![per-window scales]({slug}_window_scales.png)")
        md.append("")
        if ds in visuals:
            plot_time_slice(visuals[ds], ds, os.path.join(out_dir, f"{slug}_time_slice.png"))
            plot_error_maps(visuals[ds], ds, os.path.join(out_dir, f"{slug}_errors.png"))
            md.append(f"![time slice]({slug}_time_slice.png)")
            md.append("")
            md.append(f"![error maps]({slug}_errors.png)")
            md.append("")
    findings = results.get("findings")
    if findings:
        md.append("## Findings against the paper's claims")
        md.append("")
        for f in findings:
            md.append(f"- {f}")
        md.append("")
    path = os.path.join(out_dir, "README.md")
    with open(path, "w") as fh:
        fh.write("\n".join(md))
    with open(os.path.join(out_dir, "results.json"), "w") as fh:
        json.dump(results, fh, indent=1, sort_keys=True)
    return path


def findings(results: dict[str, Any], dataset: str, length: int) -> list[str]:
    """The paper's claims checked on one dataset and length, each stated as measured."""
    out = []
    pres = results["datasets"][dataset]["presets"]

    def get(p, k):
        return pres.get(p, {}).get("lengths", {}).get(str(length), {}).get(k)

    b, pp, pb = "baseline", "paper", "post-both"
    if get(b, "abs_rel") is not None and get(pp, "abs_rel") is not None:
        rel = (get(b, "abs_rel") - get(pp, "abs_rel")) / get(b, "abs_rel")
        out.append(
            f"{dataset}, {length} frames: `paper` AbsRel {get(pp, 'abs_rel'):.3f} "
            f"vs `baseline` {get(b, 'abs_rel'):.3f} ({rel * 100:+.1f}% improvement; the paper's claim is ≥ 10%): "
            f"{'holds' if rel >= 0.10 else 'does not hold'}."
        )
    for k, name, lower in (("delta1", "δ1", False), ("mfc", "MFC", True)):
        if get(b, k) is not None and get(pp, k) is not None:
            better = get(pp, k) < get(b, k) if lower else get(pp, k) > get(b, k)
            out.append(f"{dataset}, {length} frames: `paper` {name} {get(pp, k):.4f} vs `baseline` {get(b, k):.4f}: "
                       f"{'improves' if better else 'does not improve'}.")
    if get(pb, "abs_rel") is not None and get(pp, "abs_rel") is not None:
        better = get(pp, "abs_rel") < get(pb, "abs_rel")
        out.append(f"{dataset}, {length} frames: `paper` AbsRel {get(pp, 'abs_rel'):.3f} vs `post-both` "
                   f"{get(pb, 'abs_rel'):.3f}: {'paper is better' if better else 'paper is not better'}.")
    if get(b, "mfc") is not None and get(pp, "mfc") is not None and get(b, "mfc") > 0:
        r = get(pp, "mfc") / get(b, "mfc")
        out.append(f"{dataset}, {length} frames: `paper` MFC is {r:.2f}x `baseline`'s (target ≤ 0.5x, halved): "
                   f"{'holds' if r <= 0.5 else 'does not hold'}.")
    db, dp = derived(pres.get(b, {}).get("lengths", {}).get(str(length), {}))["drift"], \
        derived(pres.get(pp, {}).get("lengths", {}).get(str(length), {}))["drift"]
    if db is not None and dp is not None:
        ok = db > 0 and dp <= 0.5 * db
        out.append(f"{dataset}, {length} frames: drift (global − per-window AbsRel) `paper` {dp:.4f} vs `baseline` "
                   f"{db:.4f} (target: halved): {'holds' if ok else 'does not hold'}.")
    sb, ss = scale_spread(get(b, "window_scales") or []), scale_spread(get("scale", "window_scales") or [])
    if sb is not None and ss is not None:
        out.append(f"{dataset}, {length} frames: spread of per-window scales `scale` {ss:.4f} vs `baseline` {sb:.4f}: "
                   f"{'shrinks' if ss < sb else 'does not shrink'}.")
    return out
