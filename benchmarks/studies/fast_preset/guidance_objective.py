"""How far two stitched results' geometry guidance got on its own objective, window by window.

    python -m benchmarks.studies.fast_preset.guidance_objective STORE VIDEO NAME_A=STITCHED_KEY NAME_B=STITCHED_KEY
        [--out FILE.json]

Reads the window records that a benchmark (or ``depthsync run``) stored: ``VIDEO/stitched/KEY`` names its
window set (attribute ``windows_set``), and every window's record holds, per guided denoising step, the
geometry guidance's figures (``info.steps[i].geometry``: the objective's unweighted terms and weighted
``total`` before and after the optimisation). For a coarse-to-fine result (``geometry.resolution_factor > 1``
with ``geometry.refine_iters > 0``) the full-resolution end is the refinement's ``final``; its coarse stage's
figures are on the coarse grid and are not compared. A coarse-only result has no full-resolution end and is
refused.

Printed per window and guided step: each result's full-resolution objective at the end of the step, and, where
both results start that step from the same depth (window 0's first guided step: no guidance has acted yet), the
common start. The question it answers: is one result's worse consistency a convergence deficit (it ends higher
on the objective both minimise) or a different optimum (it ends as low or lower)?
"""
from __future__ import annotations

import argparse
import json
import sys


def _full_resolution_end(geometry: dict, name: str, window: str) -> dict:
    if int(geometry.get("resolution_factor", 1)) > 1:
        if "refine" not in geometry:
            raise SystemExit(f"{name}: window {window} ran coarse-only geometry guidance (no refinement): "
                             "its objective is on the coarse grid; expected a full-resolution or coarse-to-fine result")
        return geometry["refine"]["final"]
    return geometry["final"]


def steps_of(video, key: str, name: str) -> dict[str, list[dict]]:
    """``{window: [{step, start (full resolution or None), end}, ...]}`` of stitched result ``key``."""
    rec = video.record(f"stitched/{key}")
    if rec is None:
        raise SystemExit(f"{name}: no complete stitched result {key!r} in this video; "
                         f"it has {', '.join(video.children('stitched')) or 'none'}")
    wset = rec["windows_set"]
    out = {}
    for w in video.children(f"windows/{wset}"):
        wrec = video.record(f"windows/{wset}/{w}")
        if wrec is None:
            raise SystemExit(f"{name}: window {w} of window set {wset} has no completion record")
        rows = []
        for st in wrec["info"].get("steps", []):
            g = st.get("geometry")
            if not g:
                continue
            full = int(g.get("resolution_factor", 1)) == 1
            rows.append({"step": st["step"], "start": g["initial"] if full else None,
                         "end": _full_resolution_end(g, name, w)})
        out[w] = rows
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("store")
    ap.add_argument("video")
    ap.add_argument("results", nargs=2, metavar="NAME=STITCHED_KEY")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from depthsync_storage import DepthStore, StoreError

    try:
        video = DepthStore.open(args.store, mode="r").video(args.video)
    except StoreError as exc:
        raise SystemExit(str(exc)) from None
    named = []
    for item in args.results:
        if "=" not in item:
            raise SystemExit(f"{item!r}: expected NAME=STITCHED_KEY")
        named.append(tuple(item.split("=", 1)))
    (na, ka), (nb, kb) = named
    a, b = steps_of(video, ka, na), steps_of(video, kb, nb)
    if sorted(a) != sorted(b):
        raise SystemExit(f"{na} and {nb} have different windows: {sorted(a)} vs {sorted(b)}")
    rows, lower = [], 0
    print(f"{'window':>7} {'step':>4} {'start':>9} {na + ' end':>12} {nb + ' end':>12}  terms ({na} / {nb})")
    windows = sorted(a)
    for w in windows:
        for i, (ra, rb) in enumerate(zip(a[w], b[w])):
            common = ra["start"] or rb["start"]  # the full-resolution result's start
            start = common["total"] if w == windows[0] and i == 0 and common else None
            ea, eb = ra["end"]["total"], rb["end"]["total"]
            lower += ea < eb
            terms = ", ".join(f"{t} {ra['end'][t]:.3f}/{rb['end'][t]:.3f}" for t in ra["end"] if t != "total")
            print(f"{w:>7} {ra['step']:>4} {'' if start is None else f'{start:.2f}':>9} "
                  f"{ea:>12.2f} {eb:>12.2f}  {terms}")
            rows.append({"window": w, "step": ra["step"], "start": start, na: ra["end"], nb: rb["end"]})
    print(f"{na} ends lower than {nb} in {lower} of {len(rows)} guided steps")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"command": "python -m benchmarks.studies.fast_preset.guidance_objective "
                                  + " ".join(argv or sys.argv[1:]),
                       "store": args.store, "video": args.video, "results": {na: ka, nb: kb}, "rows": rows,
                       "lower": {"name": na, "count": lower, "of": len(rows)}}, f, indent=1)


if __name__ == "__main__":
    main()
