"""Why scale guidance does or does not remove drift: how well a window's overlap with the previous
window tells their relative scale, measured on the windows a benchmark run stored.

For every pair of consecutive windows ``k-1, k`` of a run (one preset), from the stored final
window values (the model's disparity, before stitching):

* the **true** relative scale: ``a_k / a_(k-1)``, ``a_k`` the least-squares scale of window ``k``'s
  values to the ground-truth disparity over its frames (what scale alignment should find: with it,
  both windows map to the ground truth by the same scale);
* the scale that the overlap gives, fitted as scale guidance fits it (window ``k``'s first overlap
  frames to window ``k-1``'s values of the same frames): by least squares (``lstsq``, the paper's)
  and by the symmetric fit (``symmetric``), and their log errors against the true one;
* the correlation of the two windows' values on the overlap (1: the windows agree up to an affine
  map; near 0: the overlap cannot tell the scale).

Chained over the video, the fitted scales multiply: ``chain`` is the log of the product of the
fitted over the true relative scales up to each window (0 everywhere for a perfect fit), whose
spread is the drift that chained alignment adds.

    python -m benchmarks.studies.scale_chain.scale_chain STORE [--video NAME] [--presets baseline] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import json
import sys

from depthsync_tasks.evaluation.scale_chain import analyse_windows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("store")
    p.add_argument("--video", default=None, help="video group (default: every one in the store)")
    p.add_argument("--presets", default="baseline", help="comma-separated presets whose windows to analyse")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    from depthsync_flows.tasks.store import decoded_path
    from depthsync_storage import DepthStore, layout

    st = DepthStore.open(args.store, mode="r")
    wanted = set(args.presets.split(","))
    report = {"command": "python -m benchmarks.studies.scale_chain.scale_chain "
                         + " ".join(sys.argv[1:] if argv is None else argv),
              "videos": {}}
    for name in st.video_ids():
        if args.video and name != args.video:
            continue
        v = st.video(name)
        for key in v.children("windows"):
            ws = v.children(f"windows/{key}")
            recs = [v.record(f"windows/{key}/{w}") for w in ws]
            if not ws or any(r is None for r in recs):  # no windows or an unfinished run
                continue
            preset = json.loads(recs[0]["config_json"]).get("preset")
            if preset not in wanted:
                continue
            frames_path = next(iter(recs[0]["requires"]))  # decoded/<key>/frames
            gt = v.read(decoded_path(frames_path.rsplit("/", 1)[0], layout.GT_DEPTH))
            wins = sorted((int(r["start"]), int(r["end"]), v.read(f"windows/{key}/{w}/values"))
                          for w, r in zip(ws, recs))
            res = analyse_windows(wins, gt)
            report["videos"].setdefault(name, {})[f"{preset} ({key})"] = res
            print(f"{name} {preset} ({len(wins)} windows): overlap correlation median {res['corr_median']:.3f}, "
                  f"below 0.5 in {100 * res['corr_below_0.5']:.0f} % of pairs; per-window GT scale log-std "
                  f"{res['true_log_scale_std']:.3f}")
            for m in ("lstsq", "symmetric"):
                print(f"    {m:9s}: median |log error| of the overlap's relative scale "
                      f"{res[f'{m}_median_abs_log_error']:.3f}, "
                      f"sign flips {res[f'{m}_sign_flips']}, "
                      f"chained log error at the end {res[f'{m}_chain_final']:+.2f} "
                      f"(largest {res[f'{m}_chain_max_abs']:.2f})")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(report, fh, indent=1)
        print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
