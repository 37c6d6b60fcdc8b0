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


#: The quick tier (``python -m pytest -q -p no:cacheprovider -m quick``): modules of pure-function tests,
#: no Prefect server, no subprocess, no Dask, no S3, no store built through the flow tasks, chosen so that the
#: tier runs in under two minutes on the 2-core development machine. Pure modules that take long are left to
#: the full suite: test_odometry (~100 s: 510-frame walks and bundle adjustments), test_training and
#: test_decode_keys (~20 s each), test_sampler (~10 s); so are the modules on a store (test_prune, test_status,
#: test_exports, test_exports_streaming, test_stitching, test_fusion). A new module joins by being added here.
QUICK_MODULES = frozenset({
    "test_adapters_chronodepth", "test_adapters_cotracker", "test_adapters_depth_anything", "test_adapters_marigold",
    "test_alignment", "test_anchoring", "test_benchmarks", "test_cameras", "test_config", "test_depthcrafter",
    "test_evaluation_streaming", "test_fast_geometry", "test_geometry",
    "test_geometry_guidance_effect", "test_guidance", "test_inputs", "test_inputs_lazy", "test_layout", "test_losses",
    "test_losses_reference", "test_metrics", "test_pretrained_encoder", "test_scale_chain", "test_small_model",
    "test_small_normals", "test_svd_model", "test_synthetic", "test_track_resolution", "test_tracking",
    "test_triangulation", "test_upsample", "test_walkthrough", "test_windows",
})
#: fixtures that start servers, clusters or subprocesses, or build a store through the flow tasks: a test of
#: the quick tier that asks for one is an error at collection, so the tier stays what its name says
HEAVY_FIXTURES = frozenset({"prefect_server", "prefect_harness", "cli_env", "flow_run", "dask_cluster",
                            "s3_endpoint", "decoded_store", "store_copy", "sample_plugin_path"})


@pytest.hookimpl(tryfirst=True)  # before ``-m`` selects on the markers added here
def pytest_collection_modifyitems(session, config, items):
    """Mark the quick tier's tests ``quick`` (:data:`QUICK_MODULES`), refusing a quick test that uses a
    heavy fixture or is marked ``slow``. Then modules with a ``slow`` test first, each module's tests in
    their own order. The README's test command runs two xdist workers that take whole modules
    (``--dist loadfile``) in this order, so the long end-to-end modules start early and the run ends on
    short ones instead of one worker finishing a long module alone; the order is the same in every
    worker (xdist requires it)."""
    unknown = sorted(m for m in QUICK_MODULES if not (Path(__file__).parent / f"{m}.py").exists())
    if unknown:
        raise pytest.UsageError(f"tests/conftest.py QUICK_MODULES names modules that are not there: {unknown}")
    for item in items:
        if item.path.stem not in QUICK_MODULES:
            continue
        heavy = sorted(HEAVY_FIXTURES.intersection(getattr(item, "fixturenames", ())))
        if heavy or item.get_closest_marker("slow"):
            raise pytest.UsageError(f"{item.nodeid} is in the quick tier but uses {heavy or 'the slow marker'}; "
                                    "take its module out of QUICK_MODULES in tests/conftest.py")
        item.add_marker(pytest.mark.quick)
    slow_modules = {item.nodeid.split("::")[0] for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.nodeid.split("::")[0] not in slow_modules)  # stable: keeps the rest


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


def complete_windows(open_store) -> list[int]:
    """Indices of the windows with a completion record (any run key) in the store ``open_store()``
    opens, read as a reader would; empty while the store cannot be opened yet."""
    from depthsync_storage import layout

    try:
        s = open_store()
        ids = s.video_ids()
    except Exception:
        return []
    done = []
    for vid in ids:
        v = s.video(vid)
        for wset in v.children(layout.WINDOWS):
            for name in v.children(f"{layout.WINDOWS}/{wset}"):
                if v.record(f"{layout.WINDOWS}/{wset}/{name}") is not None:
                    done.append(int(name[1:]))
    return sorted(done)


def decoded(v) -> str:
    """The path (``decoded/<key>``) of the one decode a test's video group holds."""
    keys = v.children("decoded")
    assert len(keys) == 1, f"expected one decode in {v.video_id}, found {keys}"
    return f"decoded/{keys[0]}"


def parse_python(path):
    """``ast.parse`` of a source file, once more after a ``SystemError``: CPython 3.11's AST constructor
    (gh-106905) reports an error raised while it builds the tree (an exception another thread or a signal
    delivered meanwhile) as "AST constructor recursion depth mismatch", which says nothing of the file."""
    import ast

    text = Path(path).read_text()
    try:
        return ast.parse(text)
    except SystemError:
        return ast.parse(text)


def sigterm_once(cmd, env, probe, enough, timeout=240.0):
    """Start ``cmd`` in a session of its own, poll ``probe()`` every 50 ms and send SIGTERM once
    ``enough(probe())`` (or give up after ``timeout`` seconds), then wait for it; a process still running
    after that is killed with its group. Returns (the last probe's value, stdout, stderr, return code)."""
    import signal

    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    value = None
    try:
        deadline = time.time() + timeout
        while time.time() < deadline and proc.poll() is None:
            value = probe()
            if enough(value):
                proc.send_signal(signal.SIGTERM)
                break
            time.sleep(0.05)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return value, out, err, proc.returncode


def run_cli(args, env, timeout=300, **kw) -> subprocess.CompletedProcess:
    """Run the installed ``depthsync`` console script."""
    return subprocess.run([str(BIN / "depthsync"), *args], env=env, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, **kw)


#: the small run every flow test shares: 24 frames at 64x64, windows of 12 with overlap 4 (3 windows)
SMALL = {"frames": 24, "height": 64, "width": 64, "window": 12, "overlap": 4}


def small_settings(store: str | os.PathLike, **changes):
    """RunSettings of the small run (paper preset at the paper's per-iteration contraction)."""
    from depthsync_flows.settings import RunSettings

    from depthsync_tasks.method.presets import get_preset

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


def finished_baseline(decoded_store: dict, dst: Path) -> tuple:
    """A copy of ``decoded_store`` at ``dst`` with a finished baseline run (its windows, stitched), made with
    the tasks' plain functions; ``(settings, stitch reference)``."""
    from depthsync_flows import tasks

    shutil.copytree(decoded_store["store"], dst)
    s = small_settings(dst, preset="baseline")
    d = decoded_store
    wset = tasks.windows_key(s, d["frames"], d["windows"], d["tracks_set"], d["normals"])
    prev = None
    for i, w in enumerate(d["windows"]):
        o = SMALL["overlap"] if i else 0
        prev = tasks.denoise.fn(s.to_dict(), d["video_id"], wset, i, w, o, prev and prev["key"], d["tracks"][i],
                                d["normals"], d["frames"])
    st = tasks.stitch.fn(s.to_dict(), d["video_id"], wset, [list(w) for w in d["windows"]], prev["key"], d["frames"])
    return s, st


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
    tracks = [tasks.track_window.fn(settings, vid, tracks_set, i, w, frames) for i, w in enumerate(windows)]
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


# ---------------------------------------------------------------- scale: Dask cluster, S3 endpoint
def _stop(proc: subprocess.Popen, timeout: float = 20) -> None:
    """Stop a process this session started (terminate, then kill) and reap it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class DaskCluster:
    """A scheduler and workers started with Dask's own command line as separate processes
    (``dask scheduler``, ``dask worker --no-nanny``: a killed worker stays dead)."""

    def __init__(self, env: dict[str, str], logdir: Path):
        self.env, self.logdir = env, logdir
        self.port = _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.workers: list[subprocess.Popen] = []
        self.scheduler = self._spawn("scheduler", [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                                                   str(self.port), "--no-dashboard", "--no-show"])
        self._wait(lambda info: True, "the scheduler")

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        logf = open(self.logdir / f"{name}.log", "a")
        try:
            return subprocess.Popen(argv, env=self.env, stdout=logf, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL)
        finally:
            logf.close()

    def _wait(self, ready, what: str, timeout: float = 120):
        from distributed import Client

        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.scheduler.poll() is not None:
                raise RuntimeError(f"dask scheduler exited:\n{(self.logdir / 'scheduler.log').read_text()[-3000:]}")
            try:
                with Client(f"tcp://{self.address}", timeout=5) as c:
                    info = c.scheduler_info(n_workers=-1)
                if ready(info):
                    return info
            except OSError:
                pass
            time.sleep(0.5)
        raise RuntimeError(f"{what} did not come up in {timeout}s")

    def live_workers(self) -> list[subprocess.Popen]:
        return [w for w in self.workers if w.poll() is None]

    def ensure_workers(self, n: int) -> dict:
        """Start workers until ``n`` are alive; the scheduler's view of them."""
        while len(self.live_workers()) < n:
            i = len(self.workers)
            self.workers.append(self._spawn(f"worker{i}", [
                str(BIN / "dask"), "worker", f"tcp://{self.address}", "--nthreads", "1", "--no-nanny",
                "--no-dashboard", "--name", f"w{i}", "--local-directory", str(self.logdir / f"w{i}")]))
        return self._wait(lambda info: len(info["workers"]) >= n, f"{n} dask workers")

    def stop(self) -> None:
        for w in self.workers:
            _stop(w)
        _stop(self.scheduler)


@pytest.fixture(scope="session")
def dask_cluster(cli_env, tmp_path_factory):
    """A real Dask cluster on 127.0.0.1 (a ``dask scheduler`` process and 2 ``dask worker``
    processes, one thread each) whose workers report to the session's Prefect server."""
    env = {**cli_env, "DEPTHSYNC_THREADS": "1", "DEPTHSYNC_WORKER_THREADS": "1"}
    cluster = DaskCluster(env, tmp_path_factory.mktemp("dask-cluster"))
    try:
        cluster.ensure_workers(2)
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture(scope="session")
def s3_endpoint():
    """A real S3 HTTP endpoint on loopback (moto's standalone server in a thread, as s3fs's own
    tests use it), with dummy credentials; yields the environment a client needs."""
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=_free_port(), verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_ENDPOINT_URL": f"http://{host}:{port}"}
    try:
        yield env
    finally:
        server.stop()


def pytest_unconfigure(config):
    """The interpreter's teardown after the suite logs what it collects (an aiohttp session of s3fs left
    unclosed) through Prefect's console handler, whose stream, pytest's capture, is closed by then: a
    ``--- Logging error ---`` traceback. The command line's own teardown applies (issue 40, finding 14)."""
    from depthsync_flows.cli import shutdown

    shutdown.quiet_teardown()
