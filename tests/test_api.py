"""The Python entry point (``depthsync_flows.api``): the README's example verbatim, its results
equal to the in-memory loop's (``depthsync_tasks.method.video.run_windows``) on the same frames,
arrays as input, a store that answers a rerun, and one-line errors for bad input."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from depthsync_flows import api

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"window": 8, "overlap": 4}


@pytest.fixture(scope="module")
def scene():
    from depthsync_tasks.inputs.synthetic import render_scene

    return render_scene(seed=2, num_frames=16, height=64, width=64)


@pytest.fixture(scope="module")
def scene_dir(scene, tmp_path_factory):
    path = tmp_path_factory.mktemp("api") / "walk"
    scene.write_folder(path)
    return path


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readmes_python_example_runs_as_written(scene, tmp_path, monkeypatch):
    from depthsync_tasks.outputs.visualize import write_video

    monkeypatch.chdir(tmp_path)
    write_video(scene.rgb[:12], tmp_path / "clip.mp4", fps=10)
    names: dict = {}
    exec(compile(readme_example(), "README.md", "exec"), names)
    result, stored, again = names["result"], names["stored"], names["again"]
    assert result.depth.shape == (12, *result.depth.shape[1:]) and result.depth.dtype == np.float32
    assert np.isfinite(result.depth).all() and result.store is None and result.metrics == {}
    assert Path(stored.store) == tmp_path / "runs.zarr" and stored.summary["computed"] and stored.preset == "fast"
    np.testing.assert_array_equal(stored.depth, result.depth)  # the same tasks with and without a store
    assert again.path == stored.path and again.preset == "fast"
    np.testing.assert_array_equal(again.depth, stored.depth)
    rerun = api.run("clip.mp4", preset="fast", store="runs.zarr")
    assert rerun.summary["computed"] == [] and rerun.summary.get("answered_from_store")
    assert not list(tmp_path.glob("depthsync-api-*")), "the temporary store of a run without one is removed"


def test_a_run_equals_the_in_memory_loop_on_its_frames(scene_dir, tmp_path):
    """The store's stitched disparity is what ``run_windows`` gives on the decoded frames with the run's
    configuration and model: the flow's tasks and the in-memory loop run the same per-window function."""
    from depthsync_flows.tasks.store import stitch_decoded_path
    from depthsync_plugins import get_registry
    from depthsync_plugins.builtin import DEFAULT_MODEL
    from depthsync_storage import DepthStore, layout
    from depthsync_tasks.method.config import Config
    from depthsync_tasks.method.video import run_windows

    r = api.run(scene_dir, preset="baseline", store=tmp_path / "s.zarr", **SMALL)
    assert r.metrics["depth.abs_rel"] > 0 and r.intrinsics.shape == (3, 3) and r.frames == 16
    v = DepthStore.open(tmp_path / "s.zarr", mode="r").video(r.video)
    frames = v.read(stitch_decoded_path(v, r.path, layout.FRAMES))  # [T,H,W,3] uint8
    rgb = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
    cfg = Config.from_dict(json.loads(v.record(r.path)["config_json"]))
    model = get_registry().create("model", DEFAULT_MODEL)
    mem = run_windows(model, rgb, cfg, intrinsics=r.intrinsics)
    assert [list(w) for w in mem.windows] == [[0, 8], [4, 12], [8, 16]]
    np.testing.assert_allclose(mem.values.numpy(), r.disparity, rtol=0, atol=1e-6)


def test_frames_in_memory_are_one_video_of_a_store(scene, tmp_path):
    frames = np.ascontiguousarray(scene.rgb[:12])
    first = api.run(frames, preset="baseline", store=tmp_path / "s.zarr", name="walk", intrinsics=scene.intrinsics,
                    fps=10, resolution=(64, 64), **SMALL)
    assert first.video == "walk" and first.depth.shape == (12, 64, 64) and first.summary["computed"]
    np.testing.assert_allclose(first.intrinsics, scene.intrinsics, rtol=1e-6)
    again = api.run(frames, preset="baseline", store=tmp_path / "s.zarr", name="walk", intrinsics=scene.intrinsics,
                    fps=10, resolution=(64, 64), **SMALL)
    assert again.summary["computed"] == [] and again.video == "walk"
    np.testing.assert_array_equal(again.depth, first.depth)
    loose = api.run(frames, preset="baseline", intrinsics=scene.intrinsics, fps=10, resolution=(64, 64),
                    **SMALL)  # no store: the same result, nothing kept
    np.testing.assert_array_equal(loose.depth, first.depth)


def test_open_result_picks_the_preset_and_names_what_is_missing(scene_dir, tmp_path):
    store = tmp_path / "s.zarr"
    base = api.run(scene_dir, preset="baseline", store=store, **SMALL)
    post = api.run(scene_dir, preset="post-scale", store=store, **SMALL)
    assert api.open_result(store, "walk", preset="baseline").path == base.path
    assert api.open_result(store, "walk", preset="post-scale").path == post.path
    latest = api.open_result(store, "walk")
    assert latest.path == post.path and latest.metrics == post.metrics
    with pytest.raises(api.RunError, match="no finished result of preset 'paper'"):
        api.open_result(store, "walk", preset="paper")
    with pytest.raises(api.RunError, match="has no video 'other'"):
        api.open_result(store, "other")


@pytest.mark.parametrize("call, message", [
    (lambda d: api.run(d, preset="nosuch"), "unknown preset 'nosuch'"),
    (lambda d: api.run(d / "missing.mp4"), "does not exist"),
    (lambda d: api.run(np.zeros((4, 8, 8), np.uint8)), r"RGB frames \[T,H,W,3\] uint8, got uint8 \[4, 8, 8\]"),
    (lambda d: api.run(np.zeros((4, 8, 8, 3), np.float32)), "uint8, got float32"),
    (lambda d: api.run(d, intrinsics=np.eye(3)), "describe an array's frames"),
    (lambda d: api.run(d, config={"geometry.iters": -1}), "geometry.iters"),
])
def test_bad_input_is_one_error_naming_it(scene_dir, call, message):
    with pytest.raises(api.RunError, match=message):
        call(scene_dir)
