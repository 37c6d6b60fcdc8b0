"""Tables and the gain-against-competence figure of ``benchmarks.studies.oracle.competence``'s results, for
``benchmarks/report/competence/`` (the oracle: **an instrument for testing the method, not a depth
estimator**).

    python -m benchmarks.studies.oracle.competence_report [--results benchmarks/studies/oracle/results/competence]
        [--out benchmarks/report/competence]

Writes ``tables.md`` (Table 1, Table 3, the gain table) and ``gain.png`` into ``--out``; the README beside
them says what they show.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

#: the shipped depthsync-small (third generation) measured with ``depthsync benchmark``: (where, length,
#: baseline per-window AbsRel, baseline AbsRel, paper AbsRel, baseline drift, paper drift, baseline d1, paper d1)
SHIPPED = [
    ("depthsync-small, 7-Scenes", 450, 0.184, 0.237, 0.230, 0.0532, 0.0542, 0.500, 0.502,
     "benchmarks/report/third-generation/main/README.md"),
    ("depthsync-small, walk 910001", 1000, 0.267, 0.324, 0.327, 0.0571, 0.0659, 0.428, 0.425,
     "benchmarks/report/long-synthetic/third-generation/README.md"),
]
ORDER = ["baseline", "scale", "scale-auto", "lite", "lite-auto", "geometry", "paper", "paper-auto", "fast",
         "fast-auto", "post-scale", "post-geometry", "post-both", "geometry-fast", "post-geometry-fast",
         "post-both-fast"]
COLS = [("abs_rel", "AbsRel↓", 4), ("delta1", "δ1↑", 3), ("per_window_abs_rel", "per-window↓", 4),
        ("drift", "drift↓", 4), ("window_scale_spread", "window scale spread↓", 3), ("mfc", "MFC↓", 4),
        ("frame_scale_spread", "frame scale spread↓", 3), ("disparity_corr", "disparity r↑", 3)]


def load(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]


def cells(rows: list[dict], inp: str, error: float) -> dict[tuple[str, int], dict]:
    """(variant, length) -> figures; a length measured by several runs comes from the longest run."""
    out: dict[tuple[str, int], tuple[int, dict]] = {}
    for r in rows:
        if not r["input"].startswith(inp) or r["error"] != error or r.get("changed"):
            continue
        for L, fig in r["lengths"].items():
            k = (r["variant"], int(L))
            if k not in out or r["run_frames"] > out[k][0]:
                out[k] = (r["run_frames"], {**fig, "seconds": r["seconds"], "run_frames": r["run_frames"]})
    return {k: v for k, (_, v) in out.items()}


def table(c: dict, lengths: list[int], variants: list[str]) -> list[str]:
    lines = ["| length | variant | " + " | ".join(h for _, h, _ in COLS) + " | vs baseline |",
             "|---" * (len(COLS) + 3) + "|"]
    for L in lengths:
        base = c.get(("baseline", L))
        for v in variants:
            f = c.get((v, L))
            if f is None:
                continue
            gain = "" if base is None or v == "baseline" else f"{100 * (1 - f['abs_rel'] / base['abs_rel']):+.1f} %"
            vals = " | ".join("–" if f.get(k) is None else f"{f[k]:.{d}f}" for k, _, d in COLS)
            lines.append(f"| {L} | `{v}` | {vals} | {gain} |")
    return lines


def gains(rows: list[dict], length: int, variants: list[str]) -> list[dict]:
    """Per error and variant at ``length`` on the walk: gains over baseline (AbsRel %, drift %, delta1 points)."""
    out = []
    errors = sorted({r["error"] for r in rows if r["input"].startswith("synthetic walk") and not r.get("changed")})
    for e in errors:
        c = cells(rows, "synthetic walk", e)
        b = c.get(("baseline", length))
        if b is None:
            continue
        for v in variants:
            f = c.get((v, length))
            if f is None:
                continue
            out.append({"error": e, "variant": v, "length": length, "base_per_window": b["per_window_abs_rel"],
                        "base_abs_rel": b["abs_rel"], "abs_rel": f["abs_rel"],
                        "gain_abs_rel": 100 * (1 - f["abs_rel"] / b["abs_rel"]),
                        "gain_drift": 100 * (1 - f["drift"] / b["drift"]) if b["drift"] > 0 else None,
                        "gain_delta1": 100 * (f["delta1"] - b["delta1"])})
    return out


def figure(g: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    styles = {"paper-auto": ("C0", "o"), "paper": ("C3", "v"), "fast-auto": ("C1", "s"), "fast": ("C4", "D"),
              "scale-auto": ("C2", "^"), "post-scale": ("C7", "x")}
    for ax, key, label in zip(axes, ("gain_abs_rel", "gain_drift", "gain_delta1"),
                              ("AbsRel gain over baseline (%)", "drift reduction (%)", "δ1 gain (points)")):
        for v, (col, mk) in styles.items():
            for L, ls in ((450, "-"), (1000, "--")):
                pts = sorted((r["base_per_window"], r[key], r["error"]) for r in g
                             if r["variant"] == v and r["length"] == L and r[key] is not None)
                if not pts:
                    continue
                ax.plot([p[0] for p in pts], [p[1] for p in pts], ls, color=col, marker=mk, label=f"{v}, {L} frames")
                if v in ("paper-auto", "fast-auto", "fast") or (v == "scale-auto" and L == 1000):
                    for x, y, e in pts:
                        ax.annotate(f"{e:g}", (x, y), textcoords="offset points", xytext=(3, 4), fontsize=7,
                                    color=col)
        for name, L, pw, b, p, db, dp, d1b, d1p, _ in SHIPPED:
            y = {"gain_abs_rel": 100 * (1 - p / b), "gain_drift": 100 * (1 - dp / db),
                 "gain_delta1": 100 * (d1p - d1b)}[key]
            ax.plot([pw], [y], "k*", ms=12)
            ax.annotate(f"{name}, {L}", (pw, y), textcoords="offset points", xytext=(-10, -14), fontsize=7)
        ax.axhline(0, color="grey", lw=0.8)
        if key == "gain_abs_rel":
            ax.axhline(10, color="grey", lw=0.8, ls=":")
            ax.text(ax.get_xlim()[0], 10.5, "paper's claim: 10 %", fontsize=7, color="grey")
        if key == "gain_drift":
            ax.axhline(50, color="grey", lw=0.8, ls=":")
            ax.text(ax.get_xlim()[0], 51, "drift halved", fontsize=7, color="grey")
        ax.set_xlabel("base model's per-window AbsRel (baseline)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("DepthSync's gain against the base model's competence: the oracle (an instrument, not a depth "
                 "estimator) along its error dial (numbers)\nheld-out walk 9,400,001, windows 90/30, 96x128; "
                 "stars: the shipped depthsync-small (its own benchmark reports)", fontsize=9)
    fig.tight_layout()
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    plt.close(fig)
    # a palette of 64 colours: the lines and labels unchanged to the eye, the file a quarter of the size
    Image.open(buf).convert("RGB").quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", default="benchmarks/studies/oracle/results/competence")
    p.add_argument("--out", default="benchmarks/report/competence")
    args = p.parse_args(argv)
    rows = load(Path(args.results))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = ["# Tables (generated by `python -m benchmarks.studies.oracle.competence_report`)", "",
          "The oracle base model, **an instrument for testing the method, not a depth estimator**, at its frozen",
          "DepthCrafter calibration (`setting=depthcrafter`, `error` 1 unless stated). Windows 90/30 at 96x128.", ""]
    for inp, title, lengths in (("synthetic walk", "Held-out synthetic walk 9,400,001", [150, 270, 450, 1000]),
                                ("7-Scenes", "7-Scenes RedKitchen", [150, 270, 450, 600])):
        c = cells(rows, inp, 1.0)
        md += [f"## {title}: accuracy against length (Table 1)", ""]
        md += table(c, lengths, ORDER) + [""]
        md += [f"## {title}: the presets at 450 frames (Table 3)", ""]
        md += table(c, [450], ORDER) + [""]
        secs = {v: c[(v, 450)]["seconds"] / c[(v, 450)]["run_frames"] * 450 for v in ORDER if (v, 450) in c}
        md += ["Run time for 450 frames on this shared 2-core CPU (s, scaled from the run's length): " +
               ", ".join(f"`{v}` {s:.0f}" for v, s in secs.items()), ""]
    g = [r for L in (450, 1000) for r in gains(rows, L, ["scale-auto", "post-scale", "fast-auto", "fast",
                                                         "paper-auto", "paper"])]
    md += ["## Gain over baseline against the error dial (held-out walk)", "",
           "| frames | error | baseline per-window | baseline AbsRel | variant | AbsRel | AbsRel gain "
           "| drift reduction | δ1 gain (points) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(g, key=lambda r: (r["length"], r["error"], ORDER.index(r["variant"]))):
        dr = "–" if r["gain_drift"] is None else f"{r['gain_drift']:+.0f} %"
        md.append(f"| {r['length']} | {r['error']:g} | {r['base_per_window']:.4f} | {r['base_abs_rel']:.4f} | "
                  f"`{r['variant']}` | {r['abs_rel']:.4f} | {r['gain_abs_rel']:+.1f} % | {dr} | "
                  f"{r['gain_delta1']:+.1f} |")
    md += ["", "The shipped depthsync-small on the same axes (its own `depthsync benchmark` reports):", "",
           "| where | frames | baseline per-window | baseline | paper | AbsRel gain | drift reduction | δ1 gain | "
           "source |", "|---|---|---|---|---|---|---|---|---|"]
    for name, L, pw, b, pp, db, dp, d1b, d1p, src in SHIPPED:
        md.append(f"| {name} | {L} | {pw:.3f} | {b:.3f} | {pp:.3f} | {100 * (1 - pp / b):+.1f} % | "
                  f"{100 * (1 - dp / db):+.0f} % | {100 * (d1p - d1b):+.1f} | `{src}` |")
    (out / "tables.md").write_text("\n".join(md) + "\n")
    (out / "gain.json").write_text(json.dumps(g, indent=1) + "\n")
    if g:
        figure(g, out / "gain.png")
    print(f"wrote {out / 'tables.md'}" + (f" and {out / 'gain.png'}" if g else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
