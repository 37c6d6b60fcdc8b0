"""One writer per video on ``s3://`` stores: the lease objects of ``depthsync_storage.lease`` against a real
S3 HTTP endpoint on loopback (moto's standalone server, session fixture ``s3_endpoint``), which honours
``If-None-Match`` / ``If-Match`` as S3 does."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid

import pytest
from conftest import BIN
from depthsync_storage import DepthStore, VideoInUse
from depthsync_storage import lease as _lease

_HOLD = """
import sys, time
from depthsync_storage import DepthStore
store = DepthStore.open(sys.argv[1])
with store.lock_video("clip"):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
print("released", flush=True)
"""


@pytest.fixture
def s3_env(s3_endpoint, monkeypatch):
    """This process and its subprocesses talk to the loopback endpoint; a fresh bucket; 2-second leases."""
    import s3fs

    # a client cached by an earlier test (made without this endpoint's credentials) must not answer for it
    s3fs.S3FileSystem.clear_instance_cache()

    for k, v in s3_endpoint.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv(_lease.LEASE_ENV, "2")
    monkeypatch.delenv(_lease.ENABLE_ENV, raising=False)
    bucket = f"depthsync-{uuid.uuid4().hex[:8]}"
    s3fs.S3FileSystem(skip_instance_cache=True).mkdir(bucket)
    return bucket


def _store(bucket: str) -> DepthStore:
    store = DepthStore.open(f"s3://{bucket}/s.zarr")
    store.claim_video("clip.mp4", source="/data/clip.mp4")
    return store


def _holder(url: str, seconds: float) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _HOLD, url, str(seconds)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line.strip() == "held", p.stderr.read()[-2000:]
    return p


def _object(bucket: str, key: str) -> dict | None:
    import s3fs

    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    try:
        return json.loads(fs.cat_file(f"{bucket}/{key}"))
    except FileNotFoundError:
        return None


def test_a_live_holder_excludes_and_renews_past_its_lease(s3_env, capsys):
    store = _store(s3_env)
    lk = store.video_lock("clip")
    assert isinstance(lk, _lease.ObjectLease) and lk.path == f"s3://{s3_env}/s.zarr.locks/clip.lock"
    p = _holder(store.url, 60)
    try:
        assert store.video_in_use("clip")
        with pytest.raises(VideoInUse, match=rf"video 'clip' in store .* is in use by process {p.pid} since \d{{4}}-"):
            with store.lock_video("clip", timeout=0):
                pass
        # three lease lengths later the holder has renewed it: still excluded, and the wait is said once
        time.sleep(6)
        waits: list[str] = []
        with pytest.raises(VideoInUse):
            with store.lock_video("clip", timeout=1, on_wait=waits.append):
                pass
        assert len(waits) == 1 and f"waiting for process {p.pid}" in waits[0]
        record = _object(s3_env, "s.zarr.locks/clip.lock")
        assert record["pid"] == p.pid and record["renewed"] != record["started"]
        # ``depthsync status`` names the holder (its read-only store asks the lease, writing nothing)
        from depthsync_flows import cli

        capsys.readouterr()
        assert cli.main(["status", store.url, "--json"]) == 0
        (row,) = json.loads(capsys.readouterr().out)
        assert row["state"] == "writing" and row["holder"]["pid"] == p.pid
    finally:
        p.kill()
        p.communicate()


def test_the_lease_is_deleted_on_release_and_a_waiter_then_holds_it(s3_env):
    store = _store(s3_env)
    p = _holder(store.url, 1.5)
    waits: list[str] = []
    with store.lock_video("clip", timeout=60, on_wait=waits.append):
        assert p.wait(timeout=30) == 0  # the holder has finished before the lease is ours
        assert _object(s3_env, "s.zarr.locks/clip.lock")["pid"] == os.getpid()
    assert waits and f"waiting for process {p.pid}" in waits[0]
    assert "released" in p.communicate()[0]
    assert _object(s3_env, "s.zarr.locks/clip.lock") is None and not store.video_in_use("clip")


def test_a_holder_killed_on_this_machine_is_taken_over_at_once(s3_env, monkeypatch):
    monkeypatch.setenv(_lease.LEASE_ENV, "600")  # the lease alone would hold it for ten minutes
    store = _store(s3_env)
    p = _holder(store.url, 600)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    p.communicate()
    left = _object(s3_env, "s.zarr.locks/clip.lock")
    assert left["pid"] == p.pid and _lease.dead_here(left)  # the killed run's lease is still there
    with store.lock_video("clip", timeout=0):  # one try is enough: its holder is known dead
        assert _object(s3_env, "s.zarr.locks/clip.lock")["pid"] == os.getpid()


def test_another_machines_holder_is_taken_over_when_its_lease_runs_out(s3_env):
    import s3fs

    store = _store(s3_env)
    foreign = {"pid": 4242, "host": "another-machine", "started": "2026-12-24T00:00:00+00:00", "lease_s": 2,
               "boot_id": "x", "proc_start": "1"}
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.pipe_file(f"{s3_env}/s.zarr.locks/clip.lock", json.dumps(foreign).encode())
    assert store.video_in_use("clip") and not _lease.dead_here(foreign)
    with pytest.raises(VideoInUse, match="in use by process 4242 on host another-machine since"):
        with store.lock_video("clip", timeout=0):
            pass
    t0 = time.monotonic()
    with store.lock_video("clip", timeout=30):
        waited = time.monotonic() - t0
        assert _object(s3_env, "s.zarr.locks/clip.lock")["pid"] == os.getpid()
    assert waited > 0.5  # not at once: the foreign lease was fresh when the wait began


def test_a_lost_lease_is_said_and_its_release_leaves_the_new_holders_object(s3_env, capfd):
    import s3fs

    store = _store(s3_env)
    lk = store.video_lock("clip")
    lk.acquire(timeout=0)
    try:
        fs = s3fs.S3FileSystem(skip_instance_cache=True)
        fs.pipe_file(f"{s3_env}/s.zarr.locks/clip.lock", json.dumps({"pid": 1, "host": "other"}).encode())
        deadline = time.monotonic() + 10
        while not lk.lost and time.monotonic() < deadline:
            time.sleep(0.1)
        assert lk.lost
    finally:
        lk.release()
    assert "lost its lease s3://" in capfd.readouterr().err
    assert _object(s3_env, "s.zarr.locks/clip.lock") == {"pid": 1, "host": "other"}


def test_a_service_that_ignores_conditions_runs_unguarded_with_a_warning(s3_env, monkeypatch, capfd):
    import s3fs

    real = s3fs.S3FileSystem.call_s3

    def unconditional(self, method, *args, **kwargs):  # an old S3-compatible service
        kwargs.pop("IfNoneMatch", None)
        kwargs.pop("IfMatch", None)
        return real(self, method, *args, **kwargs)

    monkeypatch.setattr(s3fs.S3FileSystem, "call_s3", unconditional)
    monkeypatch.setattr(_lease, "_PROBED", {})
    store = DepthStore.open(f"s3://{s3_env}/old.zarr")
    assert store.video_lock("clip") is None
    assert "ignores conditional writes" in capfd.readouterr().err
    monkeypatch.setattr(s3fs.S3FileSystem, "call_s3", real)
    monkeypatch.setattr(_lease, "_PROBED", {})
    assert isinstance(DepthStore.open(f"s3://{s3_env}/new.zarr").video_lock("clip"), _lease.ObjectLease)


def test_leases_off_and_bad_settings(s3_env, monkeypatch):
    monkeypatch.setenv(_lease.ENABLE_ENV, "0")
    assert DepthStore.open(f"s3://{s3_env}/s.zarr").video_lock("clip") is None
    monkeypatch.delenv(_lease.ENABLE_ENV)
    monkeypatch.setenv(_lease.LEASE_ENV, "soon")
    with pytest.raises(ValueError, match="DEPTHSYNC_LEASE_SECONDS='soon': expected the lease length in seconds"):
        _lease.lease_seconds()
    monkeypatch.setenv(_lease.LEASE_ENV, "0.5")
    with pytest.raises(ValueError, match=r"a number >= 2"):
        _lease.lease_seconds()
    from depthsync_storage import StoreError

    with pytest.raises(StoreError, match=rf"store 's3://{s3_env}/s.zarr': DEPTHSYNC_LEASE_SECONDS='0.5'"):
        DepthStore.open(f"s3://{s3_env}/s.zarr").video_lock("clip")
    monkeypatch.setenv(_lease.LEASE_ENV, "2")
    from depthsync_storage import StoreError

    with pytest.raises(StoreError, match="no-such-bucket-here.*expected an existing bucket"):
        DepthStore.open("s3://no-such-bucket-here/s.zarr")


@pytest.mark.slow
def test_cli_run_of_a_video_held_on_s3_stops_with_one_line(s3_env, scene_folder, cli_env):
    """``depthsync run`` on ``s3://`` while another run holds the video: ``DEPTHSYNC_LOCK_TIMEOUT=0`` stops
    at once with one line naming the video, the process and since when, and writes nothing."""
    url = f"s3://{s3_env}/busy.zarr"
    s = DepthStore.open(url)
    from depthsync_flows.video import input_name

    src = os.path.abspath(str(scene_folder))
    vid = s.claim_video(input_name(src), src)
    env = {**cli_env, **{k: os.environ[k] for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY",
                                                    "AWS_DEFAULT_REGION", "AWS_ENDPOINT_URL")},
           "DEPTHSYNC_LOCK_TIMEOUT": "0"}
    cmd = [str(BIN / "depthsync"), "run", str(scene_folder), "--store", url, "--window", "6", "--overlap", "2",
           "--resolution", "64x64", "--max-frames", "8", "--preset", "lite"]
    with s.lock_video(vid):
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert r.returncode == 2, r.stderr[-3000:]
    errors = [line for line in r.stderr.splitlines() if line.startswith("depthsync: error:")]
    assert len(errors) == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert f"video {vid!r} in store {url!r} is in use by process {os.getpid()} since " in errors[0]
    assert DepthStore.open(url, mode="r").video(vid).children("decoded") == []


def _s3_run(source: str, store: str, delay: float = 0.0) -> dict:
    """One run of the video flow's body (plain task functions, no Prefect) in a worker process."""
    import torch

    torch.set_num_threads(1)
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.video import run_video
    from depthsync_tasks.method.presets import get_preset

    cfg = get_preset("paper").override({"window.size": 8, "window.overlap": 2, "scale.lr_mode": "contraction",
                                        "geometry.iters": 4, "scale.max_iters": 50})
    settings = RunSettings(store=store, config=cfg.to_dict(), resolution=[32, 48]).to_dict()
    time.sleep(delay)
    r = run_video(source, settings, plain=True)
    return {"video": r["video"], "computed": r["computed"], "cached": r["cached"], "stitched": r["stitched"],
            "pid": os.getpid()}


@pytest.mark.slow
def test_two_runs_of_one_input_at_once_on_s3(s3_env, tmp_path):
    """Two processes run one input into one ``s3://`` store at once: one computes, the other waits on the
    lease and then answers from the store; no completion record outlives its data; a third run computes
    nothing."""
    import multiprocessing

    from depthsync_tasks.inputs.synthetic import render_scene
    from test_concurrency import inconsistent_records

    clip = tmp_path / "clip"
    render_scene(seed=1, num_frames=12, height=32, width=48).write_folder(clip)
    with multiprocessing.get_context("spawn").Pool(2) as pool:  # after s3_env: the workers see the endpoint
        for trial, delay in enumerate((0.0, 0.3)):
            store = f"s3://{s3_env}/trial{trial}.zarr"
            a = pool.apply_async(_s3_run, (str(clip), store))
            b = pool.apply_async(_s3_run, (str(clip), store, delay))
            ra, rb = a.get(timeout=300), b.get(timeout=300)
            what = f"trial {trial}: {ra} / {rb}"
            assert ra["pid"] != rb["pid"] and ra["video"] == rb["video"], what
            assert sorted([ra["computed"] == [], rb["computed"] == []]) == [False, True], what
            assert max(ra["computed"], rb["computed"], key=len).count("window") == 2, what
            assert inconsistent_records(store) == [], what
            third = pool.apply(_s3_run, (str(clip), store))
            assert third["computed"] == [] and third["stitched"] == ra["stitched"] == rb["stitched"], what
            assert _object(s3_env, f"trial{trial}.zarr.locks/{ra['video']}.lock") is None, what


def test_prune_on_s3_removes_a_leftover_under_the_videos_lease(s3_env):
    import numpy as np
    from depthsync_flows.prune import prune

    store = _store(s3_env)
    v = store.video("clip")
    v.write_group("stitched/done", {"depth": np.ones((2, 4, 4), np.float32)}, cache_key="done")
    v.create_group("stitched/half", cache_key="half")  # a stopped run's
    plan = prune(store.url)
    assert [(r["path"], r["why"]) for r in plan["would_remove"]] == [("stitched/half", "incomplete")]
    p = _holder(store.url, 60)
    try:  # a run holds the video: skipped
        assert list(prune(store.url, apply=True)["skipped"]) == ["clip"]
    finally:
        p.kill()
        p.communicate()
    out = prune(store.url, apply=True)  # the killed holder's lease is taken over at once (this machine)
    assert [r["path"] for r in out["removed"]] == ["stitched/half"] and out["skipped"] == {}
    fresh = DepthStore.open(store.url, mode="r").video("clip")
    assert fresh.node("stitched/half") is None and fresh.record("stitched/done") is not None


def test_a_live_holder_in_another_pid_namespace_is_not_taken_over(s3_env, monkeypatch):
    """Two containers on one host share its host name and boot id: a holder record naming this host and
    boot but another PID namespace (pid 1 there: here pid 1 runs, started at another time) is alive for
    all this process can tell, so the waiter waits for its lease instead of taking it over at once."""
    import s3fs

    monkeypatch.setenv(_lease.LEASE_ENV, "600")
    store = _store(s3_env)
    foreign = {"pid": 1, "host": _lease.socket.gethostname(), "started": "2026-12-24T00:00:00+00:00",
               "lease_s": 600, "boot_id": _lease._boot_id(), "proc_start": "1",
               "pid_ns": "pid:[1]", "token": "other-container"}
    assert _lease._proc_start(1) not in (None, "1")  # pid 1 here is a different process than the record's
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.pipe_file(f"{s3_env}/s.zarr.locks/clip.lock", json.dumps(foreign).encode())
    assert not _lease.dead_here(foreign)
    assert not _lease.dead_here({k: v for k, v in foreign.items() if k != "pid_ns"})  # a record without one
    assert store.video_in_use("clip")
    with pytest.raises(VideoInUse, match="in use by process 1 since"):
        with store.lock_video("clip", timeout=1):
            pass
    assert _object(s3_env, "s.zarr.locks/clip.lock")["token"] == "other-container"


_TAKE_OVER = """
import sys
import numpy as np
from depthsync_storage import DepthStore
store = DepthStore.open(sys.argv[1])
with store.lock_video("clip", timeout=60):
    v = store.video("clip")
    v.write_array("stitched/b/depth", np.full((3, 4, 4), 7, np.float32), cache_key="b")
    print("wrote", flush=True)
"""


def test_a_holder_whose_renewals_hang_cannot_publish_after_a_take_over(s3_env, monkeypatch):
    """Holder A's renewals hang (a stalled connection); B takes the lease over once it has not been renewed
    for a lease and writes its result; A then neither writes into B's result nor sets a completion record
    over its own half-written one: its writes and its finish raise LeaseLost, and only B's data reads as
    complete."""
    import threading

    import numpy as np
    from depthsync_storage import StoreError as LeaseLost  # depthsync_storage.base.LeaseLost is one

    store = _store(s3_env)
    stall, done = threading.Event(), threading.Event()
    real = _lease.ObjectLease._s3

    def hanging(self, op, **kw):
        if stall.is_set() and op == "put_object" and "IfMatch" in kw and self._etag is not None:
            done.wait(60)  # A's renewal never answers
            raise TimeoutError("renewal timed out")
        return real(self, op, **kw)

    monkeypatch.setattr(_lease.ObjectLease, "_s3", hanging)
    try:
        with store.lock_video("clip", timeout=0):
            v = store.video("clip")
            arr = v.create_array("stitched/a/depth", (3, 4, 4), np.float32, cache_key="a")
            arr[0:2] = np.full((2, 4, 4), 1, np.float32)
            stall.set()
            b = subprocess.run([sys.executable, "-c", _TAKE_OVER, store.url], capture_output=True, text=True,
                               timeout=120)
            assert b.returncode == 0 and "wrote" in b.stdout, b.stderr[-3000:]
            with pytest.raises(LeaseLost, match="lost its lease"):
                arr[2:3] = np.full((1, 4, 4), 1, np.float32)
            with pytest.raises(LeaseLost, match="lost its lease"):
                v.finish("stitched/a/depth", "a")
            with pytest.raises(LeaseLost):
                v.write_array("stitched/b/depth", np.zeros((3, 4, 4), np.float32), cache_key="b")
            done.set()
    finally:
        done.set()
    fresh = DepthStore.open(store.url, mode="r").video("clip")
    assert fresh.record("stitched/a/depth") is None  # A's half-written result never reads as complete
    rec = fresh.record("stitched/b/depth")
    assert rec is not None and rec["fence"] > 0  # B's record, with B's fencing token
    assert (fresh.read("stitched/b/depth") == 7).all()
