"""Shared fixtures.

* torch uses one thread (CI and developers share 2 cores);
* Prefect runs against a private ``PREFECT_HOME`` with analytics off, and never against a
  developer's own server: flow tests use the session's server (:func:`prefect_server`, a real
  ``prefect server start`` on a free port, stopped at the end) through :func:`prefect_harness`;
* session-scoped, cached data: a small synthetic scene written as a folder (:func:`scene_folder`)
  and a store with its decoded frames, normals and tracks (:func:`decoded_store`), made once
  with the tasks' plain functions (``task.fn()``) and shared by the task-level tests.
"""
from __future__ import annotations

import atexit
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

_PREFECT_HOME = tempfile.mkdtemp(prefix="depthsync-test-prefect-")
atexit.register(shutil.rmtree, _PREFECT_HOME, True)
_ENV = {
    "PREFECT_HOME": _PREFECT_HOME,
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
    "PREFECT_UI_ENABLED": "false",
    "PREFECT_SERVER_UI_ENABLED": "false",
    "PREFECT_LOGGING_LEVEL": "INFO",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}
os.environ.update(_ENV)
os.environ.pop("PREFECT_API_URL", None)  # never a developer's own server

import torch  # noqa: E402

torch.set_num_threads(1)

BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True)
def _seeded_global_rngs():
    """Every test starts from the same global torch and numpy random state, so a test that draws
    unseeded random inputs sees the same inputs on every run (no flaky passes or failures)."""
    import numpy as np

    torch.manual_seed(0)
    np.random.seed(0)
    yield


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def prefect_server(tmp_path_factory):
    """A real Prefect server (``prefect server start``) on a free local port; its API URL."""
    port = _free_port()
    home = tmp_path_factory.mktemp("prefect-server-home")
    log_path = home / "server.log"
    env = {**os.environ, **_ENV, "PREFECT_HOME": str(home)}
    env.pop("PREFECT_API_URL", None)
    with open(log_path, "w") as logf:
        proc = subprocess.Popen(
            [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
            env=env, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )
    url = f"http://127.0.0.1:{port}/api"
    deadline = time.time() + 180
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"prefect server exited with {proc.returncode}:\n{log_path.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(url + "/health", timeout=2) as r:
                if r.status == 200:
                    break
        except Exception:
            pass
        if time.time() > deadline:
            proc.kill()
            raise RuntimeError(f"prefect server did not answer in 180s:\n{log_path.read_text()[-3000:]}")
        time.sleep(0.5)
    try:
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="session")
def prefect_harness(prefect_server):
    """Flows of this process (and of the Dask workers it starts) report to the session's server."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    os.environ["PREFECT_API_URL"] = prefect_server
    with temporary_settings(updates={PREFECT_API_URL: prefect_server}):
        yield prefect_server
        _drain_prefect_services()
    os.environ.pop("PREFECT_API_URL", None)


def _drain_prefect_services() -> None:
    """Send queued logs and events while the server is still up (else the interpreter's exit
    retries them against a stopped server for a minute)."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (APILogWorker, EventsWorker):
        try:
            worker.drain_all(timeout=15)
        except Exception:
            pass


@pytest.fixture(scope="session")
def cli_env(prefect_server):
    """Environment for ``depthsync`` subprocesses: the session's server, one thread."""
    env = {**os.environ, **_ENV, "PREFECT_API_URL": prefect_server, "PYTHONUNBUFFERED": "1"}
    return env


def run_cli(args, env, timeout=300, **kw) -> subprocess.CompletedProcess:
    """Run the installed ``depthsync`` console script."""
    return subprocess.run([str(BIN / "depthsync"), *args], env=env, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, **kw)


#: the small run every flow test shares: 24 frames at 64x64, windows of 12 with overlap 4 (3 windows)
SMALL = {"frames": 24, "height": 64, "width": 64, "window": 12, "overlap": 4}


def small_settings(store: str | os.PathLike, **changes):
    """RunSettings of the small run (paper preset at the paper's per-iteration contraction)."""
    from depthsync_flows.settings import RunSettings

    from depthsync_tasks.method.config import get_preset

    preset = changes.pop("preset", "paper")
    cfg = get_preset(preset).override(
        {"window.size": SMALL["window"], "window.overlap": SMALL["overlap"], "scale.lr_mode": "contraction"}
    )
    s = RunSettings(store=os.path.abspath(os.fspath(store)), config=cfg.to_dict(),
                    resolution=[SMALL["height"], SMALL["width"]])
    for k, v in changes.items():
        setattr(s, k, v)
    return s


@pytest.fixture(scope="session")
def scene_folder(tmp_path_factory) -> Path:
    """A synthetic scene with ground truth in the generic folder format (rendered once)."""
    from depthsync_tasks.inputs.synthetic import render_scene

    path = tmp_path_factory.mktemp("scene") / "room"
    render_scene(seed=1, num_frames=SMALL["frames"], height=SMALL["height"], width=SMALL["width"]).write_folder(path)
    return path


@pytest.fixture(scope="session")
def decoded_store(tmp_path_factory, scene_folder):
    """A store holding the scene's decoded frames, normals and per-window tracks (computed once)."""
    from depthsync_flows import tasks
    from depthsync_storage import DepthStore

    from depthsync_tasks.method.windows import plan_windows

    store = tmp_path_factory.mktemp("decoded") / "store.zarr"
    s = small_settings(store)
    settings = s.to_dict()
    vid = DepthStore.open(store).claim_video("room", str(scene_folder))
    frames = tasks.decode_frames.fn(settings, str(scene_folder), vid)
    windows = plan_windows(frames["frames"], SMALL["window"], SMALL["overlap"])
    normals = tasks.estimate_normals.fn(settings, vid, frames)
    tracks_set = tasks.tracks_key(s, frames, windows)
    tracks = [tasks.track_window.fn(settings, vid, tracks_set, i, w) for i, w in enumerate(windows)]
    return {"store": str(store), "settings": settings, "video_id": vid, "frames": frames, "windows": windows,
            "normals": normals, "tracks_set": tracks_set, "tracks": tracks, "source": str(scene_folder)}


@pytest.fixture
def store_copy(decoded_store, tmp_path):
    """A private copy of the decoded store (for tests that write to it)."""
    dst = tmp_path / "store.zarr"
    shutil.copytree(decoded_store["store"], dst)
    settings = dict(decoded_store["settings"], store=str(dst))
    return {**decoded_store, "store": str(dst), "settings": settings}


@pytest.fixture(scope="session")
def flow_run(prefect_harness, scene_folder, tmp_path_factory):
    """One run of the video flow on the scene through the session harness (shared by the flow and CLI tests)."""
    from depthsync_flows.video import video_flow

    store = tmp_path_factory.mktemp("flow") / "store.zarr"
    s = small_settings(store).to_dict()
    result = video_flow(str(scene_folder), s, name="room")
    return {"settings": s, "result": result, "store": str(store), "source": str(scene_folder)}
