"""Two runs of one input into one store (issue 15): they exclude each other through the video's
lock, the store stays consistent (no completion record outlives its data), a rerun computes
nothing, and a damaged result is recomputed alone.

The runs are worker processes (``spawn``) calling the video flow's body with the tasks' plain
functions (``run_video(..., plain=True)``: the same code and store writes as the flow, no
Prefect), on a 12-frame 32x48 clip with windows of 8 (overlap 2): two windows, the paper preset
with few guidance iterations (the protocol under test, not the method, sets the pace).
"""
from __future__ import annotations

import multiprocessing
import os
import random
import time
from pathlib import Path

import numpy as np
import pytest
import zarr
from depthsync_storage import DepthStore, layout
from conftest import decoded

FRAMES, HEIGHT, WIDTH, WINDOW, OVERLAP = 12, 32, 48, 8, 2
NUM_WINDOWS = 2  # (0, 8) (6, 12)
TRIALS = 6


def _settings(store: str | os.PathLike) -> dict:
    from depthsync_flows.settings import RunSettings

    from depthsync_tasks.method.presets import get_preset

    cfg = get_preset("paper").override(
        {"window.size": WINDOW, "window.overlap": OVERLAP, "scale.lr_mode": "contraction", "geometry.iters": 4,
         "scale.max_iters": 50})
    return RunSettings(store=os.path.abspath(os.fspath(store)), config=cfg.to_dict(),
                       resolution=[HEIGHT, WIDTH]).to_dict()


def _run(source: str, store: str, delay: float = 0.0) -> dict:
    """One run of the video flow's body in this (worker) process; the summary of its result."""
    import torch

    torch.set_num_threads(1)
    from depthsync_flows.video import run_video

    time.sleep(delay)
    t0 = time.time()
    r = run_video(source, _settings(store), plain=True)
    return {"video": r["video"], "computed": r["computed"], "cached": r["cached"], "stitched": r["stitched"],
            "start": t0, "end": time.time(), "pid": os.getpid()}


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> str:
    from depthsync_tasks.inputs.synthetic import render_scene

    path = tmp_path_factory.mktemp("clip") / "clip"
    render_scene(seed=1, num_frames=FRAMES, height=HEIGHT, width=WIDTH).write_folder(path)
    return str(path)


@pytest.fixture(scope="module")
def pool():
    """Two worker processes, kept for the whole module (each loads torch and the models once)."""
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(2) as p:
        yield p


def inconsistent_records(store: str) -> list[str]:
    """Every node whose attributes say ``complete: true`` but whose record the store's metadata
    does not bear out (an array it names is absent or of another size), as ``video/path``."""
    bad = []
    s = DepthStore.open(store, mode="r")
    for vid in s.video_ids():
        v = s.video(vid)

        def walk(group: zarr.Group, prefix: str) -> None:
            for name, node in group.members():
                path = f"{prefix}{name}"
                if node.attrs.get("complete") is True and v.record(path) is None:
                    bad.append(f"{vid}/{path}")
                if isinstance(node, zarr.Group):
                    walk(node, path + "/")

        walk(v.group, "")
    return bad


def _stitched(store: str, video: str, path: str) -> dict[str, np.ndarray]:
    v = DepthStore.open(store, mode="r").video(video)
    return {name: v.read(f"{path}/{name}") for name in ("disparity", "depth")}


@pytest.mark.slow
def test_two_runs_of_one_input_at_once_repeatedly(clip, pool, tmp_path):
    single_store = str(tmp_path / "single.zarr")
    single = pool.apply(_run, (clip, single_store))
    assert single["computed"].count("window") == NUM_WINDOWS
    reference = _stitched(single_store, single["video"], single["stitched"])
    rng = random.Random(15)
    for trial in range(TRIALS):
        store = str(tmp_path / f"trial{trial}.zarr")
        delay = rng.uniform(0.0, 0.5)
        a = pool.apply_async(_run, (clip, store))
        b = pool.apply_async(_run, (clip, store, delay))
        ra, rb = a.get(timeout=300), b.get(timeout=300)
        what = f"trial {trial} (second run {delay:.2f}s after the first): {ra} / {rb}"
        assert ra["pid"] != rb["pid"], what  # really two processes
        assert ra["video"] == rb["video"] == single["video"], what
        assert DepthStore.open(store, mode="r").video_ids() == [single["video"]], what
        # one run computed everything, the other waited for it and computed nothing
        assert sorted([ra["computed"] == [], rb["computed"] == []]) == [False, True], what
        assert max(ra["computed"], rb["computed"], key=len).count("window") == NUM_WINDOWS, what
        assert inconsistent_records(store) == [], what
        third = pool.apply(_run, (clip, store))
        assert third["computed"] == [], f"{what}; third run computed {third['computed']}"
        assert ra["stitched"] == rb["stitched"] == third["stitched"] == single["stitched"], what
        got = _stitched(store, ra["video"], ra["stitched"])
        for name in reference:
            np.testing.assert_array_equal(got[name], reference[name], err_msg=f"{what}: stitched {name}")


def _open_at(store: str, at: float) -> str:
    """Open (create) ``store`` in this worker at wall-clock time ``at``; "ok" or the error's text."""
    while time.time() < at:
        pass
    try:
        DepthStore.open(store)
        return "ok"
    except Exception as exc:  # the test reports what went wrong in which trial
        return f"{type(exc).__name__}: {exc}"


def test_two_processes_create_one_new_store_at_once(pool, tmp_path):
    """Both runs of a new store open it, whichever creates it: without the creation lock, one in
    about twenty simultaneous opens failed with zarr's "A group exists in store"."""
    pool.starmap(_open_at, [(str(tmp_path / f"warm{i}.zarr"), 0.0) for i in range(2)])  # imports done
    for trial in range(30):
        store = str(tmp_path / f"new{trial}.zarr")
        got = pool.starmap(_open_at, [(store, time.time() + 0.1)] * 2)
        assert got == ["ok", "ok"], f"trial {trial}: {got}"
        root = zarr.open_group(store, mode="r")
        assert root.attrs["layout_version"] == layout.LAYOUT_VERSION, f"trial {trial}"


def test_a_group_created_between_check_and_create_is_opened(tmp_path, monkeypatch):
    """Stores without a lock (fsspec URLs): zarr's mode "a" raises when another writer created the
    group after its check; the open falls back to the group that is there."""
    import depthsync_storage.store as store_mod

    real = zarr.open_group
    calls = []

    def racing(*args, **kwargs):
        calls.append(kwargs.get("mode"))
        if kwargs.get("mode") == "a" and calls.count("a") == 1:
            real(*args, **kwargs)  # "the other writer" creates it ...
            raise zarr.errors.ContainsGroupError("A group exists in store")  # ... as zarr saw it
        return real(*args, **kwargs)

    monkeypatch.setattr(store_mod.zarr, "open_group", racing)
    monkeypatch.setattr(store_mod, "is_local", lambda url: False)  # take the path without a lock
    s = DepthStore.open(str(tmp_path / "raced.zarr"))
    assert calls == ["r+", "a", "r+"]  # the look for a finished store (absent), the raced create, the fallback
    assert s.root.attrs["layout_version"] == layout.LAYOUT_VERSION


@pytest.fixture(scope="module")
def other_clip(tmp_path_factory) -> str:
    from depthsync_tasks.inputs.synthetic import render_scene

    path = tmp_path_factory.mktemp("other") / "other"
    render_scene(seed=2, num_frames=FRAMES, height=HEIGHT, width=WIDTH).write_folder(path)
    return str(path)


@pytest.mark.slow
def test_two_different_inputs_into_one_store_at_once(clip, other_clip, pool, tmp_path):
    """Different videos hold different locks: both runs compute at the same time, both finish,
    the store is consistent and each result equals its own single run's."""
    refs = {}
    for source in (clip, other_clip):
        store = str(tmp_path / f"single-{Path(source).name}.zarr")
        r = pool.apply(_run, (source, store))
        refs[source] = (r, _stitched(store, r["video"], r["stitched"]))
    store = str(tmp_path / "both.zarr")
    a = pool.apply_async(_run, (clip, store))
    b = pool.apply_async(_run, (other_clip, store, 0.2))
    ra, rb = a.get(timeout=300), b.get(timeout=300)
    assert ra["video"] != rb["video"] and sorted(DepthStore.open(store, mode="r").video_ids()) == sorted(
        [ra["video"], rb["video"]])
    assert ra["computed"].count("window") == rb["computed"].count("window") == NUM_WINDOWS
    assert ra["start"] < rb["end"] and rb["start"] < ra["end"]  # they overlapped in time
    assert inconsistent_records(store) == []
    for r, source in ((ra, clip), (rb, other_clip)):
        single, reference = refs[source]
        assert r["stitched"] == single["stitched"]
        got = _stitched(store, r["video"], r["stitched"])
        for name in reference:
            np.testing.assert_array_equal(got[name], reference[name], err_msg=f"{source}: stitched {name}")


def test_rerun_reuses_a_bare_group_left_by_a_crash(clip, pool, tmp_path):
    store = str(tmp_path / "crashed.zarr")
    DepthStore.open(store)
    # the crash state: the video's group was created, the process died before its attributes
    zarr.open_group(store, mode="a").create_group("clip")
    r = pool.apply(_run, (clip, store))
    assert r["video"] == "clip"
    s = DepthStore.open(store, mode="r")
    assert s.video_ids() == ["clip"]
    assert sorted(name for name, _ in s.root.members()) == ["clip"]  # nothing written under a suffixed name
    assert s.video("clip").attrs["source"] == clip
    assert s.video("clip").record(f"{decoded(s.video('clip'))}/{layout.FRAMES}") is not None


def _damage(store: str, video: str, path: str) -> None:
    Path(store, video, path, "zarr.json").unlink()


def test_a_damaged_result_is_recomputed_alone(clip, pool, tmp_path):
    store = str(tmp_path / "damaged.zarr")
    first = pool.apply(_run, (clip, store))
    vid = first["video"]
    v = DepthStore.open(store, mode="r").video(vid)
    wset = v.children(layout.WINDOWS)[0]
    tset = v.children(layout.TRACKS)[0]
    w1 = f"{layout.WINDOWS}/{wset}/{layout.window_name(1)}"
    before = {name: v.read(f"{w1}/{name}") for name in ("latents", "values")}
    stitched_before = _stitched(store, vid, first["stitched"])
    cases = [
        (f"{w1}/latents", ["window"]),  # the second window only (its key and so the stitch's are unchanged)
        (f"{layout.TRACKS}/{tset}/{layout.window_name(0)}/points", ["tracks"]),
        (f"{decoded(v)}/{layout.INTRINSICS}", ["decode"]),  # written by the decode task: the frames' record requires it
        (f"{first['stitched']}/depth", ["stitch"]),
    ]
    for damaged, expected in cases:
        _damage(store, vid, damaged)
        assert inconsistent_records(store) != [], f"deleting {damaged}/zarr.json left every record intact"
        r = pool.apply(_run, (clip, store))
        assert r["computed"] == expected, f"after deleting {damaged}/zarr.json: computed {r['computed']}"
        assert inconsistent_records(store) == [], damaged
        assert r["stitched"] == first["stitched"], damaged
    v = DepthStore.open(store, mode="r").video(vid)
    for name, arr in before.items():  # the recomputed window equals the first bit for bit
        np.testing.assert_array_equal(v.read(f"{w1}/{name}"), arr, err_msg=name)
    got = _stitched(store, vid, first["stitched"])
    for name, arr in stitched_before.items():
        np.testing.assert_array_equal(got[name], arr, err_msg=name)
    assert pool.apply(_run, (clip, store))["computed"] == []


@pytest.mark.slow
def test_cli_second_run_stops_or_waits_with_one_line(clip, tmp_path):
    """A ``depthsync run`` of an input another process is writing: with ``DEPTHSYNC_LOCK_TIMEOUT=0``
    it stops at once with one line naming the video, the process and since when; with a timeout it
    logs "waiting for process N" first. (The lock is held here, as a run in progress holds it.)"""
    import subprocess
    import sys

    store = str(tmp_path / "busy.zarr")
    s = DepthStore.open(store)
    vid = s.claim_video("clip", clip)
    args = [str(Path(sys.executable).parent / "depthsync"), "run", clip, "--store", store, "--window", str(WINDOW),
            "--overlap", str(OVERLAP), "--resolution", f"{HEIGHT}x{WIDTH}", "--set", "scale.lr_mode=contraction"]
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "DO_NOT_TRACK": "1"}
    env.pop("PREFECT_API_URL", None)
    with s.lock_video(vid):
        now = subprocess.run(args, env={**env, "DEPTHSYNC_LOCK_TIMEOUT": "0"}, capture_output=True, text=True,
                             timeout=300, stdin=subprocess.DEVNULL)
        waited = subprocess.run(args, env={**env, "DEPTHSYNC_LOCK_TIMEOUT": "1"}, capture_output=True, text=True,
                                timeout=300, stdin=subprocess.DEVNULL)
    assert now.returncode == 2, now.stderr[-3000:]
    errors = [line for line in now.stderr.splitlines() if line.startswith("depthsync: error:")]
    assert len(errors) == 1 and "Traceback" not in now.stderr, now.stderr[-3000:]
    assert f"depthsync: error: video {vid!r} in store {store!r} is in use by process {os.getpid()} since " in errors[0]
    assert waited.returncode == 2, waited.stderr[-3000:]
    assert f"video {vid}: waiting for process {os.getpid()}" in waited.stderr
    assert f"is in use by process {os.getpid()} since" in waited.stderr.splitlines()[-1]
    assert DepthStore.open(store, mode="r").video(vid).children(layout.DECODED) == []  # nothing was written
