"""Where two stitched results' MFC differ: per adjacent frame pair, by position in the window stride.

    python -m benchmarks.studies.fast_preset.mfc_by_frame STORE VIDEO DECODED_KEY \\
        NAME_A=STITCHED_KEY NAME_B=STITCHED_KEY [--stride 60] [--overlap 30] [--out FILE.json]

Reads ``VIDEO/stitched/KEY/disparity`` and the decoded input's ground truth (``VIDEO/decoded/DECODED_KEY/gt``:
depth and camera-to-world poses; ``intrinsics``) from a store a benchmark wrote (the keys are the folder
names under ``stitched/`` and ``decoded/``; the stitched group's ``config_hash`` attribute is the
benchmark's ``config_hash``). Each result is aligned once globally
(``evaluation.metrics.align_disparity_global``, as the benchmark does), then ``evaluation.metrics.mfc``
is computed for every adjacent pair on its own. Printed: the two means (equal to the benchmark's MFC), the
ratio A / B over the pairs inside the overlaps (the first ``--overlap`` frames of each stride after the
first) and elsewhere, and per stride of ``--stride`` frames (window ``k`` starts at ``k * stride``).
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("video")
    ap.add_argument("decoded")
    ap.add_argument("results", nargs=2, metavar="NAME=STITCHED_KEY")
    ap.add_argument("--stride", type=int, default=60)
    ap.add_argument("--overlap", type=int, default=30)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import zarr

    from depthsync_tasks.evaluation.alignment import align_disparity_global
    from depthsync_tasks.evaluation.metrics import mfc

    v = zarr.open_group(args.store, mode="r")[args.video]
    dec = v["decoded"][args.decoded]
    gt, poses, K = (np.asarray(dec["gt"]["depth"]), np.asarray(dec["gt"]["poses"]), np.asarray(dec["intrinsics"]))
    per = {}
    for item in args.results:
        name, _, key = item.partition("=")
        disp = np.asarray(v["stitched"][key]["disparity"])
        T = disp.shape[0]
        aligned, _ = align_disparity_global(disp, gt[:T])
        per[name] = np.array([mfc(aligned[i:i + 2], poses[i:i + 2], K)["mfc"] for i in range(T - 1)])
    (na, a), (nb, b) = per.items()
    j = np.arange(1, len(a) + 1)  # pair (j-1, j), by its later frame
    overlap = (j >= args.stride) & (j % args.stride < args.overlap)
    out = {"means": {na: float(a.mean()), nb: float(b.mean())},
           "ratio_overlap": float(a[overlap].mean() / b[overlap].mean()),
           "ratio_elsewhere": float(a[~overlap].mean() / b[~overlap].mean()),
           "ratio_by_stride": [float(a[j // args.stride == k].mean() / b[j // args.stride == k].mean())
                               for k in np.unique(j // args.stride)]}
    print(f"MFC {na} {out['means'][na]:.5f}, {nb} {out['means'][nb]:.5f}; {na} / {nb}: overlaps "
          f"{out['ratio_overlap']:.3f}, elsewhere {out['ratio_elsewhere']:.3f}")
    print("by stride:", " ".join(f"{r:.3f}" for r in out["ratio_by_stride"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
