"""Latency of ``depthsync run --follow``: a simulated capture writes a synthetic scene's frames into a
folder at a set rate while ``flows.follow.follow`` processes it, for each preset and rate.

    python -m benchmarks.follow [--presets baseline,lite,fast] [--fps 5,10,30] [--frames 150]
                                [--window 30 --overlap 10] [--model depthsync-small] [--out FILE.json]
    python -m benchmarks.follow --decode 130 --frames 150 [--repeat 3]  # where a grown folder's decode spends its time
    python -m benchmarks.follow --finish 150,1500 [--repeat 3]          # seconds to finish a node of N chunk files

Per run: the delay of every window (when its record was complete minus when its last frame was
written), the lag at the end (the final result minus the last frame written; the capture then writes a
marker file, ``--follow-marker``, so no idle wait is counted), and the real-time
factor (seconds of processing, the runs' own time, over seconds of capture; below 1 the preset keeps
up with the rate: the delay does not grow), and the seconds of each run's decode (``decode_s``).
Results are appended to ``--out`` as each (preset, rate) finishes, and a rerun skips those already there
(resumable). Run it under ``nice -n 10`` with ``OMP_NUM_THREADS=1`` on a shared machine, and say which
machine gave the figures.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path


class Capture(threading.Thread):
    """Writes ``full``'s colour (and depth) frames into ``folder`` at ``fps`` (each file renamed into place)."""

    def __init__(self, full: Path, folder: Path, fps: float):
        super().__init__(daemon=True)
        self.full, self.folder, self.interval = full, folder, 1.0 / fps
        self.written: list[float] = []  # wall-clock time each frame became readable
        for sub in ("rgb", "depth"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        for name in ("intrinsics.txt", "meta.json"):
            shutil.copy2(full / name, folder / name)

    def run(self) -> None:
        t0 = time.time()
        for i, f in enumerate(sorted((self.full / "rgb").iterdir())):
            wait = t0 + i * self.interval - time.time()
            if wait > 0:
                time.sleep(wait)
            for sub in ("rgb", "depth"):
                tmp = self.folder / sub / f".{f.name}.part"
                shutil.copyfile(self.full / sub / f.name, tmp)
                os.replace(tmp, self.folder / sub / f.name)
            self.written.append(time.time())
        (self.folder / "DONE").write_text("")  # the capture's end: following ends at once (no idle wait)


def _stamp(iso: str) -> float:
    return dt.datetime.fromisoformat(iso).timestamp()


def one(full: Path, work: Path, preset: str, fps: float, model: str, window: int, overlap: int,
        idle: float) -> dict:
    from depthsync_flows import follow as F
    from depthsync_flows.settings import RunSettings
    from depthsync_storage import DepthStore, layout
    from depthsync_tasks.method.presets import get_preset

    folder, store = work / f"{preset}-{fps:g}" / "capture", work / f"{preset}-{fps:g}" / "store.zarr"
    shutil.rmtree(folder.parent, ignore_errors=True)
    cfg = get_preset(preset).override({"window.size": window, "window.overlap": overlap})
    s = RunSettings(store=str(store), config=cfg.to_dict(), model={"kind": "model", "name": model, "options": {}})
    cap = Capture(full, folder, fps)
    cap.start()
    with timed_decodes() as decode_s:
        got = F.follow(str(folder), s.to_dict(), idle=idle, marker="DONE")
    cap.join()
    r = got.result
    v = DepthStore.open(str(store), mode="r").video(r["video"])
    wset = r["internals"]["windows_set"]
    delays, compute = [], []
    for i, (a, b) in enumerate(r["internals"]["windows"]):
        rec = v.record(f"{layout.WINDOWS}/{wset}/{layout.window_name(i)}")
        delays.append(round(_stamp(rec["completed_at"]) - cap.written[b - 1], 2))
        compute.append(float(rec["timing"]["total"]))
    per_window = sum(compute) / len(compute)
    done = _stamp(v.record(r["stitched"])["completed_at"])
    capture_s = cap.written[-1] - cap.written[0]
    busy = sum(st.seconds for st in got.steps)
    return {"preset": preset, "fps": fps, "frames": r["frames"], "windows": r["windows"], "model": model,
            "window": window, "overlap": overlap, "runs": len(got.steps),
            "window_delays_s": delays, "mean_delay_s": round(sum(delays) / len(delays), 2),
            "max_delay_s": max(delays), "end_lag_s": round(done - cap.written[-1], 2),
            "run_frames": [st.frames for st in got.steps], "decode_s": [round(x, 2) for x in decode_s],
            "busy_s": round(busy, 2), "capture_s": round(capture_s, 2),
            "window_compute_s": round(per_window, 2),
            # the capture rate the windows alone could follow: a window's new frames per its denoising time
            "sustainable_fps": round((window - overlap) / per_window, 2),
            "real_time_factor": round(busy / capture_s, 2) if capture_s > 0 else None,
            "keeps_up": bool(capture_s > 0 and busy <= capture_s)}


class timed_decodes:
    """``with timed_decodes() as seconds:``: the seconds of every decode task the runs inside call (the follow
    loop's runs call the tasks' plain functions: ``tasks.decode_frames.fn``)."""

    def __enter__(self) -> list[float]:
        from depthsync_flows import tasks

        self.task, self.seconds = tasks.decode_frames, []
        outer = self

        class Timed:
            def fn(self, *a, **k):
                t = time.perf_counter()
                try:
                    return outer.task.fn(*a, **k)
                finally:
                    outer.seconds.append(time.perf_counter() - t)

        tasks.decode_frames = Timed()
        return self.seconds

    def __exit__(self, *exc) -> None:
        from depthsync_flows import tasks

        tasks.decode_frames = self.task


#: how the store brings a node's data to the disk before its record, in :func:`decode_cost` and :func:`finish_cost`:
#: one syncfs(2) (the default where libc has it), an fsync of every file and folder (the fallback), or none
#: (a lower bound, not durable)
FLUSHES = ("syncfs", "per_file", "none")


class flushes:
    """``with flushes(how) as acc:``: the store's flushes done as ``how`` (:data:`FLUSHES`), each call's count
    and seconds added up in ``acc`` (``{"syncfs"|"files"|"folders": [count, seconds]}``)."""

    def __init__(self, how: str):
        import collections

        self.how, self.acc = how, collections.defaultdict(lambda: [0, 0.0])

    def __enter__(self):
        import depthsync_storage.flush as SV

        self.SV, self.saved = SV, (SV.fsync, SV.SYNCFS)
        real_fsync, real_syncfs = self.saved
        if self.how == "syncfs" and real_syncfs is None:
            raise SystemExit("benchmarks.follow: this system's libc has no syncfs(2); expected Linux")
        acc = self.acc

        def fsync(path: str) -> None:
            t = time.perf_counter()
            real_fsync(path)
            k = acc["folders" if os.path.isdir(path) else "files"]
            k[0] += 1
            k[1] += time.perf_counter() - t

        def syncfs(fd: int) -> int:
            t = time.perf_counter()
            rc = real_syncfs(fd)
            acc["syncfs"][0] += 1
            acc["syncfs"][1] += time.perf_counter() - t
            return rc

        SV.fsync = (lambda path: None) if self.how == "none" else fsync
        SV.SYNCFS = syncfs if self.how == "syncfs" else (lambda fd: 0) if self.how == "none" else None
        return self.acc

    def __exit__(self, *exc) -> None:
        self.SV.fsync, self.SV.SYNCFS = self.saved


def _flush_figures(acc) -> dict:
    return {**{f"fsync_{k}" if k != "syncfs" else "syncfs": n for k, (n, _) in acc.items()},
            **{f"fsync_{k}_s" if k != "syncfs" else "syncfs_s": round(x, 3) for k, (_, x) in acc.items()}}


def decode_cost(full: Path, work: Path, first: int, repeat: int = 1) -> dict:
    """Where the decode of a grown folder spends its time: the decode of the first ``first`` frames, then of all
    of ``full``'s into the same store (a new decode: its key is the folder's fingerprint and frame cap), with the
    seconds spent reading the frames (again, outside the decode), in the store's parts (:class:`timed_parts`;
    ``records_s`` holds the flushes and ``checksums_s``) and flushing the store's data; each of :data:`FLUSHES` into a
    store of its own, the three taken in turn ``repeat`` times (so that the machine's load falls on each)."""
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.tasks.decode import decode_frames
    from depthsync_storage import DepthStore
    from depthsync_tasks.inputs import open_input

    hw = [int(x) for x in open_input(str(full), max_frames=1).frames.shape[1:3]]  # the folder's own size
    rows = []
    for rep in range(repeat):
        for how in FLUSHES:
            store = work / f"decode-{how}.zarr"
            shutil.rmtree(store, ignore_errors=True)
            s = RunSettings(store=str(store), resolution=hw).to_dict()
            vid = DepthStore.open(str(store)).claim_video("full", str(full), kind="generic")
            rows += _decodes(decode_frames, s, full, vid, first, open_input, how, rep)
    return {"mode": "decode", "load_average": _load(), "runs": rows}


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


class timed_parts:
    """``with timed_parts() as acc:``: seconds spent in the store's parts of a decode: writing chunks
    (``WritableArray.__setitem__``), checksums (``VideoGroup._checksums``, the pass over what was written) and
    records (``VideoGroup._finish``: the writer checks, the flush, the record)."""

    PARTS = (("write_chunks_s", "WritableArray", "__setitem__"), ("checksums_s", "VideoGroup", "_checksums"),
             ("records_s", "VideoGroup", "_finish"))

    def __enter__(self) -> dict:
        import depthsync_storage.video as SV

        self.SV, self.saved, self.acc = SV, [], {name: 0.0 for name, _, _ in self.PARTS}
        for name, cls, meth in self.PARTS:
            real = getattr(getattr(SV, cls), meth)
            self.saved.append((cls, meth, real))
            setattr(getattr(SV, cls), meth, self._timed(name, real))
        return self.acc

    def _timed(self, name: str, real):
        acc = self.acc

        def timed(*a, **k):
            t = time.perf_counter()
            try:
                return real(*a, **k)
            finally:
                acc[name] += time.perf_counter() - t

        return timed

    def __exit__(self, *exc) -> None:
        for cls, meth, real in self.saved:
            setattr(getattr(self.SV, cls), meth, real)


def _decodes(decode_frames, s: dict, full: Path, vid: str, first: int, open_input, how: str, rep: int) -> list[dict]:
    """The two decodes of :func:`decode_cost` into one store."""
    rows = []
    for cap in (first, None):
        with flushes(how) as acc, timed_parts() as parts:
            t0 = time.perf_counter()
            ref = decode_frames.fn({**s, "max_frames": cap}, str(full), vid)
            total = time.perf_counter() - t0
        t1 = time.perf_counter()
        vi = open_input(str(full), resolution=(ref["height"], ref["width"]), max_frames=cap, lazy=True)
        for _ in vi.frames.chunks(32):
            pass
        if vi.gt_depth is not None:
            for _ in vi.gt_depth.chunks(32):
                pass
        read = time.perf_counter() - t1
        rows.append({"repeat": rep, "flush": how, "frames": ref["frames"], "decode_s": round(total, 3),
                     "read_s": round(read, 3), **{k: round(x, 3) for k, x in parts.items()},
                     **_flush_figures(acc)})
    return rows


def finish_cost(work: Path, sizes: list[int], repeat: int = 1) -> dict:
    """Seconds to finish (``VideoGroup.finish``: checksums, flush, record) a node of ``n`` chunk files, for each
    ``n`` of ``sizes`` and each of :data:`FLUSHES`: an array of ``n`` frames of 64x64 float32 (one chunk file a
    frame, as the decode's), written frame by frame first; the flushes taken in turn ``repeat`` times."""
    import numpy as np

    from depthsync_storage import DepthStore

    rows = []
    for rep in range(repeat):
        for n in sizes:
            for how in FLUSHES:
                store = work / f"finish-{how}.zarr"
                shutil.rmtree(store, ignore_errors=True)
                st = DepthStore.open(str(store))
                st.claim_video("clip", "/nowhere/clip", kind="generic")
                v = st.video("clip")
                data = np.random.default_rng(n).random((n, 64, 64), dtype=np.float32) + 1
                arr = v.create_array("stitched/k", data.shape, np.float32, cache_key="k")
                for a in range(0, n, 32):
                    arr[a:a + 32] = data[a:a + 32]
                with flushes(how) as acc:
                    t0 = time.perf_counter()
                    v.finish("stitched/k", "k")
                    took = time.perf_counter() - t0
                rows.append({"repeat": rep, "chunk_files": n, "flush": how, "finish_s": round(took, 3),
                             **_flush_figures(acc)})
    return {"mode": "finish", "load_average": _load(), "runs": rows}


def grow(full: Path, work: Path, preset: str, model: str, window: int, overlap: int, first: int) -> dict:
    """A rerun after the input grew from ``first`` frames to all of ``full``'s, against a one-shot run of all."""
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.video import run_video
    from depthsync_tasks.method.presets import get_preset

    base = work / f"grow-{preset}"
    shutil.rmtree(base, ignore_errors=True)
    cfg = get_preset(preset).override({"window.size": window, "window.overlap": overlap})

    def settings(store: Path) -> dict:
        return RunSettings(store=str(store), config=cfg.to_dict(),
                           model={"kind": "model", "name": model, "options": {}}).to_dict()

    cap = Capture(full, base / "capture", 1e6)
    cap.run()
    t0 = time.perf_counter()
    a = run_video(str(base / "capture"), {**settings(base / "grow.zarr"), "max_frames": first}, plain=True)
    t1 = time.perf_counter()
    b = run_video(str(base / "capture"), settings(base / "grow.zarr"), plain=True)
    t2 = time.perf_counter()
    c = run_video(str(base / "capture"), settings(base / "one.zarr"), plain=True)
    t3 = time.perf_counter()
    return {"mode": "grow", "preset": preset, "model": model, "window": window, "overlap": overlap,
            "frames_before": a["frames"], "frames": b["frames"], "first_run_s": round(t1 - t0, 2),
            "rerun_s": round(t2 - t1, 2), "one_shot_s": round(t3 - t2, 2), "windows": b["windows"],
            "rerun_windows_reused": b["windows_reused"], "same_stitch": b["stitched"] == c["stitched"]}


def fill_compute(row: dict, work: Path) -> None:
    """``window_compute_s`` and ``sustainable_fps`` of a row written before they were measured, from its store
    in ``work`` when it is there."""
    from depthsync_storage import DepthStore, layout

    store = work / f"{row['preset']}-{row['fps']:g}" / "store.zarr"
    if "window_compute_s" in row or not store.exists():
        return
    st = DepthStore.open(str(store), mode="r")
    totals = []
    for vid in st.video_ids():
        v = st.video(vid)
        for wset in v.children(layout.WINDOWS):
            for name in v.children(f"{layout.WINDOWS}/{wset}"):
                rec = v.record(f"{layout.WINDOWS}/{wset}/{name}")
                if rec is not None:
                    totals.append(float(rec["timing"]["total"]))
    if totals:
        row["window_compute_s"] = round(sum(totals) / len(totals), 2)
        row["sustainable_fps"] = round((row["window"] - row["overlap"]) / row["window_compute_s"], 2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="baseline,lite,fast")
    ap.add_argument("--fps", default="5,10,30")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--window", type=int, default=30)
    ap.add_argument("--overlap", type=int, default=10)
    ap.add_argument("--model", default="depthsync-small")
    ap.add_argument("--idle", type=float, default=60.0, help="--follow-idle of each run (seconds; the capture ends "
                    "with a marker file, which ends following at once)")
    ap.add_argument("--out", default="benchmarks/results/follow.json")
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    ap.add_argument("--grow", type=int, default=None, metavar="N",
                    help="instead: each preset run on the first N frames, then rerun on all (--frames), against a "
                         "one-shot run of all")
    ap.add_argument("--decode", type=int, default=None, metavar="N",
                    help="instead: the decode of the first N frames, then of all (--frames), and where its time goes")
    ap.add_argument("--finish", default=None, metavar="N,N",
                    help="instead: seconds to finish a node of N chunk files, for each way of flushing it")
    ap.add_argument("--repeat", type=int, default=1, help="--decode and --finish: rounds, each way of flushing in turn")
    a = ap.parse_args()
    from depthsync_tasks.inputs.synthetic import render_scene

    work = Path(a.work or tempfile.mkdtemp(prefix="depthsync-follow-"))
    work.mkdir(parents=True, exist_ok=True)
    if a.finish is not None:
        try:
            sizes = [int(x) for x in a.finish.split(",")]
        except ValueError:
            print(f"benchmarks.follow: --finish {a.finish!r}: expected chunk-file counts such as 150,1500",
                  file=sys.stderr)
            return 2
        print(json.dumps(finish_cost(work, sizes, a.repeat)), flush=True)
        return 0
    full = work / "full"
    if not (full / "meta.json").exists():
        render_scene(seed=7, num_frames=a.frames, height=96, width=128).write_folder(full)
        (full / "poses.txt").unlink()
    out = Path(a.out)
    rows = json.loads(out.read_text()) if out.exists() else []
    if a.decode is not None:
        print(json.dumps(decode_cost(full, work, a.decode, a.repeat)), flush=True)
        return 0
    if a.grow is not None:
        for preset in a.presets.split(","):
            row = grow(full, work, preset, a.model, a.window, a.overlap, a.grow)
            print(json.dumps(row), flush=True)
        return 0
    for preset in a.presets.split(","):
        for fps in (float(x) for x in a.fps.split(",")):
            if any(r["preset"] == preset and r["fps"] == fps and r["frames"] == a.frames and r["model"] == a.model
                   and r["window"] == a.window for r in rows):
                continue
            row = one(full, work, preset, fps, a.model, a.window, a.overlap, a.idle)
            rows.append(row)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(rows, indent=1))
            print(json.dumps(row), flush=True)
    for r in rows:
        fill_compute(r, work)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    print(f"command: python -m benchmarks.follow --presets {a.presets} --fps {a.fps} --frames {a.frames} "
          f"--window {a.window} --overlap {a.overlap} --model {a.model}")
    print("| preset | capture fps | windows | runs | window denoising (s) | sustainable fps | mean delay (s) | "
          "max delay (s) | lag at end (s) | real-time factor | keeps up |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['preset']} | {r['fps']:g} | {r['windows']} | {r['runs']} | {r.get('window_compute_s', '')} | "
              f"{r.get('sustainable_fps', '')} | {r['mean_delay_s']} | {r['max_delay_s']} | {r['end_lag_s']} | "
              f"{r['real_time_factor']} | {'yes' if r['keeps_up'] else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
