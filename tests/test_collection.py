"""Collections: input expansion, failures isolated per video, the summary, and parallel videos on a
local Dask cluster of 2 worker processes reporting to a real Prefect server."""
from __future__ import annotations

import json
import shutil
import urllib.request

import pytest
from conftest import run_cli
from depthsync_flows import collection


@pytest.fixture(scope="module")
def videos(tmp_path_factory, scene_folder):
    """Two readable sequences (the scene, twice under other names) and one corrupt mp4."""
    root = tmp_path_factory.mktemp("collection") / "videos"
    root.mkdir()
    shutil.copytree(scene_folder, root / "kitchen")
    shutil.copytree(scene_folder, root / "lounge")
    (root / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x13" * 4000)
    (root / "readme.txt").write_text("not an input")
    return root


def test_expand_inputs(videos, scene_folder):
    got = collection.expand_inputs([str(videos)])
    assert [p.rsplit("/", 1)[-1] for p in got] == ["broken.mp4", "kitchen", "lounge"]
    # a sequence folder is one input; globs expand; duplicates are dropped
    assert collection.expand_inputs([str(scene_folder), str(scene_folder)]) == [str(scene_folder)]
    assert [p.rsplit("/", 1)[-1] for p in collection.expand_inputs([str(videos / "*.mp4")])] == ["broken.mp4"]
    with pytest.raises(collection.CollectionInputError, match="does not exist"):
        collection.expand_inputs([str(videos / "nope")])


def test_summary_table_names_failures():
    rows = [
        {"video": "a", "source": "/x/a.mp4", "frames": 10, "windows": 2, "status": "completed", "seconds": 1.0,
         "metrics": {"depth.abs_rel": 0.1234, "depth.delta1": 0.9}, "error": ""},
        {"video": "b", "source": "/x/b.mp4", "frames": None, "windows": None, "status": "failed", "seconds": 0.1,
         "metrics": {}, "error": "/x/b.mp4: unreadable video; expected a video"},
        {"video": "c", "source": "/x/c", "frames": None, "windows": None, "status": "failed", "seconds": 0.1,
         "metrics": {}, "error": "RuntimeError: out of memory"},
    ]
    table = collection.format_summary(rows).splitlines()
    assert table[0].split() == ["video", "frames", "windows", "status", "seconds", "AbsRel", "d1", "error"]
    assert "0.1234" in table[1] and "0.9000" in table[1]
    assert table[2].endswith("/x/b.mp4: unreadable video; expected a video")  # named once
    assert table[3].endswith("/x/c: RuntimeError: out of memory")


def _flow_runs(api_url: str) -> list[dict]:
    req = urllib.request.Request(f"{api_url}/flow_runs/filter", data=json.dumps({"limit": 200}).encode(),
                                 headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


@pytest.mark.slow
def test_collection_on_dask_isolates_the_corrupt_video(videos, tmp_path, cli_env, prefect_server):
    store = tmp_path / "shared.zarr"
    args = ["collection", str(videos), "--store", str(store), "--runner", "dask", "--window", "8", "--overlap", "2",
            "--resolution", "32x32", "--max-frames", "16", "--preset", "lite", "--set", "scale.lr_mode=contraction",
            "--json"]
    r = run_cli(args, {**cli_env, "DEPTHSYNC_DASK_WORKERS": "2"}, timeout=400)
    assert r.returncode == 3, r.stderr[-3000:]
    rows = {row["video"]: row for row in json.loads(r.stdout)}
    assert set(rows) == {"broken", "kitchen", "lounge"}
    for name in ("kitchen", "lounge"):
        assert rows[name]["status"] == "completed" and rows[name]["frames"] == 16 and rows[name]["windows"] == 3
        assert rows[name]["metrics"]["depth.abs_rel"] > 0
    bad = rows["broken"]
    assert bad["status"] == "failed" and "broken.mp4" in bad["error"] and "expected a video" in bad["error"]
    last = [ln for ln in r.stderr.splitlines() if ln.startswith("depthsync: error:")]
    assert len(last) == 1 and "1 of 3 videos failed" in last[0] and "broken.mp4" in last[0]
    # every video ran as its own flow run on the workers, reported to the session's server
    runs = {fr["name"]: fr["state_type"] for fr in _flow_runs(prefect_server)}
    assert runs.get("video-kitchen") == "COMPLETED" and runs.get("video-lounge") == "COMPLETED"
    assert runs.get("video-broken") == "FAILED"
    # the table without --json
    table = run_cli([a for a in args if a != "--json"], cli_env, timeout=400)
    assert table.returncode == 3
    lines = table.stdout.splitlines()
    assert lines[0].split()[:4] == ["video", "frames", "windows", "status"]
    broken = [ln for ln in lines if ln.startswith("broken")]
    assert broken and "failed" in broken[0] and "broken.mp4" in broken[0]
