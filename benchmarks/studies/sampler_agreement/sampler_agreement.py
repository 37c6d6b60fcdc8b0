"""How much two predictions of the same frames agree: the precondition of scale guidance.

Scale guidance fits a window's overlap to the previous window's prediction of the same frames, so
it can only find their relative scale when the two predictions agree up to a scale and shift. This
measures that agreement (Pearson correlation over the shared frames' pixels) for the ``depthsync-small``
sampler alone, without stitching or guidance, at windows of ``--window`` frames every 100 frames of
a folder input:

* same window, other seed: the same frames in the same window, two noise seeds (the sampler's own
  randomness);
* next window, other seed: the last ``--overlap`` frames of one window and the first of the next
  (what scale guidance fits), each window with its own seed, as in a run;
* next window, shared noise: the same, but the two windows' initial noise is drawn per frame, so
  the shared frames start from the same noise in both (the sampler is deterministic given it);
* next window, 1 step: the same with one sampling step (the model's mean prediction, nearly
  free of the initial noise);
* 1 step vs 5 steps: one window's two predictions, for reference.

    python -m benchmarks.studies.sampler_agreement.sampler_agreement FOLDER [--weights NAME] [--frames 1200]
        [--window 24] [--overlap 8]
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folder", help="an input folder (e.g. a benchmark's rendered synthetic walk)")
    p.add_argument("--weights", default=None,
                   help="depthsync-small weights (path or shipped name; default the shipped ones)")
    p.add_argument("--frames", type=int, default=1200)
    p.add_argument("--window", type=int, default=24)
    p.add_argument("--overlap", type=int, default=8)
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from depthsync_plugins.builtin.small import SmallDepthModel

    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.models.small_depth import euler_sample

    vi = open_input(args.folder, max_frames=args.frames)
    model = SmallDepthModel(**({"weights": args.weights} if args.weights else {}))
    rgb = torch.from_numpy(vi.frames).permute(0, 3, 1, 2).float() / 255.0
    L, o = args.window, args.overlap

    def pred(a: int, seed: int, steps: int = 5) -> np.ndarray:
        return euler_sample(model.net, rgb[a : a + L], steps, generator=torch.Generator().manual_seed(seed)).numpy()

    def corr(x: np.ndarray, y: np.ndarray) -> float:
        return float(np.corrcoef(x.ravel(), y.ravel())[0, 1])

    rows: dict[str, list[float]] = {k: [] for k in ("same window, other seed", "next window, other seed",
                                                    "next window, shared noise", "next window, 1 step",
                                                    "1 step vs 5 steps")}
    s = model.net.cfg.latent_scale
    latent = (s * s, rgb.shape[2] // s, rgb.shape[3] // s)
    starts = list(range(100, len(rgb) - 2 * L, 100))
    for a in starts:
        p0, p1, n1 = pred(a, 0), pred(a, 1), pred(a + L - o, 1)
        q0, q1 = pred(a, 0, 1), pred(a + L - o, 1, 1)
        rows["same window, other seed"].append(corr(p0[L - o :], p1[L - o :]))
        rows["next window, other seed"].append(corr(p0[L - o :], n1[:o]))
        frame_noise = torch.randn((2 * L - o, *latent), generator=torch.Generator().manual_seed(a))
        f0 = euler_sample(model.net, rgb[a : a + L], 5, noise=frame_noise[:L]).numpy()
        f1 = euler_sample(model.net, rgb[a + L - o : a + 2 * L - o], 5, noise=frame_noise[L - o :]).numpy()
        rows["next window, shared noise"].append(corr(f0[L - o :], f1[:o]))
        rows["next window, 1 step"].append(corr(q0[L - o :], q1[:o]))
        rows["1 step vs 5 steps"].append(corr(q0[L - o :], p0[L - o :]))
    report = {"command": "python -m benchmarks.studies.sampler_agreement.sampler_agreement "
                         + " ".join(sys.argv[1:] if argv is None else argv),
              "model": f"{model.name} {model.version}", "windows_at": starts, "window": L, "overlap": o,
              "median": {k: float(np.median(v)) for k, v in rows.items()},
              "min": {k: float(np.min(v)) for k, v in rows.items()}}
    for k, v in rows.items():
        print(f"{k:26s} correlation median {np.median(v):.3f}  min {np.min(v):.3f}  ({len(v)} windows)")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(report, fh, indent=1)
        print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
