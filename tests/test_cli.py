"""The command line: bad input gives one line naming it (no traceback, non-zero exit, before any
flow starts); plugins, presets, eval; the demo's cached second run recomputes nothing."""
from __future__ import annotations

import json
import time

import pytest
from conftest import run_cli
from depthsync_flows import cli


def _err_line(capsys) -> str:
    out = capsys.readouterr()
    lines = [ln for ln in out.err.splitlines() if ln.strip()]
    assert len(lines) == 1, out.err
    assert "Traceback" not in out.err and "Traceback" not in out.out
    return lines[0]


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "empty.mp4").write_bytes(b"")
    (d / "corrupt.mp4").write_bytes(b"\x00\x01garbage" * 500)
    (d / "noframes").mkdir()
    (d / "noframes" / "notes.txt").write_text("no images here")
    (d / "cfg.json").write_text("{ not json")
    (d / "cfg_badkey.toml").write_text("[window]\nsise = 3\n")
    (d / "a_file").write_text("x")
    return d


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["run", "{d}/missing.mp4"], ["missing.mp4", "does not exist", "expected"]),
        (["run", "{d}/empty.mp4"], ["empty.mp4", "expected"]),
        (["run", "{d}/corrupt.mp4"], ["corrupt.mp4", "expected"]),
        (["run", "{d}/noframes"], ["noframes", "expected"]),
        (["run", "{scene}", "--model", "nosuchmodel"], ["--model 'nosuchmodel'", "expected one of", "toy-svd"]),
        (["run", "{scene}", "--tracker", "nosuch"], ["--tracker 'nosuch'", "expected one of", "lk"]),
        (["run", "{scene}", "--normals", "nosuch"], ["--normals 'nosuch'", "expected one of", "none"]),
        (["run", "{scene}", "--preset", "nosuch"], ["--preset", "'nosuch'", "expected one of", "paper"]),
        (["run", "{scene}", "--resolution", "64by64"], ["--resolution '64by64'", "expected HxW"]),
        (["run", "{scene}", "--stride", "0"], ["--stride '0'", "expected an integer >= 1"]),
        (["run", "{scene}", "--max-frames", "many"], ["--max-frames 'many'", "expected an integer"]),
        (["run", "{scene}", "--window", "8", "--overlap", "8"], ["--overlap 8", "window size 8"]),
        (["run", "{scene}", "--set", "window.sise=3"], ["window.sise", "unknown configuration key"]),
        (["run", "{scene}", "--set", "window.size=big"], ["window.size", "expects int"]),
        (["run", "{scene}", "--set", "nonsense"], ["--set 'nonsense'", "KEY=VALUE"]),
        (["run", "{scene}", "--tracker-option", "bogus=1"], ["tracker 'lk' rejected its options", "bogus"]),
        (["run", "{scene}", "--config", "{d}/cfg.json"], ["cfg.json", "not valid JSON"]),
        (["run", "{scene}", "--config", "{d}/cfg_badkey.toml"], ["cfg_badkey.toml", "window.sise"]),
        (["run", "{scene}", "--config", "{d}/none.json"], ["none.json", "no such file"]),
        (["run", "{scene}", "--store", "{d}/a_file"], ["a_file", "is a file"]),
        (["run", "{scene}", "--runner", "spark"], ["--runner 'spark'", "expected local, dask"]),
        (["collection", "{d}/nothing*.mp4"], ["nothing*.mp4", "matches no file"]),
        (["collection", "{d}/noframes"], ["noframes", "holds no frames"]),
        (["eval", "{d}/missing.zarr"], ["missing.zarr", "no such folder"]),
        (["run"], ["input"]),
        (["frobnicate"], ["frobnicate"]),
    ],
)
def test_bad_input_is_one_line_naming_it(argv, expected, bad_inputs, scene_folder, tmp_path, capsys):
    argv = [a.format(d=bad_inputs, scene=scene_folder) for a in argv]
    if argv[0] == "run" and "--store" not in argv and len(argv) > 1:
        argv += ["--store", str(tmp_path / "s.zarr")]
    t0 = time.perf_counter()
    rc = cli.main(argv)
    line = _err_line(capsys)
    assert rc == cli.EXIT_INPUT
    assert line.startswith("depthsync: error: ")
    for text in expected:
        assert text in line, line
    assert time.perf_counter() - t0 < 30  # checked before any flow starts


def test_bad_model_option_is_checked_before_the_flow(scene_folder, tmp_path, capsys):
    rc = cli.main(["run", str(scene_folder), "--store", str(tmp_path / "s.zarr"), "--model-option", "nosuch=1"])
    line = _err_line(capsys)
    from depthsync_plugins.builtin import DEFAULT_MODEL

    assert rc == cli.EXIT_INPUT and f"base model '{DEFAULT_MODEL}' rejected its options" in line and "nosuch" in line


def test_internal_errors_are_one_line_with_a_hint(monkeypatch, capsys):
    def boom(args):
        raise RuntimeError("something broke\nover two lines")

    monkeypatch.setitem(cli.COMMANDS, "presets", boom)
    assert cli.main(["presets"]) == cli.EXIT_INTERNAL
    line = _err_line(capsys)
    assert "internal error: RuntimeError: something broke over two lines" in line
    assert "run with --debug for the traceback" in line
    with pytest.raises(RuntimeError):
        cli.main(["presets", "--debug"])


def test_subprocess_bad_input_has_no_traceback(tmp_path, cli_env):
    t0 = time.perf_counter()
    r = run_cli(["run", str(tmp_path / "nope.mp4"), "--store", str(tmp_path / "s.zarr")], cli_env, timeout=60)
    assert r.returncode == cli.EXIT_INPUT
    assert r.stderr.strip().splitlines() == [
        f"depthsync: error: input '{tmp_path / 'nope.mp4'}' does not exist; expected a video file or a folder of frames"
    ]
    assert time.perf_counter() - t0 < 30
    r = run_cli(["collection", str(tmp_path / "x"), "--tracker", "nosuch"], cli_env, timeout=60)
    assert r.returncode == cli.EXIT_INPUT and len(r.stderr.strip().splitlines()) == 1
    assert "--tracker 'nosuch'" in r.stderr and "Traceback" not in r.stderr


def test_plugins_and_presets(capsys):
    assert cli.main(["plugins", "--json"]) == 0
    entries = json.loads(capsys.readouterr().out)
    kinds = {(e["kind"], e["name"]) for e in entries}
    assert {("model", "toy-svd"), ("tracker", "lk"), ("tracker", "dis"), ("normals", "none")} <= kinds
    assert all(e["version"] and e["package"] for e in entries)
    assert cli.main(["plugins"]) == 0
    table = capsys.readouterr().out
    assert table.splitlines()[0].split()[:4] == ["kind", "name", "version", "package"]
    assert cli.main(["presets", "--json"]) == 0
    presets = json.loads(capsys.readouterr().out)
    assert {"paper", "baseline", "lite"} <= set(presets) and presets["paper"]["config"]["window"]["size"] == 90
    assert cli.main(["presets"]) == 0
    assert "paper" in capsys.readouterr().out


def test_train_is_delegated(capsys, monkeypatch):
    import sys
    import types

    seen = {}
    fake = types.ModuleType("depthsync_flows.cli.train")
    fake.main = lambda argv: seen.setdefault("argv", argv) and 0
    monkeypatch.setitem(sys.modules, "depthsync_flows.cli.train", fake)
    assert cli.main(["train", "--steps", "3", "--help"]) == 0
    assert seen["argv"] == ["--steps", "3", "--help"]


def test_parse_helpers():
    assert cli.parse_resolution("448x640") == [448, 640]
    assert cli.parse_resolution("640") == [None, 640]
    assert cli.parse_pairs(["a=1", "b=x", "c=[1, 2]", "d=true"], "--x") == {"a": 1, "b": "x", "c": [1, 2], "d": True}


def test_eval_prints_the_stored_metrics(flow_run, capsys):
    assert cli.main(["eval", flow_run["store"], "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows and all(r["video"] == flow_run["result"]["video"] for r in rows)
    paper = [r for r in rows if r["preset"] == "paper" and r["tracker"] == "lk"]
    assert paper and paper[0]["metrics"]["depth.abs_rel"] == flow_run["result"]["metrics"]["depth.abs_rel"]
    assert cli.main(["eval", flow_run["store"], "--video", flow_run["result"]["video"]]) == 0
    out = capsys.readouterr().out
    assert "AbsRel" in out.splitlines()[0] and flow_run["result"]["video"] in out
    assert cli.main(["eval", flow_run["store"], "--video", "nosuch"]) == cli.EXIT_INPUT
    assert "no video 'nosuch'" in _err_line(capsys)


@pytest.mark.slow
def test_demo_second_run_recomputes_nothing(tmp_path, cli_env):
    args = ["demo", "--out", str(tmp_path / "demo"), "--frames", "24", "--resolution", "64x64", "--window", "12",
            "--overlap", "4", "--json"]
    first = run_cli(args, cli_env)
    assert first.returncode == 0, first.stderr[-3000:]
    r1 = json.loads(first.stdout)
    assert r1["windows"] == 3 and r1["cached"] == [] and "depth.abs_rel" in r1["metrics"]
    assert (tmp_path / "demo" / "depth.mp4").stat().st_size > 0
    second = run_cli(args, cli_env)
    assert second.returncode == 0, second.stderr[-3000:]
    r2 = json.loads(second.stdout)
    assert r2["computed"] == [] and len(r2["cached"]) == len(r1["computed"])
    assert r2["metrics"]["depth.abs_rel"] == r1["metrics"]["depth.abs_rel"]
    for task in ("decode", "normals", "tracks", "window", "stitch", "evaluate"):
        assert f"cached: {task} " in second.stderr, task
    assert "recomputed nothing" in second.stderr
    # through Prefect too: the flow's tasks all find their records
    third = run_cli(args + ["--always-flow"], cli_env)
    assert third.returncode == 0, third.stderr[-3000:]
    r3 = json.loads(third.stdout)
    assert r3["computed"] == [] and "answered_from_store" not in r3
    assert "Flow run" in third.stderr and "cached: window " in third.stderr
