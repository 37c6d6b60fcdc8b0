"""Resuming a collection (issue 41, part 3): every finished video is answered from the store before
any flow or task run, whatever ``--batch`` says; Prefect starts only for the videos with work left,
and not at all when none has any. The answered rows are the run's rows (metrics included)."""
from __future__ import annotations

import json
import shutil
import socket

import pytest
from conftest import run_cli
from depthsync_flows import collection
from depthsync_storage import json_safe

#: 16 frames at 32x32, windows of 8 with overlap 2: 3 windows per video
ARGS = ["--window", "8", "--overlap", "2", "--resolution", "32x32", "--max-frames", "16", "--preset", "lite",
        "--set", "scale.lr_mode=contraction"]
#: what says how a row was obtained rather than what the video's result is
HOW = ("seconds", "worker", "attempts", "answered_from_store", "computed", "cached", "timings", "internals",
       "windows_reused")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _settings(store) -> dict:
    """The settings the command line builds from ``ARGS`` (so that its store is found again)."""
    from depthsync_flows.cli import build_parser
    from depthsync_flows.cli.common import build_settings

    args = build_parser().parse_args(["collection", "x", "--store", str(store), *ARGS])
    return build_settings(args, "depthsync.zarr").to_dict()


def _what(row: dict) -> dict:
    """The row's result as JSON: what it says of the video, and the keys of its windows."""
    out = {k: v for k, v in row.items() if k not in HOW}
    out["window_keys"] = row["internals"]["window_keys"]
    return json.loads(json.dumps(json_safe(out)))


@pytest.fixture(scope="module")
def finished(tmp_path_factory, scene_folder, cli_env):
    """Two clips and a corrupt mp4 through ``depthsync collection --batch 2``: the store, the
    inputs and the first run's rows by video."""
    root = tmp_path_factory.mktemp("resume")
    videos = root / "videos"
    videos.mkdir()
    for name in ("alpha", "beta", "gamma"):
        shutil.copytree(scene_folder, videos / name)
    (videos / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x13" * 4000)
    store = root / "store.zarr"
    inputs = [str(videos / n) for n in ("alpha", "beta", "broken.mp4")]
    r = run_cli(["collection", *inputs, "--store", str(store), *ARGS, "--batch", "2", "--json"], cli_env, timeout=400)
    assert r.returncode == 3, r.stderr[-3000:]
    rows = {row["video"]: row for row in json.loads(r.stdout)}
    assert rows["alpha"]["status"] == rows["beta"]["status"] == "completed", r.stderr[-3000:]
    assert rows["broken"]["status"] == "failed"
    return {"store": store, "videos": videos, "rows": rows}


def _no_prefect(monkeypatch):
    """Every way the collection reaches Prefect (its flow, a Dask task runner, a server for the
    workers) raises: a test that still passes started none of them."""
    def refuse(*_a, **_k):
        raise AssertionError("Prefect was started for a collection with no work left")

    monkeypatch.setattr(collection, "collection_flow", refuse)
    monkeypatch.setattr(collection, "make_task_runner", refuse)
    monkeypatch.setattr(collection, "api_for_workers", refuse)
    from prefect.server.api import server

    monkeypatch.setattr(server.SubprocessASGIServer, "start", refuse)


@pytest.mark.slow
@pytest.mark.parametrize("runner, batch", [("local", 0), ("local", 3), ("dask", 0), ("dask", 2)])
def test_a_finished_collection_is_answered_without_prefect(finished, monkeypatch, runner, batch):
    _no_prefect(monkeypatch)
    videos = finished["videos"]
    rows = collection.run([str(videos / "alpha"), str(videos / "beta")], _settings(finished["store"]),
                          runner=runner, batch=batch)
    assert [r["video"] for r in rows] == ["alpha", "beta"]
    for row in rows:
        first = finished["rows"][row["video"]]
        assert row["answered_from_store"] is True and row["status"] == "completed"
        assert row["computed"] == [] and sorted(row["cached"]) == sorted(first["computed"] + first["cached"])
        assert row["metrics"]["depth.abs_rel"] > 0
        assert _what(row) == _what(first)  # frames, windows, metrics, stitched path, keys: the run's
        assert row["attempts"] == 1 and row["worker"]["model_loads"] == 0
    table = collection.format_summary(rows).splitlines()
    assert table[0].split()[:4] == ["video", "frames", "windows", "status"]
    assert table[-1].startswith("answered from the store: 2 of 2 videos, ") and table[-1].endswith("; 0 run")


@pytest.mark.slow
def test_only_the_videos_with_work_left_reach_the_flow(finished, monkeypatch, prefect_harness):
    """A finished video, the corrupt one, a new one and another finished one, batched: the flow
    gets the corrupt and the new video only, under the ids the collection claimed; the rows keep
    the inputs' order, the corrupt video fails as before and the new one is computed."""
    videos = finished["videos"]
    calls = []
    flow = collection.collection_flow

    def spy(sources, settings, **kw):
        calls.append((list(sources), kw))
        return flow(sources, settings, **kw)

    monkeypatch.setattr(collection, "collection_flow", spy)
    inputs = [str(videos / n) for n in ("alpha", "broken.mp4", "gamma", "beta")]
    asked: list[str] = []  # the command line's memory bound is asked only of the videos with work left
    rows = collection.run(inputs, _settings(finished["store"]), runner="local", batch=2,
                          refuse=lambda source: asked.append(source))
    assert asked == [inputs[1], inputs[2]]
    assert [c[0] for c in calls] == [[inputs[1], inputs[2]]]
    assert calls[0][1]["ids"] == ["broken", "gamma"] and calls[0][1]["answer"] is False
    assert calls[0][1]["batch"] == 2
    by = {r["video"]: r for r in rows}
    assert [r["video"] for r in rows] == ["alpha", "broken", "gamma", "beta"]
    assert by["alpha"]["answered_from_store"] and by["beta"]["answered_from_store"]
    assert by["broken"]["status"] == "failed" and by["broken"]["error"] == finished["rows"]["broken"]["error"]
    assert not by["gamma"].get("answered_from_store") and by["gamma"]["status"] == "completed"
    assert "window" in by["gamma"]["computed"]
    assert collection.format_summary(rows).splitlines()[-1].startswith("answered from the store: 2 of 4 videos, ")


@pytest.mark.slow
def test_the_command_line_reruns_a_finished_collection_without_a_prefect_api(finished, cli_env):
    """``depthsync collection`` on the finished videos with ``PREFECT_API_URL`` naming a port where
    nothing listens: any flow run would fail to reach it; the rerun answers both and exits 0."""
    videos = finished["videos"]
    env = {**cli_env, "PREFECT_API_URL": f"http://127.0.0.1:{_free_port()}/api"}
    args = ["collection", str(videos / "alpha"), str(videos / "beta"), "--store", str(finished["store"]), *ARGS,
            "--batch", "2"]
    r = run_cli([*args, "--json"], env, timeout=200)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads(r.stdout)
    assert [row["video"] for row in rows] == ["alpha", "beta"] and all(row["answered_from_store"] for row in rows)
    assert [_what(row) for row in rows] == [_what(finished["rows"][n]) for n in ("alpha", "beta")]
    assert "answered from the store: 2 of 2 videos" in r.stderr
    table = run_cli(args, env, timeout=200)
    assert table.returncode == 0, table.stderr[-3000:]
    assert table.stdout.splitlines()[-1].startswith("answered from the store: 2 of 2 videos, ")


@pytest.mark.slow
def test_answering_a_finished_collection_imports_neither_prefect_nor_torch(finished):
    """A fresh process that answers every video from the store (``collection.run``, the command's path after its
    settings) never imports Prefect, torch or OpenCV, about 4 s of a fresh interpreter's start: its tasks are
    made on first use (``depthsync_flows.deferred``) and every module on the answer's path imports them only to
    compute. The rows are the first run's."""
    import subprocess
    import sys

    videos = finished["videos"]
    settings = json.dumps(_settings(finished["store"]))
    sources = json.dumps([str(videos / "alpha"), str(videos / "beta")])
    code = ("import json, sys\n"
            "from depthsync_flows import collection\n"
            f"rows = collection.run(json.loads({sources!r}), json.loads({settings!r}), batch=2)\n"
            "print(json.dumps({'rows': rows,\n"
            "                  'imported': [m for m in ('prefect', 'torch', 'cv2') if m in sys.modules]}))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=200,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.splitlines()[-1])
    assert [row["answered_from_store"] for row in got["rows"]] == [True, True]
    assert [_what(row) for row in got["rows"]] == [_what(finished["rows"][n]) for n in ("alpha", "beta")]
    assert got["imported"] == []


def test_an_unknown_runner_is_refused_before_the_store_is_read(tmp_path):
    """Also a collection with nothing left to run names a bad ``--runner`` (no store is opened)."""
    with pytest.raises(ValueError, match="runner 'spark': expected 'local', 'dask'"):
        collection.run([str(tmp_path / "clip")], {"store": str(tmp_path / "never.zarr")}, runner="spark")
    assert not (tmp_path / "never.zarr").exists()
