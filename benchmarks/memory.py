"""Peak memory in video length (issue 11, part 1): a ``baseline`` run of ``depthsync run`` on
synthetic walkthroughs of growing length, and on a long video file at 480x640.

    python -m benchmarks.memory --out benchmarks/results/memory.json [--lengths 300 1500 3000] [--native 1000]

One walkthrough of the longest length is rendered once (``render_walkthrough``, seed 930001, at the
default model's 96x128, 2 + frames // 1000 rooms) into ``--cache`` (generic folder format, with
depth and poses, so the run also evaluates); each length runs on its first N frames
(``--max-frames N``: only those are read). ``--native N`` also writes an N-frame ``.mp4`` at 480x640
(the first N frames, upscaled) that the run decodes and downsizes itself. Every run is one
``depthsync run INPUT --max-frames N --preset baseline --store <fresh store> --quiet --json`` process;
its peak resident set size is the kernel's ``ru_maxrss`` of that process (``os.wait4``), which
includes torch, Prefect's client and the model (the ephemeral Prefect server is a separate
process and not counted). Time per frame = wall / frames (process start, Prefect's start and the
model load included), the run's own seconds / frames (from the run's first task to its last), and
the run process's CPU seconds (user + system, ``ru_utime + ru_stime``) / frames, which the other
jobs on a shared machine disturb least. The load average (1 minute) is recorded
beside each figure: the machine is shared.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent
SEED = 930001


def _rooms(n: int) -> int:
    return 2 + n // 1000


def walkthrough(cache: Path, n: int) -> Path:
    """The n-frame walkthrough folder (rendered once into ``cache``)."""
    from depthsync_tasks.inputs.synthetic.walkthrough import render_walkthrough

    folder = cache / f"walk_{SEED}_{n}"
    if (folder / "meta.json").is_file() and len(list((folder / "rgb").iterdir())) == n:
        return folder
    if folder.exists():
        shutil.rmtree(folder)
    t0 = time.perf_counter()
    tmp = cache / f".{folder.name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    render_walkthrough(SEED, n, 96, 128, rooms=_rooms(n)).write_folder(tmp)
    tmp.rename(folder)
    print(f"rendered {n} frames in {time.perf_counter() - t0:.0f}s -> {folder}", file=sys.stderr)
    return folder


def native_video(cache: Path, source: Path, n: int) -> Path:
    """An n-frame 480x640 H.264 video made from ``source``'s frames (upscaled), written once."""
    import av
    import cv2

    path = cache / f"walk_{SEED}_{n}_480x640.mp4"
    if path.is_file():
        return path
    frames = sorted((source / "rgb").iterdir())[:n]
    tmp = path.with_suffix(".tmp.mp4")
    with av.open(str(tmp), "w") as c:
        st = c.add_stream("libx264", rate=15)
        st.width, st.height, st.pix_fmt = 640, 480, "yuv420p"
        for f in frames:
            img = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB)
            img = cv2.resize(img, (640, 480), interpolation=cv2.INTER_CUBIC)
            for pk in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pk)
        for pk in st.encode():
            c.mux(pk)
    tmp.rename(path)
    return path


def measure(source: Path, frames: int, work: Path) -> dict:
    store = work / f"store_{source.stem}_{frames}.zarr"
    if store.exists():
        shutil.rmtree(store)
    cmd = [str(BIN / "depthsync"), "run", str(source), "--max-frames", str(frames), "--preset", "baseline",
           "--store", str(store), "--quiet", "--json"]
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1",
           "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120"}
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    out, err = work / "stdout.txt", work / "stderr.txt"
    with open(out, "w") as fo, open(err, "w") as fe:
        proc = subprocess.Popen(cmd, env=env, stdout=fo, stderr=fe, stdin=subprocess.DEVNULL)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if status != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({status}): {err.read_text()[-2000:]}")
    result = json.loads(out.read_text())
    result = result[0] if isinstance(result, list) else result
    shutil.rmtree(store, ignore_errors=True)
    return {
        "input": str(source), "frames": frames, "processed_frames": result.get("frames"),
        "resolution": result.get("resolution"), "windows": result.get("windows"),
        "peak_rss_mb": round(usage.ru_maxrss / 1024.0, 1), "wall_s": round(wall, 1),
        "cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
        "cpu_s_per_frame": round((usage.ru_utime + usage.ru_stime) / frames, 4),
        "s_per_frame": round(wall / frames, 4), "run_seconds": result.get("seconds"),
        "run_s_per_frame": round(float(result.get("seconds") or 0.0) / frames, 4),
        "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2),
        "abs_rel": (result.get("metrics") or {}).get("depth.abs_rel"),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lengths", type=int, nargs="+", default=[300, 1500, 3000])
    ap.add_argument("--native", type=int, default=1000, help="frames of the 480x640 video (0: none)")
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "depthsync-memory-bench"))
    ap.add_argument("--out", default="benchmarks/results/memory.json")
    args = ap.parse_args(argv)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    rows = []
    src = walkthrough(cache, max(max(args.lengths), args.native))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for n in sorted(args.lengths):
            rows.append({"kind": "walkthrough 96x128 (generic folder)", **measure(src, n, work)})
            print(json.dumps(rows[-1]), file=sys.stderr)
        if args.native:
            video = native_video(cache, src, args.native)
            rows.append({"kind": "H.264 video 480x640", **measure(video, args.native, work)})
            print(json.dumps(rows[-1]), file=sys.stderr)
    lo, hi = rows[0], rows[len(args.lengths) - 1]
    summary = {
        "rss_ratio_longest_vs_shortest": round(hi["peak_rss_mb"] / lo["peak_rss_mb"], 3),
        "s_per_frame_ratio_longest_vs_shortest": round(hi["s_per_frame"] / lo["s_per_frame"], 3),
        "run_s_per_frame_ratio_longest_vs_shortest": round(hi["run_s_per_frame"] / lo["run_s_per_frame"], 3),
        "cpu_s_per_frame_ratio_longest_vs_shortest": round(hi["cpu_s_per_frame"] / lo["cpu_s_per_frame"], 3),
        "target": "peak RSS at the longest <= 1.1x the shortest; time per frame within 10 %",
    }
    doc = {"command": "python -m benchmarks.memory " + " ".join(argv if argv is not None else sys.argv[1:]),
           "seed": SEED, "rows": rows, "summary": summary}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
