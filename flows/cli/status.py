"""``depthsync status STORE [--video ID] [--json] [--verify]``: where every video of a store stands.

For each video: whether a run is writing it now (the holder of its lock or lease: process, host,
since when), its decodes, each set of windows with how many of its windows are complete out of how
many its configuration plans, the finished stitched results and metrics, and one state:

- ``writing``: a run holds the video's lock (on S3 its lease) now;
- ``finished``: a stitched result is complete and no window set was left part-done after it;
- ``partial``: windows were written and no run holds the video (a run was stopped or failed: the
  next run of the same settings resumes from the complete windows);
- ``claimed``: the video has a group and nothing computed yet.

It only reads: completion records, as the runs read them (``depthsync_storage.layout``), so a half-written
window never counts as complete. ``--verify`` also reads every complete result's chunks back against the
checksums in its record (``VideoGroup.verify``) and lists each one that fails (exit 1) or that was written
before records carried checksums ("unverifiable (written before checksums)", trusted as before).
"""
from __future__ import annotations

import argparse
import json
from typing import Any

from depthsync_flows.cli.common import UsageError, add_store_reader, print_json, print_table


def add_parser(sub: Any) -> None:
    p = add_store_reader(sub, "status", "where every video of a store stands: writing, finished, partial")
    p.add_argument("--verify", action="store_true",
                   help="also read every complete result back against the checksums its record carries and list "
                        "the ones that fail (exit 1 when any does)")


def verify_video(store: Any, vid: str) -> list[dict[str, Any]]:
    """Every complete record of video ``vid`` checked against its data (``VideoGroup.verify``): one entry
    per record, ``{"path", "state": "ok" | "failed" | "unverifiable", "problems"}``; ``unverifiable``: a
    record written before records carried checksums."""
    import zarr

    v = store.video(vid)
    out: list[dict[str, Any]] = []
    stack = [name for name, _ in sorted(v.group.members(), key=lambda m: m[0])]
    while stack:
        path = stack.pop(0)
        node = v.node(path)
        if node is None:
            continue
        if node.attrs.get("complete") is True:  # a record: it speaks for everything under it
            problems = v.verify(path)
            state = "unverifiable" if problems is None else ("failed" if problems else "ok")
            out.append({"path": path, "state": state, "problems": problems or []})
        elif isinstance(node, zarr.Group):
            stack[:0] = [f"{path}/{name}" for name, _ in sorted(node.members(), key=lambda m: m[0])]
    return out


def _planned(record: dict[str, Any], frames: dict[str, int]) -> int | None:
    """How many windows the configuration of a window record plans over its decode's frames."""
    from depthsync_tasks.method.windows import plan_windows

    from depthsync_storage import layout

    try:
        window = json.loads(record.get("config_json") or "{}").get("window") or {}
        # incremental windows (tasks.incremental) name their decode without requiring it
        num = frames[layout.decode_key(record) or str(record.get("decode") or "").rsplit("/", 1)[-1]]
        return len(plan_windows(num, int(window["size"]), int(window["overlap"])))
    except (ValueError, KeyError, TypeError):
        return None


def video_status(store: Any, vid: str) -> dict[str, Any]:
    """One video's row (see the module's docstring)."""
    from depthsync_storage import layout

    v = store.video(vid)
    decodes = {}
    for key in v.children(layout.DECODED):
        if v.record(f"{layout.DECODED}/{key}/{layout.FRAMES}") is not None:
            decodes[key] = int(v.shape(f"{layout.DECODED}/{key}/{layout.FRAMES}")[0])
    sets = []
    for key in v.children(layout.WINDOWS):
        names = v.children(f"{layout.WINDOWS}/{key}")
        records = [r for r in (v.record(f"{layout.WINDOWS}/{key}/{n}") for n in names) if r is not None]
        first = records[0] if records else {}
        config = json.loads(first.get("config_json") or "{}") if first else {}
        sets.append({"key": key, "complete": len(records), "started": len(names),
                     # the window ending last was made from the largest decode (an input that grew)
                     "planned": _planned(max(records, key=lambda r: int(r.get("end", 0))), decodes) if first else None,
                     "preset": config.get("preset"),
                     "frames_done": max((int(r.get("end", 0)) for r in records), default=0),
                     "last_completed_at": max((str(r.get("completed_at") or "") for r in records), default="")})
    finished = {k: rec for k in v.children(layout.STITCHED) if (rec := v.record(f"{layout.STITCHED}/{k}")) is not None}
    stitched = list(finished)
    metrics = [k for k in v.children(layout.METRICS) if v.record(f"{layout.METRICS}/{k}") is not None]
    last_stitch = max((str(rec.get("completed_at") or "") for rec in finished.values()), default="")
    holder = None
    lock = store.video_lock(vid)
    if lock is not None and lock.is_locked():
        holder = lock.holder() or {}
    undone = [s for s in sets if s["planned"] is None or s["complete"] < s["planned"]]
    if holder is not None:
        state = "writing"
    elif stitched and not any(s["last_completed_at"] > last_stitch for s in undone):
        state = "finished"
    elif sets or decodes:
        state = "partial"
    else:
        state = "claimed"
    return {"video": vid, "source": v.attrs.get("source"), "state": state,
            "holder": None if holder is None else {k: holder.get(k) for k in ("pid", "host", "started", "renewed")},
            "decodes": decodes, "window_sets": sets, "stitched": stitched, "metrics": metrics}


def _windows_cell(row: dict[str, Any]) -> str:
    sets = sorted(row["window_sets"], key=lambda s: s["last_completed_at"])
    if not sets:
        return "-"
    s = sets[-1]  # the set written last
    cell = f"{s['complete']}/{s['planned'] if s['planned'] is not None else '?'}"
    return cell + (f" (+{len(sets) - 1} sets)" if len(sets) > 1 else "")


def _state_cell(row: dict[str, Any]) -> str:
    h = row["holder"]
    if row["state"] != "writing" or h is None:
        return row["state"]
    return f"writing: process {h.get('pid')} on {h.get('host')} since {h.get('started')}"


def command(args: argparse.Namespace) -> int:
    from depthsync_storage import DepthStore, StoreError

    try:
        store = DepthStore.open(args.store, mode="r")
        ids = [args.video] if args.video else store.video_ids()
        rows = [video_status(store, vid) for vid in ids]
        if getattr(args, "verify", False):
            for row in rows:
                row["verify"] = verify_video(store, row["video"])
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    failed = sum(r["state"] == "failed" for row in rows for r in row.get("verify", []))
    if args.json:
        print_json(rows)
        return 1 if failed else 0
    if not rows:
        print(f"no videos in {args.store}")
        return 0
    header = ["video", "state", "frames", "windows", "results", "source"]
    table = [header]
    for r in rows:
        frames = ",".join(str(n) for n in sorted(set(r["decodes"].values()))) or "-"
        table.append([r["video"], _state_cell(r), frames, _windows_cell(r), str(len(r["stitched"])), str(r["source"])])
    print_table(table)
    counts = {s: sum(r["state"] == s for r in rows) for s in ("finished", "writing", "partial", "claimed")}
    print(", ".join(f"{n} {s}" for s, n in counts.items() if n) + f" of {len(rows)} videos. frames: of the "
          "decodes; windows: complete/planned in the window set written last; results: finished stitched results.")
    if getattr(args, "verify", False):
        _print_verification(rows)
    return 1 if failed else 0


def _print_verification(rows: list[dict[str, Any]]) -> None:
    """One line per failed or unverifiable record, then the counts."""
    total = {"ok": 0, "failed": 0, "unverifiable": 0}
    for row in rows:
        for r in row["verify"]:
            total[r["state"]] += 1
            if r["state"] == "failed":
                more = f" (and {len(r['problems']) - 1} more)" if len(r["problems"]) > 1 else ""
                print(f"FAILED {row['video']}: {r['path']}: {r['problems'][0]}{more}")
            elif r["state"] == "unverifiable":
                print(f"{row['video']}: unverifiable (written before checksums): {r['path']}")
    print(f"verified: {total['ok']} records ok, {total['failed']} failed, {total['unverifiable']} unverifiable "
          "(written before checksums)" + ("; a run of the same settings recomputes the failed ones" if total["failed"]
                                           else ""))
