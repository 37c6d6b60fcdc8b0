"""A run killed with SIGKILL in the middle of its window tasks resumes: the rerun recomputes no
finished task and its stitched depth equals that of an uninterrupted run."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from conftest import BIN, complete_windows, run_cli
from depthsync_storage import DepthStore

#: 24 frames, windows of 8 with overlap 2: (0,8) (6,14) (12,20) (18,24)
ARGS = ["--window", "8", "--overlap", "2", "--resolution", "64x64", "--set", "scale.lr_mode=contraction", "--json"]
NUM_WINDOWS = 4


def _complete_windows(store: str) -> list[int]:
    return complete_windows(lambda: DepthStore.open(store, mode="r"))


@pytest.mark.slow
def test_sigkill_mid_windows_then_resume(scene_folder, tmp_path, cli_env):
    store = str(tmp_path / "killed.zarr")
    cmd = [str(BIN / "depthsync"), "run", str(scene_folder), "--store", store, *ARGS]
    proc = subprocess.Popen(cmd, env=cli_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    killed_after: list[int] = []
    try:
        deadline = time.time() + 240
        while time.time() < deadline and proc.poll() is None:
            done = _complete_windows(store)
            if len(done) >= 2:  # two windows finished, the third is being denoised
                os.killpg(proc.pid, signal.SIGKILL)
                killed_after = done
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None and not killed_after:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
    assert killed_after, "the run finished or stalled before two windows were complete"
    assert proc.returncode == -signal.SIGKILL
    assert len(killed_after) < NUM_WINDOWS

    resumed = run_cli(["run", str(scene_folder), "--store", store, *ARGS], cli_env)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    r = json.loads(resumed.stdout)
    # decode, normals, tracks and the finished windows come from the store
    assert {"decode", "normals", "tracks"} <= set(r["cached"])
    assert r["cached"].count("window") == len(killed_after)
    assert r["computed"].count("window") == NUM_WINDOWS - len(killed_after)
    for i in killed_after:
        assert f"(window {i})" in resumed.stderr
    assert "decode:" not in resumed.stderr  # decode's own "computed" log line

    clean_store = str(tmp_path / "clean.zarr")
    clean = run_cli(["run", str(scene_folder), "--store", clean_store, *ARGS], cli_env)
    assert clean.returncode == 0, clean.stderr[-3000:]
    c = json.loads(clean.stdout)
    assert c["stitched"] == r["stitched"]  # the same cache keys
    a = DepthStore.open(store, mode="r").video(r["video"])
    b = DepthStore.open(clean_store, mode="r").video(c["video"])
    for name in ("depth", "disparity"):
        np.testing.assert_array_equal(a.read(f"{r['stitched']}/{name}"), b.read(f"{c['stitched']}/{name}"))
