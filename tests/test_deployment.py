"""The collection flow as a Prefect deployment on a process work pool, run end to end against the
session's real ``prefect server`` by a real ``prefect worker``; retries for transient I/O failures
only, never for bad input."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time

import pytest
from conftest import BIN, SMALL, _free_port, _stop, run_cli, small_settings
from depthsync_flows import collection
from depthsync_storage import DepthStore, StoreError


def _chain(outer: BaseException, inner: BaseException) -> BaseException:
    try:
        try:
            raise inner
        except BaseException:
            raise outer from None  # what DepthStore.open does: the context stays, the cause is hidden
    except BaseException as e:
        return e


def test_transient_means_io_not_bad_input():
    from depthsync_tasks.inputs import InputError
    from distributed.scheduler import KilledWorker
    from prefect.states import Failed

    assert collection.is_transient(ConnectionResetError("peer reset"))
    assert collection.is_transient(TimeoutError("read timed out"))
    assert collection.is_transient(OSError(5, "Input/output error"))
    # the store could not be opened because the endpoint refused the connection
    assert collection.is_transient(_chain(StoreError("cannot open"), ConnectionRefusedError(111, "refused")))
    assert not collection.is_transient(InputError("/x/broken.mp4: unreadable video; expected a video"))
    assert not collection.is_transient(_chain(InputError("bad frames"), OSError(5, "read")))
    assert not collection.is_transient(FileNotFoundError(2, "No such file", "/x/missing"))
    assert not collection.is_transient(PermissionError(13, "denied"))
    assert not collection.is_transient(ValueError("--window must be positive"))
    assert not collection.is_transient(KilledWorker("process-video", "tcp://w", 3))
    # the task that runs a video on Dask workers retries under exactly that rule
    assert collection.process_video.retries == collection.IO_RETRIES >= 1
    cond = collection.process_video.retry_condition_fn
    assert cond(None, None, Failed(data=ConnectionResetError("reset"))) is True
    assert cond(None, None, Failed(data=InputError("bad"))) is False


@pytest.mark.slow
def test_store_endpoint_down_at_start_is_retried_bad_input_is_not(prefect_harness, s3_endpoint, tmp_path,
                                                                  monkeypatch):
    """The S3 endpoint answers only after the first attempt to open the store has failed: the
    collection retries and goes on; the corrupt video in it fails once, without retries."""
    import s3fs
    from moto.server import ThreadedMotoServer

    port = _free_port()
    for k, v in {**s3_endpoint, "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_MAX_ATTEMPTS": "1"}.items():
        monkeypatch.setenv(k, v)
    s3fs.S3FileSystem.clear_instance_cache()
    late = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    started = threading.Event()

    def start_late():
        late.start()
        s3fs.S3FileSystem(skip_instance_cache=True).mkdir("late-bucket")
        started.set()

    # the endpoint comes up right after the first attempt to open the store has failed (not after
    # a fixed delay, which a loaded machine can outrun: the first attempt must meet it down)
    real_retries = collection.with_io_retries
    failures = []

    def endpoint_up_after_first_failure(fn, what, retries=None):
        if not what.startswith("store "):
            return real_retries(fn, what, retries)

        def attempt():
            try:
                return fn()
            except Exception:
                failures.append(what)
                if not started.is_set():
                    start_late()
                raise

        return real_retries(attempt, what, retries)

    monkeypatch.setattr(collection, "with_io_retries", endpoint_up_after_first_failure)
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x13" * 4000)
    settings = small_settings(tmp_path / "unused.zarr").to_dict()
    settings["store"] = "s3://late-bucket/results.zarr"
    t0 = time.perf_counter()
    try:
        rows = collection.collection_flow([str(broken)], settings)
    finally:
        if started.is_set():
            late.stop()
        s3fs.S3FileSystem.clear_instance_cache()
    assert started.is_set() and len(failures) == 1, failures
    assert time.perf_counter() - t0 >= collection.IO_RETRY_DELAY_S  # at least one retry waited
    (row,) = rows
    assert row["status"] == "failed" and "broken.mp4" in row["error"] and "expected a video" in row["error"]
    assert row["attempts"] == 1  # bad input: not retried


@pytest.fixture(scope="module")
def process_worker(cli_env, tmp_path_factory):
    """A ``prefect worker`` on the process work pool ``depthsync-test`` (created by the deploy)."""
    log = tmp_path_factory.mktemp("prefect-worker") / "worker.log"
    env = {**cli_env, "PREFECT_WORKER_QUERY_SECONDS": "1", "PREFECT_WORKER_PREFETCH_SECONDS": "5",
           "DEPTHSYNC_THREADS": "1"}
    with open(log, "w") as f:
        proc = subprocess.Popen([str(BIN / "prefect"), "worker", "start", "--pool", "depthsync-test", "--type",
                                 "process", "--limit", "1"], env=env, stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
    try:
        yield {"proc": proc, "log": log}
    finally:
        _stop(proc, timeout=30)


@pytest.mark.slow
def test_deployment_run_on_a_process_worker(prefect_harness, process_worker, scene_folder, tmp_path, cli_env):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

    from depthsync_flows import deploy

    videos = tmp_path / "videos"
    videos.mkdir()
    for name in ("d1", "d2"):
        shutil.copytree(scene_folder, videos / name)
    store = tmp_path / "deployed.zarr"
    args = ["deploy", str(videos), "--name", "e2e", "--pool", "depthsync-test", "--store", str(store),
            "--window", "8", "--overlap", "2", "--resolution", f"{SMALL['height']}x{SMALL['width']}",
            "--max-frames", "16", "--preset", "lite", "--set", "scale.lr_mode=contraction"]
    r = run_cli(args, cli_env, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["deployment"] == "depthsync-collection/e2e" and out["pool"] == "depthsync-test"

    flow_run = deploy.run_deployment("e2e", timeout=240)
    assert process_worker["proc"].poll() is None, process_worker["log"].read_text()[-3000:]
    assert flow_run.state.is_completed(), (flow_run.state, process_worker["log"].read_text()[-4000:])
    assert flow_run.work_pool_name == "depthsync-test" and str(flow_run.deployment_id) == out["deployment_id"]
    # results landed in the store, complete
    s = DepthStore.open(store, mode="r")
    assert s.video_ids() == ["d1", "d2"]
    for vid in ("d1", "d2"):
        v = s.video(vid)
        stitched = [f"stitched/{k}" for k in v.children("stitched")]
        assert stitched and all(v.record(p) is not None for p in stitched)
        assert v.read(f"{stitched[0]}/depth").shape[0] == 16
    # each video ran as a nested flow run of the deployment's run, and completed
    with get_client(sync_client=True) as client:
        children = client.read_flow_runs(flow_run_filter=FlowRunFilter(
            parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[flow_run.id])))
    assert sorted(c.name for c in children) == ["video-d1", "video-d2"]
    assert all(c.state.is_completed() for c in children)
    # the worker ran it, in a process of its own
    pid = str(flow_run.infrastructure_pid or "").rsplit(":", 1)[-1]
    assert pid.isdigit() and int(pid) not in (os.getpid(), process_worker["proc"].pid), flow_run.infrastructure_pid
