"""The store on ``s3://bucket/path`` through s3fs, against a real S3 HTTP endpoint on loopback
(moto's standalone server, session fixture ``s3_endpoint``): completion records, plain-zarr
readability, and a run killed with SIGKILL mid-windows that resumes to the same arrays."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import uuid

import numpy as np
import pytest
from conftest import BIN, complete_windows, run_cli
from depthsync_storage import DepthStore

#: 16 frames at 64x64, windows of 6 with overlap 2: (0,6) (4,10) (8,14) (12,16)
ARGS = ["--window", "6", "--overlap", "2", "--resolution", "64x64", "--max-frames", "16", "--preset", "lite",
        "--set", "scale.lr_mode=contraction", "--json"]
NUM_WINDOWS = 4


@pytest.fixture
def s3_env(s3_endpoint, monkeypatch):
    """This process and its subprocesses talk to the loopback endpoint; a fresh bucket."""
    import s3fs

    # a client cached by an earlier test (made without this endpoint's credentials) must not answer for it
    s3fs.S3FileSystem.clear_instance_cache()

    for k, v in s3_endpoint.items():
        monkeypatch.setenv(k, v)
    bucket = f"depthsync-{uuid.uuid4().hex[:8]}"
    s3fs.S3FileSystem(skip_instance_cache=True).mkdir(bucket)
    return bucket


def _fresh(url: str, mode: str = "r") -> DepthStore:
    """The store as a new reader sees it (no s3fs listing cache from earlier calls)."""
    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()
    return DepthStore.open(url, mode=mode)


def test_completion_records_on_s3(s3_env):
    import s3fs
    import zarr

    url = f"s3://{s3_env}/records.zarr"
    store = DepthStore.open(url)
    vid = store.claim_video("clip", "/data/clip.mp4")
    v = store.video(vid)
    # pre-sized, filled in parts: absent until finished
    arr = v.create_array("windows/k/w000/values", (4, 8, 8), "float32", cache_key="k1")
    arr[:2] = 1.0
    assert not _fresh(url).video(vid).is_complete("windows/k/w000/values", "k1")
    arr[2:] = 2.0
    v.finish("windows/k/w000/values", "k1")
    r = _fresh(url).video(vid)
    assert r.is_complete("windows/k/w000/values", "k1") and not r.is_complete("windows/k/w000/values", "k2")
    np.testing.assert_array_equal(r.read("windows/k/w000/values")[:, 0, 0], [1, 1, 2, 2])
    # a group's record is written after its arrays; invalidating drops it
    v.write_group("metrics/m", {}, cache_key="m1", attrs={"abs_rel": 0.1})
    assert _fresh(url).video(vid).record("metrics/m")["abs_rel"] == 0.1
    v.invalidate("metrics/m")
    assert _fresh(url).video(vid).record("metrics/m") is None
    # the objects are really in the bucket, and plain zarr opens the store
    assert s3fs.S3FileSystem(skip_instance_cache=True).exists(f"{s3_env}/records.zarr/{vid}/zarr.json")
    root = zarr.open_group(store=url, mode="r")
    assert root[vid].attrs["source"] == "/data/clip.mp4"
    assert _fresh(url).video_ids() == [vid]


def _complete_windows(url: str) -> list[int]:
    return complete_windows(lambda: _fresh(url))


@pytest.mark.slow
def test_sigkill_mid_run_on_s3_then_resume(s3_env, scene_folder, tmp_path, cli_env):
    url = f"s3://{s3_env}/killed.zarr"
    env = {**cli_env, **{k: os.environ[k] for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY",
                                                    "AWS_DEFAULT_REGION", "AWS_ENDPOINT_URL")}}
    cmd = [str(BIN / "depthsync"), "run", str(scene_folder), "--store", url, *ARGS]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    killed_after: list[int] = []
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:
            done = _complete_windows(url)
            if len(done) >= 2:
                os.killpg(proc.pid, signal.SIGKILL)
                killed_after = done
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None and not killed_after:
            os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
    assert killed_after, f"the run finished or stalled before two windows were complete: {err[-2000:]!r}"
    assert proc.returncode == -signal.SIGKILL and len(killed_after) < NUM_WINDOWS

    resumed = run_cli(["run", str(scene_folder), "--store", url, *ARGS], env)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    r = json.loads(resumed.stdout)
    assert r["store"] == url
    assert {"decode", "normals", "tracks"} <= set(r["cached"])
    assert r["cached"].count("window") >= len(killed_after)
    assert r["computed"].count("window") == NUM_WINDOWS - r["cached"].count("window")

    # an uninterrupted run on a local folder: the same keys and the same arrays, bit for bit
    local = str(tmp_path / "clean.zarr")
    clean = run_cli(["run", str(scene_folder), "--store", local, *ARGS], env)
    assert clean.returncode == 0, clean.stderr[-3000:]
    c = json.loads(clean.stdout)
    assert c["stitched"] == r["stitched"]
    a = _fresh(url).video(r["video"])
    b = DepthStore.open(local, mode="r").video(c["video"])
    for name in ("depth", "disparity"):
        np.testing.assert_array_equal(a.read(f"{r['stitched']}/{name}"), b.read(f"{c['stitched']}/{name}"))
