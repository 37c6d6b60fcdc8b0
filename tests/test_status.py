"""``depthsync status``: each video's state read from the completion records and the video's lock,
on a store made by the video flow's body (plain task functions, no Prefect) on a 12-frame clip."""
from __future__ import annotations

import json
import os

import pytest
from depthsync_flows import cli
from depthsync_storage import DepthStore, layout


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[str, dict]:
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.video import run_video
    from depthsync_tasks.inputs.synthetic import render_scene
    from depthsync_tasks.method.presets import get_preset

    d = tmp_path_factory.mktemp("status")
    render_scene(seed=3, num_frames=12, height=32, width=48).write_folder(d / "clip")
    store = str(d / "s.zarr")
    cfg = get_preset("lite").override({"window.size": 8, "window.overlap": 2, "scale.lr_mode": "contraction"})
    r = run_video(str(d / "clip"), RunSettings(store=store, config=cfg.to_dict(), resolution=[32, 48]).to_dict(),
                  plain=True)
    return store, r


def _status(capsys, *argv: str) -> list[dict]:
    assert cli.main(["status", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_a_finished_video(finished, capsys):
    store, r = finished
    (row,) = _status(capsys, store)
    assert row["video"] == r["video"] and row["state"] == "finished" and row["holder"] is None
    assert list(row["decodes"].values()) == [12]
    (ws,) = row["window_sets"]
    assert (ws["complete"], ws["planned"], ws["frames_done"], ws["preset"]) == (2, 2, 12, "lite")
    assert row["stitched"] == [r["stitched"].split("/")[-1]] and len(row["metrics"]) == 1
    assert cli.main(["status", store]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith(r["video"] + " "))
    assert line.split()[:5] == [r["video"], "finished", "12", "2/2", "1"] and "1 finished of 1 videos." in out


def test_writing_partial_and_claimed(finished, capsys, tmp_path):
    import shutil

    store, r = finished
    copy = str(tmp_path / "copy.zarr")
    shutil.copytree(store, copy)
    s = DepthStore.open(copy)
    v = s.video(r["video"])
    # a run stopped after its first window: the second window, the stitch and the metrics not done
    for path in (f"{layout.WINDOWS}/{v.children(layout.WINDOWS)[0]}/w001", r["stitched"],
                 f"{layout.METRICS}/{v.children(layout.METRICS)[0]}"):
        v.invalidate(path)
    (row,) = _status(capsys, copy)
    assert row["state"] == "partial" and row["stitched"] == [] and row["metrics"] == []
    assert (row["window_sets"][0]["complete"], row["window_sets"][0]["planned"]) == (1, 2)
    with s.lock_video(r["video"]):  # a run holds it now
        (row,) = _status(capsys, copy)
        assert row["state"] == "writing" and row["holder"]["pid"] == os.getpid()
        assert cli.main(["status", copy]) == 0
        assert f"writing: process {os.getpid()} on " in capsys.readouterr().out
    s.claim_video("other.mp4", "/data/other.mp4")
    rows = {row["video"]: row["state"] for row in _status(capsys, copy)}
    assert rows == {r["video"]: "partial", "other": "claimed"}
    assert [row["state"] for row in _status(capsys, copy, "--video", "other")] == ["claimed"]
