"""The benchmark flow: every preset end to end through the video flow, cached per preset; the
shorter lengths answered from prefixes of the longest run equal direct runs of that length; the
report is written."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SMALL, small_settings
from depthsync_flows import benchmark as B
from depthsync_flows.report import ablation_table, findings, length_table, scale_spread, write_report
from depthsync_storage import DepthStore

from depthsync_tasks.method.presets import presets

pytestmark = pytest.mark.slow


def test_prefix_lengths():
    assert B.prefix_lengths([20, 28, 100], 24, 12, 4) == [20, 24]
    assert B.prefix_lengths([150, 210, 450], 600, 90, 30) == [150, 210, 450, 600]
    with pytest.raises(ValueError, match="151 frames is not a prefix.*90 \\+ k\\*60"):
        B.prefix_lengths([151], 600, 90, 30)


def test_scale_spread():
    assert scale_spread([1.0, 1.0, 1.0]) == 0.0
    assert scale_spread([0.5, 1.5]) == pytest.approx(0.5)
    assert scale_spread([1.0, None]) is None


@pytest.fixture(scope="module")
def bench(prefect_harness, scene_folder, tmp_path_factory):
    store = tmp_path_factory.mktemp("bench") / "store.zarr"
    base = small_settings(store)
    configs = {name: cfg.override({"window.size": SMALL["window"], "window.overlap": SMALL["overlap"],
                                   "scale.lr_mode": "contraction", "geometry.iters": 10}).to_dict()
               for name, cfg in presets().items()}
    ds = [{"name": "room", "path": str(scene_folder), "max_frames": SMALL["frames"]}]
    # tracked-cameras runs with its own tracker (the command line gives it PRESET_RUN_SETTINGS' DIS)
    own = {"tracked-cameras": {"tracker": {"kind": "tracker", "name": "dis", "options": {"grid_spacing": 4}}}}
    results, visuals = B.benchmark_flow(ds, configs, [20], base.to_dict(), own)
    return {"results": results, "visuals": visuals, "configs": configs, "ds": ds, "base": base, "store": str(store),
            "own": own}


def test_a_preset_runs_with_its_own_tracker(bench):
    import glob

    d = bench["results"]["datasets"]["room"]["presets"]
    assert d["tracked-cameras"]["run_settings"] == bench["own"]["tracked-cameras"]
    assert "run_settings" not in d["paper"]
    names = set()
    for rec in glob.glob(f"{bench['store']}/*/tracks/*/w000/zarr.json"):
        names.add(json.load(open(rec))["attributes"]["plugins"]["tracker"]["name"])
    assert names == {"lk", "dis"}


def test_results_record_the_processing_resolution_each_dataset_ran_at(bench):
    assert bench["results"]["datasets"]["room"]["resolution"] == [SMALL["height"], SMALL["width"]]


def test_every_preset_runs_through_the_video_flow(bench):
    d = bench["results"]["datasets"]["room"]
    assert d["lengths"] == [20, 24]
    assert list(d["presets"]) == list(presets())
    for name, entry in d["presets"].items():
        assert entry["cost"]["cached"] is False, name
        for L, n in (("20", 2), ("24", 3)):
            cell = entry["lengths"][L]
            assert cell["windows"] == n and 0 < cell["abs_rel"] < 10 and 0 <= cell["delta1"] <= 1, (name, cell)
            assert len(cell["window_scales"]) == n
    # the guidance presets leave a trace of their work in the timings
    t = {name: e["cost"]["timing"] for name, e in d["presets"].items()}
    assert t["baseline"]["scale_guidance"] == 0 and t["scale"]["scale_guidance"] > 0
    assert t["geometry"]["geometry_guidance"] > 0 and t["post-both"]["post"] > 0


def test_rerun_recomputes_nothing(bench):
    results, _ = B.benchmark_flow(bench["ds"], bench["configs"], [20], bench["base"].to_dict(), bench["own"])
    for name, entry in results["datasets"]["room"]["presets"].items():
        assert entry["cost"]["cached"] is True, name
        assert entry["lengths"] == bench["results"]["datasets"]["room"]["presets"][name]["lengths"]


def test_prefix_equals_a_direct_run_of_that_length(bench, scene_folder):
    """The 20-frame cell of the benchmark equals a run of the video flow with --max-frames 20."""
    from depthsync_flows.settings import RunSettings
    from depthsync_flows.video import video_flow

    cfg = bench["configs"]["paper"]
    s = RunSettings.from_dict({**bench["base"].to_dict(), "config": cfg, "max_frames": 20})
    s.store = bench["store"].replace("store.zarr", "direct.zarr")
    direct = video_flow(str(scene_folder), s.to_dict(), name="direct")
    cell = bench["results"]["datasets"]["room"]["presets"]["paper"]["lengths"]["20"]
    assert direct["windows"] == 2
    assert direct["metrics"]["depth.abs_rel"] == pytest.approx(cell["abs_rel"], rel=1e-6)
    assert direct["metrics"]["depth.delta1"] == pytest.approx(cell["delta1"], rel=1e-6)
    # and the arrays themselves: the prefix stitch in the benchmark store equals the direct one
    vd = DepthStore.open(s.store).video(direct["video"])
    a = vd.read(f"{direct['stitched']}/disparity")
    vb = DepthStore.open(bench["store"]).video(direct["video"])
    prefix = [k for k in vb.children("stitched") if vb.shape(f"stitched/{k}/disparity")[0] == 20]
    matches = [k for k in prefix if np.array_equal(vb.read(f"stitched/{k}/disparity"), a)]
    assert matches, "no 20-frame stitch in the benchmark store equals the direct run"


def test_report(bench, tmp_path):
    res = dict(bench["results"], command="depthsync benchmark (test)")
    res["findings"] = findings(res, "room", 24)
    path = write_report(res, str(tmp_path), bench["visuals"])
    text = open(path).read()
    assert "| 20 | 2 | baseline |" in text and "post-both" in text
    assert "### Presets at 24 frames" in text and "peak RSS" in text
    for png in ("room_lengths.png", "room_window_scales.png", "room_time_slice.png", "room_errors.png"):
        assert (tmp_path / png).stat().st_size > 1000, png
    assert json.loads((tmp_path / "results.json").read_text())["datasets"]["room"]["lengths"] == [20, 24]
    assert any("`paper` AbsRel" in f for f in res["findings"])
    assert length_table(res, "room").count("\n") == 1 + 2 * len(presets())
    assert ablation_table(res, "room", 24).count("\n") == 1 + len(presets())


def test_eval_json_gives_the_reports_figures(bench, capsys):
    """`depthsync eval STORE --json` on the benchmark's store shows the numbers of the report."""
    from depthsync_flows import cli

    assert cli.main(["eval", bench["store"], "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    d = bench["results"]["datasets"]["room"]["presets"]
    for name, entry in d.items():
        for L, cell in entry["lengths"].items():
            match = [r for r in rows if r["preset"] == name and r["frames"] == int(L)]
            assert match, (name, L)
            assert match[0]["metrics"]["depth.abs_rel"] == cell["abs_rel"]
            assert match[0]["metrics"]["depth.delta1"] == cell["delta1"]
            assert match[0]["metrics"].get("video.mfc.mfc") == cell["mfc"]


def test_report_names_the_weights_that_ran(tmp_path):
    """The report's model line follows a ``weights`` option (version digest and option), not the
    registered default."""
    from depthsync_flows.cli.benchmark import _version
    from depthsync_plugins.builtin.small import small_version

    other = tmp_path / "other.safetensors"
    other.write_bytes(b"other weights")  # the version is the file's digest; its content is not read
    assert _version("model", "depthsync-small") == small_version()
    walk = _version("model", "depthsync-small", {"weights": str(other)})
    assert walk == f"{small_version(other)} (weights={other})"
    assert small_version(other) != small_version()
