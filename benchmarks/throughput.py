"""Collection throughput (issue 11, part 6): orchestration overhead, Dask speed-up, S3 vs a folder.

    python -m benchmarks.throughput --out benchmarks/results/throughput.json [--clips 200] [--parts a b c]

(a) ``--clips`` short clips (8 frames, the default model at its default resolution) run locally,
    once with a ``video`` flow run per clip (the default) and once batched (``--batch``: clips per
    ``process-batch`` task run). Orchestration overhead = wall - sum of task compute, as a % of the
    wall; task compute is the time spent inside the tasks' functions (``task.fn``, timed here).
(b) 1 vs 2 Dask workers (a local cluster of worker processes) on 8 clips of 60 frames, side by side.
(c) the same 8 clips, store on moto's loopback S3 endpoint vs a local folder (local runner).
(d) resuming a finished collection (issue 41): ``depthsync collection`` over the ``--clips`` short
    clips of (a) with ``--batch``, once on an empty store and again on the finished one, each a
    fresh process; then the rerun's per-video cost in this process (``collection.run``: claiming
    the ids and reading every result from the store), and the server's flow runs before and after
    the reruns (a rerun of a finished collection starts none). Write (d) to a file of its own:
    ``--parts d --out benchmarks/results/collection_resume.json``.

A real ``prefect server`` on 127.0.0.1 is started for the run and stopped at the end. The load
average (1 minute) is recorded before and after each figure: the machine is shared.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

BIN = Path(sys.executable).parent
TASKS = ("decode_frames", "estimate_normals", "track_window", "denoise", "stitch", "evaluate")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def start_prefect(home: Path) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "DO_NOT_TRACK": "1", "PREFECT_UI_ENABLED": "false", "PREFECT_SERVER_UI_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    log = open(home / "server.log", "w")
    proc = subprocess.Popen([str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
                            env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/api"
    deadline = time.time() + 180
    while time.time() < deadline:
        try:
            with urllib.request.urlopen(url + "/health", timeout=2):
                return proc, url
        except Exception:
            time.sleep(0.5)
    proc.kill()
    raise RuntimeError("prefect server did not start")


class TaskClock:
    """Time spent inside the tasks' functions (``task.fn``), in this process."""

    def __init__(self):
        from depthsync_flows import tasks

        self.total = 0.0
        self._orig = {}
        for name in TASKS:
            t = getattr(tasks, name)
            self._orig[name] = t.fn
            t.fn = self._wrap(t.fn)

    def _wrap(self, fn):
        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.total += time.perf_counter() - t0
        timed.__wrapped__ = fn
        timed.__name__ = getattr(fn, "__name__", "task")
        return timed

    def take(self) -> float:
        v, self.total = self.total, 0.0
        return v


def make_clips(root: Path, n: int, frames: int, height: int, width: int) -> list[str]:
    from depthsync_tasks.inputs.synthetic import render_scene

    root.mkdir(parents=True, exist_ok=True)
    first = root / "clip000"
    if not first.exists():
        render_scene(seed=1, num_frames=frames, height=height, width=width).write_folder(first)
    out = []
    for i in range(n):
        p = root / f"clip{i:03d}"
        if not p.exists():
            shutil.copytree(first, p)  # same content, distinct inputs (each its own video group)
        out.append(str(p))
    return out


def settings_for(store: str, preset: str) -> dict:
    from depthsync_flows.components import ComponentSpec  # noqa: F401  (plugin registry)
    from depthsync_flows.settings import RunSettings
    from depthsync_plugins.builtin import DEFAULT_MODEL

    from depthsync_tasks.method.presets import get_preset

    return RunSettings(store=store, config=get_preset(preset).to_dict(),
                       model={"kind": "model", "name": DEFAULT_MODEL, "options": {}}).to_dict()


def part_a(work: Path, clips: int, batch: int, preset: str) -> dict:
    from depthsync_flows import collection

    sources = make_clips(work / "short", clips, 8, 96, 128)
    clock = TaskClock()
    # warm-up (model weights, C kernels, imports) on one clip of its own, not counted
    collection.run(sources[:1], settings_for(str(work / "a-warmup.zarr"), preset), runner="local")
    clock.take()
    out = {"clips": clips, "frames": 8, "preset": preset}
    for mode, b in (("flow run per clip", 0), (f"batch of {batch} clips per task run", batch)):
        store = str(work / f"a-{b}.zarr")
        shutil.rmtree(store, ignore_errors=True)
        load0 = _load()
        t0 = time.perf_counter()
        rows = collection.run(sources, settings_for(store, preset), runner="local", batch=b)
        wall = time.perf_counter() - t0
        compute = clock.take()
        ok = sum(r["status"] == "completed" for r in rows)
        out[mode] = {"wall_s": round(wall, 1), "task_compute_s": round(compute, 1),
                     "overhead_pct": round(100 * (wall - compute) / wall, 1), "completed": ok,
                     "load_before": load0, "load_after": _load()}
        print(mode, out[mode], flush=True)
    return out


def part_b(work: Path, preset: str) -> dict:
    from depthsync_flows import collection

    sources = make_clips(work / "long", 8, 60, 96, 128)
    out = {"clips": 8, "frames": 60, "preset": preset, "cores": os.cpu_count()}
    for n in (1, 2):
        store = str(work / f"b-{n}.zarr")
        shutil.rmtree(store, ignore_errors=True)
        os.environ["DEPTHSYNC_DASK_WORKERS"] = str(n)
        load0 = _load()
        t0 = time.perf_counter()
        rows = collection.run(sources, settings_for(store, preset), runner="dask")
        wall = time.perf_counter() - t0
        out[f"{n} worker(s)"] = {"wall_s": round(wall, 1), "completed": sum(r["status"] == "completed" for r in rows),
                                 "load_before": load0, "load_after": _load(),
                                 "model_loads": sum((r.get("worker") or {}).get("model_loads", 0) for r in rows)}
        print(n, out[f"{n} worker(s)"], flush=True)
    out["speedup"] = round(out["1 worker(s)"]["wall_s"] / out["2 worker(s)"]["wall_s"], 2)
    return out


def part_c(work: Path, preset: str) -> dict:
    import s3fs
    from depthsync_flows import collection

    sources = make_clips(work / "long", 8, 60, 96, 128)
    port = _free_port()
    # moto's standalone server as a process of its own (in a thread here it would share this
    # process's GIL with the compute and inflate the S3 figure)
    server = subprocess.Popen([str(BIN / "moto_server"), "-H", "127.0.0.1", "-p", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    deadline = time.time() + 60
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                break
        except OSError:
            if time.time() > deadline or server.poll() is not None:
                server.kill()
                raise RuntimeError("moto_server did not start")
            time.sleep(0.3)
    os.environ.update({"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench",
                       "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}"})
    out = {"clips": 8, "frames": 60, "preset": preset, "runner": "local", "s3": "moto_server process on 127.0.0.1"}
    try:
        s3fs.S3FileSystem(skip_instance_cache=True).mkdir("bench")
        for name, store in (("local folder", str(work / "c.zarr")), ("loopback S3 (moto)", "s3://bench/c.zarr")):
            shutil.rmtree(work / "c.zarr", ignore_errors=True)
            load0 = _load()
            t0 = time.perf_counter()
            rows = collection.run(sources, settings_for(store, preset), runner="local")
            wall = time.perf_counter() - t0
            out[name] = {"wall_s": round(wall, 1), "completed": sum(r["status"] == "completed" for r in rows),
                         "load_before": load0, "load_after": _load()}
            print(name, out[name], flush=True)
    finally:
        server.terminate()
        server.wait(timeout=30)
    out["s3_over_local"] = round(out["loopback S3 (moto)"]["wall_s"] / out["local folder"]["wall_s"], 2)
    return out


def _flow_run_count(url: str) -> int:
    req = urllib.request.Request(f"{url}/flow_runs/count", data=b"{}", headers={"Content-Type": "application/json"},
                                 method="POST")
    with urllib.request.urlopen(req, timeout=30) as r:
        return int(json.loads(r.read()))


def part_d(work: Path, clips: int, batch: int, preset: str, url: str) -> dict:
    from depthsync_flows import collection

    folder = work / "resume"
    make_clips(folder, clips, 8, 96, 128)
    store = str(work / "d.zarr")
    shutil.rmtree(store, ignore_errors=True)
    cmd = [str(BIN / "depthsync"), "collection", str(folder), "--store", store, "--preset", preset,
           "--batch", str(batch), "--json"]
    out: dict = {"clips": clips, "frames": 8, "preset": preset, "batch": batch,
                 "command": " ".join(["depthsync"] + cmd[1:]).replace(str(work), "WORK")}
    # the settings the command line builds, for the measurements in this process
    from depthsync_flows.cli import build_parser
    from depthsync_flows.cli.common import build_settings

    settings = build_settings(build_parser().parse_args(cmd[1:]), "depthsync.zarr").to_dict()

    def cli(name: str, argv: list[str] = cmd) -> list[dict]:
        load0, runs0 = _load(), _flow_run_count(url)
        t0 = time.perf_counter()
        r = subprocess.run(argv, capture_output=True, text=True, stdin=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            raise RuntimeError(f"{name}: exit {r.returncode}\n{r.stderr[-3000:]}")
        rows = json.loads(r.stdout)
        answered = [row for row in rows if row.get("answered_from_store")]
        out[name] = {"wall_s": round(wall, 1), "completed": sum(row["status"] == "completed" for row in rows),
                     "answered_from_store": len(answered), "computed_tasks": sum(len(row["computed"]) for row in rows),
                     "flow_runs_started": _flow_run_count(url) - runs0, "load_before": load0, "load_after": _load()}
        if answered:
            out[name]["answered_row_s_mean"] = round(sum(row["seconds"] for row in answered) / len(answered), 4)
        print(name, out[name], flush=True)
        (work / "d-so-far.json").write_text(json.dumps(out, indent=2) + "\n")  # kept should a later step fail
        return rows

    first = cli("first run (empty store)")
    again = cli("rerun (finished store)")
    cli("rerun without --batch", [a for a in cmd if a not in ("--batch", str(batch))])
    # the rerun's rows against the first run's, leaving out what says how each was obtained
    how = ("seconds", "worker", "attempts", "answered_from_store", "computed", "cached", "timings", "internals",
           "windows_reused")
    out["rerun_rows_equal_first_run"] = sum({k: v for k, v in a.items() if k not in how}
                                            == {k: v for k, v in b.items() if k not in how}
                                            for a, b in zip(first, again))
    # the per-video cost of a finished video in this process (no process start-up)
    runs0 = _flow_run_count(url)
    t0 = time.perf_counter()
    rows = collection.run(collection.expand_inputs([str(folder)]), settings, runner="local", batch=batch)
    wall = time.perf_counter() - t0
    out["rerun in-process (collection.run)"] = {
        "wall_s": round(wall, 2), "per_video_s": round(wall / len(rows), 4),
        "answered_from_store": sum(bool(r.get("answered_from_store")) for r in rows),
        "flow_runs_started": _flow_run_count(url) - runs0}
    print("rerun in-process", out["rerun in-process (collection.run)"], flush=True)
    out["rerun_process_start_s"] = round(out["rerun (finished store)"]["wall_s"] - wall, 1)  # the rest of its wall
    # of which the interpreter and the imports the command needs before it reads the store (zarr, the plugins;
    # Prefect and torch only where it computes): the median of three fresh processes
    imports = []
    for _ in range(3):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import depthsync_flows.cli, depthsync_flows.collection, "
                        "depthsync_flows.video"], check=True, stdin=subprocess.DEVNULL)
        imports.append(time.perf_counter() - t0)
    out["process_imports_s"] = round(sorted(imports)[1], 2)
    # where a finished video's cost goes: claiming its id, then reading its results, once as the
    # tasks do (every hit's chunks read back against their checksums) and once with the checksum
    # pass left out (a diagnostic of what that pass costs, not a mode of the tool)
    from depthsync_storage import VideoGroup

    sources = collection.expand_inputs([str(folder)])
    t0 = time.perf_counter()
    ids = collection.claim_ids(sources, settings)
    t_claim = time.perf_counter() - t0
    t0 = time.perf_counter()
    collection.answer_finished(sources, ids, settings)
    t_read = time.perf_counter() - t0
    verify = VideoGroup.verify
    VideoGroup.verify = lambda self, path: []
    try:
        t0 = time.perf_counter()
        n = len(collection.answer_finished(sources, ids, settings))
        t_unverified = time.perf_counter() - t0
    finally:
        VideoGroup.verify = verify
    out["per finished video"] = {"claim_s": round(t_claim / len(sources), 4),
                                 "read_s": round(t_read / len(sources), 4),
                                 "read_without_checksum_pass_s": round(t_unverified / max(n, 1), 4),
                                 "load": _load()}
    print("per finished video", out["per finished video"], flush=True)
    first_s, again_s = out["first run (empty store)"]["wall_s"], out["rerun (finished store)"]["wall_s"]
    out["rerun_over_first_pct"] = round(100 * again_s / first_s, 2)
    out["targets"] = {"rerun <= 5 % of the first run": out["rerun_over_first_pct"] <= 5.0,
                      "rerun < 30 s": again_s < 30.0}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="benchmarks/results/throughput.json")
    ap.add_argument("--clips", type=int, default=200)
    ap.add_argument("--batch", type=int, default=25)
    ap.add_argument("--preset", default="baseline")
    ap.add_argument("--parts", nargs="+", default=["a", "b", "c"], choices=["a", "b", "c", "d"],
                    help="(d) is not in the default: write it to a file of its own (see above)")
    ap.add_argument("--work", default=None, help="scratch folder (default: a temporary one, removed)")
    args = ap.parse_args()
    os.environ.setdefault("DEPTHSYNC_THREADS", "1")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="depthsync-throughput-"))
    home = work / "prefect-home"
    home.mkdir(parents=True, exist_ok=True)
    os.environ["PREFECT_HOME"] = str(home)
    server, url = start_prefect(home)
    os.environ["PREFECT_API_URL"] = url
    import torch

    torch.set_num_threads(int(os.environ["DEPTHSYNC_THREADS"]))
    report = {"machine": {"cores": os.cpu_count(), "load_at_start": _load()}, "command": " ".join(sys.argv)}
    try:
        if "a" in args.parts:
            report["a_overhead"] = part_a(work, args.clips, args.batch, args.preset)
        if "b" in args.parts:
            report["b_dask_speedup"] = part_b(work, args.preset)
        if "c" in args.parts:
            report["c_s3_vs_local"] = part_c(work, args.preset)
        if "d" in args.parts:
            report["d_collection_resume"] = part_d(work, args.clips, args.batch, args.preset, url)
    finally:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        for w in (APILogWorker, EventsWorker):  # send queued logs while the server is up
            try:
                w.drain_all(timeout=15)
            except Exception:
                pass
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2), flush=True)
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
