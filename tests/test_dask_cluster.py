"""Collections on a real Dask cluster: a scheduler and workers started with Dask's own command line
as separate processes on 127.0.0.1 (session fixture ``dask_cluster``), reporting to the session's
Prefect server; the model loaded once per worker process; a worker killed mid-video."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time

import pytest
from conftest import BIN, decoded, run_cli
from depthsync_storage import DepthStore, layout

#: 16 frames at 64x64, windows of 8 with overlap 2: 3 windows per video
QUICK = ["--window", "8", "--overlap", "2", "--resolution", "64x64", "--max-frames", "16", "--preset", "lite",
         "--set", "scale.lr_mode=contraction", "--json"]
#: 24 frames at 64x64, windows of 6 with overlap 2: 6 windows per video (long enough to kill mid-video)
LONG = ["--window", "6", "--overlap", "2", "--resolution", "64x64", "--preset", "lite",
        "--set", "scale.lr_mode=contraction", "--json"]


def _copies(root, scene_folder, names):
    root.mkdir()
    for n in names:
        shutil.copytree(scene_folder, root / n)
    return root


def _flow_run_states(api_url: str) -> dict[str, list[str]]:
    import urllib.request

    req = urllib.request.Request(f"{api_url}/flow_runs/filter", data=json.dumps({"limit": 200}).encode(),
                                 headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(req, timeout=30) as r:
        runs = json.loads(r.read())
    out: dict[str, list[str]] = {}
    for fr in runs:
        out.setdefault(fr["name"], []).append(fr["state_type"])
    return out


@pytest.mark.slow
def test_collection_on_a_separate_process_cluster(dask_cluster, scene_folder, tmp_path, cli_env, prefect_server):
    info = dask_cluster.ensure_workers(2)
    worker_addrs = set(info["workers"])
    videos = _copies(tmp_path / "videos", scene_folder, ["c1", "c2", "c3", "c4"])
    store = tmp_path / "shared.zarr"
    r = run_cli(["collection", str(videos), "--store", str(store), "--runner", f"dask://{dask_cluster.address}",
                 *QUICK], cli_env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {row["video"]: row for row in json.loads(r.stdout)}
    assert set(rows) == {"c1", "c2", "c3", "c4"}
    for row in rows.values():
        assert row["status"] == "completed" and row["frames"] == 16 and row["windows"] == 3
        w = row["worker"]
        # ran on one of the cluster's worker processes, not in the command's own process
        assert w["address"] in worker_addrs and w["pid"] != os.getpid()
    per_worker: dict[str, list[dict]] = {}
    for row in rows.values():
        per_worker.setdefault(row["worker"]["address"], []).append(row["worker"])
    assert sum(len(v) for v in per_worker.values()) == 4
    # 4 videos on 2 one-thread workers: some worker ran more than one, and every worker loaded the
    # model exactly once, for its first video
    assert max(len(v) for v in per_worker.values()) >= 2
    for addr, ws in per_worker.items():
        assert sum(w["model_loads"] for w in ws) == 1, (addr, ws)
        assert sorted(w["model_loads"] for w in ws) == [0] * (len(ws) - 1) + [1]
    assert "model loads" in r.stderr
    runs = _flow_run_states(prefect_server)
    for name in rows:
        assert runs.get(f"video-{name}") == ["COMPLETED"], runs.get(f"video-{name}")


@pytest.mark.slow
def test_batched_collection_on_the_cluster(dask_cluster, scene_folder, tmp_path, cli_env, prefect_server):
    """``--batch 2``: two videos per task run on the workers, no flow run per video; a corrupt
    video fails alone, its batch-mate completes."""
    dask_cluster.ensure_workers(2)
    videos = _copies(tmp_path / "videos", scene_folder, ["b1", "b2", "b3"])
    (videos / "b0.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x13" * 4000)
    store = tmp_path / "batched.zarr"
    r = run_cli(["collection", str(videos), "--store", str(store), "--runner", f"dask://{dask_cluster.address}",
                 "--batch", "2", *QUICK], cli_env, timeout=300)
    assert r.returncode == 3, r.stderr[-3000:]
    rows = {row["video"]: row for row in json.loads(r.stdout)}
    assert list(rows) == ["b0", "b1", "b2", "b3"]
    assert rows["b0"]["status"] == "failed" and "expected a video" in rows["b0"]["error"]
    assert rows["b0"]["attempts"] == 1
    for name in ("b1", "b2", "b3"):
        assert rows[name]["status"] == "completed" and rows[name]["windows"] == 3, rows[name]
        assert rows[name]["worker"]["pid"] != os.getpid()
    runs = _flow_run_states(prefect_server)
    assert not any(f"video-{n}" in runs for n in rows)  # no flow run per video
    # the same results as an unbatched run: a rerun without --batch computes nothing
    again = run_cli(["collection", str(videos / "b1"), str(videos / "b2"), str(videos / "b3"), "--store", str(store),
                     *QUICK], cli_env, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert all(row["computed"] == [] for row in json.loads(again.stdout))


def _windows_done(store: str, video_id: str) -> int:
    try:
        v = DepthStore.open(store, mode="r").video(video_id)
    except Exception:
        return 0
    n = 0
    for wset in v.children(layout.WINDOWS):
        for name in v.children(f"{layout.WINDOWS}/{wset}"):
            n += v.record(f"{layout.WINDOWS}/{wset}/{name}") is not None
    return n


@pytest.mark.slow
def test_a_worker_killed_mid_video(dask_cluster, scene_folder, tmp_path, cli_env):
    from depthsync_flows import worker_cache
    from distributed import Client

    dask_cluster.ensure_workers(2)
    videos = _copies(tmp_path / "videos", scene_folder, ["k1", "k2", "k3"])
    store = str(tmp_path / "shared.zarr")
    cmd = [str(BIN / "depthsync"), "collection", str(videos), "--store", store, "--runner",
           f"dask://{dask_cluster.address}", *LONG]
    proc = subprocess.Popen(cmd, env=cli_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)
    victim = None
    try:
        with Client(f"tcp://{dask_cluster.address}", timeout=30) as client:
            deadline = time.time() + 180
            while victim is None and time.time() < deadline and proc.poll() is None:
                try:
                    states = client.run(worker_cache.current)
                except OSError:
                    states = {}
                for addr, st in states.items():
                    for vid in st["running"]:
                        if 1 <= _windows_done(store, vid) < 5:  # mid-video: some windows done, not all
                            victim = (addr, st["pid"], vid, _windows_done(store, vid))
                            os.kill(st["pid"], signal.SIGKILL)
                            break
                    if victim:
                        break
                time.sleep(0.05)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert victim is not None, "no worker was seen in the middle of a video"
    addr, pid, vid, done_before = victim
    killed = [w for w in dask_cluster.workers if w.pid == pid]
    assert killed and killed[0].wait(timeout=30) == -signal.SIGKILL
    rows = {row["video"]: row for row in json.loads(out)}
    assert set(rows) == {"k1", "k2", "k3"}
    # the other videos complete; the killed one was run again on the surviving worker (or, had Dask
    # given up on it, reported failed)
    for name, row in rows.items():
        if name != vid:
            assert row["status"] == "completed", row
    row = rows[vid]
    if row["status"] == "failed":
        assert "KilledWorker" in row["error"] or "killed" in row["error"].lower(), row
        assert proc.returncode == 3
        rerun = run_cli(cmd[1:], cli_env, timeout=300)
        assert rerun.returncode == 0, rerun.stderr[-3000:]
        row = {r["video"]: r for r in json.loads(rerun.stdout)}[vid]
    else:
        assert proc.returncode == 0, err[-3000:]
        assert row["worker"]["address"] != addr and row["worker"]["pid"] != pid
    assert row["status"] == "completed" and row["windows"] == 6
    # what the killed worker finished came from the store, not recomputed
    assert "decode" in row["cached"] and row["cached"].count("window") >= done_before >= 1
    assert row["computed"].count("window") <= 6 - done_before
    # a rerun of the whole collection computes nothing
    again = run_cli(cmd[1:], cli_env, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert all(r["computed"] == [] for r in json.loads(again.stdout))


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM], ids=["SIGTERM"])
def test_signal_during_a_collection_on_the_cluster(sig, dask_cluster, scene_folder, tmp_path, cli_env):
    """SIGTERM while the videos run on the cluster's workers: the command stops within seconds with
    one line and exit 130, leaves no child process, the workers stay up, and a rerun completes the
    collection (nothing half-written stands in its way). SIGINT goes through the same handler
    (``depthsync_flows.cli._on_signal``); ``test_bad_inputs`` sends both signals to a local run."""
    import psutil
    from depthsync_flows import worker_cache
    from distributed import Client

    dask_cluster.ensure_workers(2)
    videos = _copies(tmp_path / "videos", scene_folder, ["s1", "s2", "s3"])
    store = str(tmp_path / "shared.zarr")
    cmd = [str(BIN / "depthsync"), "collection", str(videos), "--store", store, "--runner",
           f"dask://{dask_cluster.address}", *LONG]
    log = tmp_path / "stderr.txt"
    with open(log, "w") as err:
        proc = subprocess.Popen(cmd, env=cli_env, stdout=subprocess.PIPE, stderr=err, text=True,
                                stdin=subprocess.DEVNULL)
    try:
        with Client(f"tcp://{dask_cluster.address}", timeout=30) as client:
            deadline = time.time() + 180
            running = False
            while not running:  # until a worker is inside a video
                assert proc.poll() is None, log.read_text()[-3000:]
                assert time.time() < deadline, log.read_text()[-3000:]
                try:
                    running = any(st["running"] for st in client.run(worker_cache.current).values())
                except OSError:
                    pass
                time.sleep(0.1)
            children = psutil.Process(proc.pid).children(recursive=True)
            t0 = time.time()
            proc.send_signal(sig)
            proc.wait(timeout=60)
            stopped = time.time() - t0
            # the cluster is still there for the next user
            assert len(client.scheduler_info()["workers"]) == 2
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = log.read_text()
    assert proc.returncode == 130, text[-3000:]
    assert stopped < 15, stopped
    assert "Traceback" not in text and "EventsWorker" not in text, text[-3000:]
    assert text.rstrip().splitlines()[-1].startswith(f"depthsync: interrupted by {sig.name}"), text[-3000:]
    time.sleep(0.5)
    assert not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    # a rerun completes every video
    time.sleep(5.0)  # let the workers finish the task they were in
    again = run_cli(cmd[1:], cli_env, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    rows = {r["video"]: r for r in json.loads(again.stdout)}
    assert set(rows) == {"s1", "s2", "s3"} and all(r["status"] == "completed" for r in rows.values())
    v = DepthStore.open(store, mode="r").video(next(iter(rows)))
    assert v.record(f"{decoded(v)}/{layout.FRAMES}") is not None
