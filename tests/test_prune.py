"""``depthsync prune``: what each policy removes from a store made by two runs of the video flow's body
(plain task functions, no Prefect) on a 12-frame clip, that a rerun of the latest settings then computes
nothing, that a video in use is skipped, and that a delete stopped halfway leaves nothing that reads as
complete."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from depthsync_flows import cli
from depthsync_flows.prune import plan_video, prune
from depthsync_storage import DepthStore, layout


def _settings(store: str, preset: str) -> dict:
    from depthsync_flows.settings import RunSettings
    from depthsync_tasks.method.presets import get_preset

    cfg = get_preset(preset).override({"window.size": 8, "window.overlap": 2, "scale.lr_mode": "contraction"})
    return RunSettings(store=store, config=cfg.to_dict(), resolution=[32, 48]).to_dict()


def _run(clip: str, store: str, preset: str) -> dict:
    from depthsync_flows.video import run_video

    return run_video(clip, _settings(store, preset), plain=True)


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> dict:
    from depthsync_tasks.inputs.synthetic import render_scene

    d = tmp_path_factory.mktemp("prune")
    render_scene(seed=4, num_frames=12, height=32, width=48).write_folder(d / "clip")
    store = str(d / "s.zarr")
    older = _run(str(d / "clip"), store, "lite")
    latest = _run(str(d / "clip"), store, "baseline")
    return {"clip": str(d / "clip"), "store": store, "older": older, "latest": latest}


def _records(store: str) -> set[str]:
    """Every complete result path of the store's video."""
    s = DepthStore.open(store, mode="r")
    (vid,) = s.video_ids()
    from depthsync_flows.prune import _units

    return {path for _, path, rec in _units(s.video(vid)) if rec is not None}


@pytest.fixture
def store(made, tmp_path) -> str:
    """A copy of the two runs' store with two leftovers of stopped runs: a half-written window of the
    latest set and a stitched group created but never finished."""
    copy = str(tmp_path / "s.zarr")
    shutil.copytree(made["store"], copy)
    v = DepthStore.open(copy).video(made["latest"]["video"])
    wset = v.children(layout.WINDOWS)
    latest_set = v.record(made["latest"]["stitched"])["windows_set"]
    assert latest_set in wset and len(wset) == 2
    arr = v.create_array(f"{layout.WINDOWS}/{latest_set}/w009/values", (4, 8, 8), "float32", cache_key="k")
    arr[:2] = np.ones((2, 8, 8), np.float32)
    v.create_group(f"{layout.STITCHED}/deadbeefdeadbeef", cache_key="deadbeefdeadbeef")
    return copy


def test_incomplete_lists_then_removes_only_the_leftovers(made, store, capsys):
    complete = _records(store)
    vid = made["latest"]["video"]
    latest_set = DepthStore.open(store, mode="r").video(vid).record(made["latest"]["stitched"])["windows_set"]
    leftovers = {f"{layout.WINDOWS}/{latest_set}/w009", f"{layout.STITCHED}/deadbeefdeadbeef"}
    assert cli.main(["prune", store, "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert {r["path"] for r in plan["would_remove"]} == leftovers and plan["bytes"] > 0
    assert {r["why"] for r in plan["would_remove"]} == {"incomplete"}
    v = DepthStore.open(store, mode="r").video(vid)
    assert all(v.node(p) is not None for p in leftovers)  # a plan writes nothing
    assert cli.main(["prune", store, "--apply"]) == 0
    assert "removed 2 nodes" in capsys.readouterr().out
    v = DepthStore.open(store, mode="r").video(vid)
    assert all(v.node(p) is None for p in leftovers)
    assert _records(store) == complete  # every finished result is still there


def test_latest_keeps_what_the_latest_result_needs_and_a_rerun_computes_nothing(made, store, capsys):
    vid = made["latest"]["video"]
    older_stitched = made["older"]["stitched"]
    out = prune(store, "latest", apply=True)
    removed = {r["path"] for r in out["removed"]}
    v = DepthStore.open(store, mode="r").video(vid)
    assert older_stitched in removed and v.node(older_stitched) is None
    assert v.record(made["latest"]["stitched"]) is not None
    assert len(v.children(layout.WINDOWS)) == 1 and len(v.children(layout.METRICS)) == 1
    assert plan_video(v, "latest") == []  # nothing left to remove
    again = _run(made["clip"], store, "baseline")
    assert again["computed"] == [] and again["stitched"] == made["latest"]["stitched"]
    older = _run(made["clip"], store, "lite")  # the superseded settings recompute their windows
    assert older["computed"].count("window") == 2 and older["stitched"] == older_stitched


def test_a_video_in_use_is_skipped(made, store, capsys):
    s = DepthStore.open(store)
    with s.lock_video(made["latest"]["video"]):
        assert cli.main(["prune", store, "--apply"]) == 0
        captured = capsys.readouterr()
    assert (f"skipped video {made['latest']['video']!r}: video " in captured.err
            and "is in use by process" in captured.err)
    assert "removed 0 nodes" in captured.out
    assert len(prune(store)["would_remove"]) == 2  # still there


def test_a_delete_stopped_halfway_leaves_nothing_complete(made, store, monkeypatch):
    import zarr

    v = DepthStore.open(store).video(made["latest"]["video"])
    path = made["latest"]["stitched"]
    assert v.record(path) is not None

    def fails(self, key):
        raise OSError(5, "connection dropped")

    monkeypatch.setattr(zarr.Group, "__delitem__", fails)
    with pytest.raises(OSError):
        v.delete(path)
    assert v.node(path) is not None and v.record(path) is None  # still there, but absent to every reader
    assert v.record(f"{path}/depth") is None


def test_a_missing_store_is_an_error_and_is_not_created(tmp_path, capsys):
    assert cli.main(["prune", str(tmp_path / "none.zarr"), "--apply"]) == 2
    assert "no such folder" in capsys.readouterr().err and not (tmp_path / "none.zarr").exists()


def test_bad_policy():
    with pytest.raises(ValueError, match="prune policy 'all': expected one of incomplete, latest"):
        plan_video(None, "all")
