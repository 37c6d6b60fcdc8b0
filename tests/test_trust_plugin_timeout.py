"""A hung plugin ends its video's task (``DEPTHSYNC_PLUGIN_TIMEOUT``): one line naming the plugin and
the video, exit status 3, instead of holding the video (and renewing its lease) for ever."""
from __future__ import annotations

import threading
import time

import prefect  # noqa: F401  (Prefect configures logging on import: at collection, not inside a case)
import pytest
from depthsync_flows import cli, components, validate
from depthsync_flows.components import ComponentSpec
from depthsync_plugins import PluginFailure, Registration, get_plugin_manager, get_registry, hookimpl
from depthsync_plugins.manager import DISABLE_AUTOLOAD_ENV

_RELEASE = threading.Event()  # set at the end of each test: the abandoned threads finish


@pytest.fixture(autouse=True)
def _release_hung_calls():
    _RELEASE.clear()
    yield
    _RELEASE.set()


class _Hangs:
    name, version = "hangs", "1"

    def track(self, rgb):
        _RELEASE.wait(120)
        raise RuntimeError("released")


class _HangingPlugin:
    @hookimpl
    def depthsync_register_trackers(self):
        return [Registration("hangs", "1", _Hangs)]


def _spec() -> ComponentSpec:
    return ComponentSpec("tracker", "lk", {})


def test_a_hung_call_ends_in_one_line_after_the_limit(monkeypatch):
    monkeypatch.setenv(validate.TIMEOUT_ENV, "0.5")
    t0 = time.perf_counter()
    with pytest.raises(PluginFailure) as err:
        validate.call(_spec(), "room", _RELEASE.wait, 120)
    took = time.perf_counter() - t0
    assert 0.5 <= took < 3, took
    line = str(err.value)
    assert "\n" not in line
    assert line.startswith("tracker 'lk' (package ") and "failed on video room: no answer after 0.5 s" in line
    assert validate.TIMEOUT_ENV in line


def test_within_the_limit_a_call_answers_and_raises_as_before(monkeypatch):
    import torch

    monkeypatch.setenv(validate.TIMEOUT_ENV, "30")
    with torch.no_grad():  # the watched thread runs with the task thread's grad mode
        assert validate.call(_spec(), "room", torch.is_grad_enabled) is False
    assert validate.call(_spec(), "room", torch.is_grad_enabled) is True
    assert validate.call(_spec(), "room", lambda a, b=0: a + b, 1, b=2) == 3

    def boom():
        raise RuntimeError("optical flow diverged")

    with pytest.raises(PluginFailure, match="failed on video room: RuntimeError: optical flow diverged"):
        validate.call(_spec(), "room", boom)


@pytest.mark.parametrize("value, limit", [("", None), ("0", None), ("off", None), ("2.5", 2.5)])
def test_the_setting(monkeypatch, value, limit):
    monkeypatch.setenv(validate.TIMEOUT_ENV, value)
    assert validate.plugin_timeout() == limit


@pytest.mark.parametrize("value", ["soon", "-1", "nan", "inf"])
def test_a_bad_setting_is_one_line_exit_2(monkeypatch, capsys, tmp_path, value):
    monkeypatch.setenv(validate.TIMEOUT_ENV, value)
    assert cli.main(["run", str(tmp_path / "missing.mp4")]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == [f"depthsync: error: {validate.TIMEOUT_ENV}={value!r}: expected the longest a plugin call may "
                   f"take, in seconds (a number; 0 or unset: no limit)"]


@pytest.mark.slow
def test_a_hung_tracker_ends_the_run_with_exit_3(monkeypatch, capsys, tmp_path, scene_folder, prefect_harness):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    components.clear()
    monkeypatch.setattr(components, "_REGISTRY", get_registry(get_plugin_manager(extra=[_HangingPlugin()])))
    monkeypatch.setenv(validate.TIMEOUT_ENV, "3")
    argv = ["run", str(scene_folder), "--model", "toy-svd", "--resolution", "64x64", "--window", "12",
            "--overlap", "4", "--set", "scale.lr_mode=contraction", "--tracker", "hangs",
            "--store", str(tmp_path / "s.zarr")]
    try:
        t0 = time.perf_counter()
        rc = cli.main(argv)
        took = time.perf_counter() - t0
    finally:
        components.clear()
    err = capsys.readouterr().err
    assert "Traceback" not in err, err[-3000:]
    last = err.rstrip().splitlines()[-1]
    assert rc == 3, err[-3000:]
    assert last.startswith("depthsync: error: tracker 'hangs' (package ")
    assert "failed on video room: no answer after 3 s" in last
    assert took < 120, took


class _BuildHangs:
    """A tracker whose constructor never returns (weights on a stalled mount)."""

    name, version = "build-hangs", "1"

    def __init__(self):
        _RELEASE.wait(120)

    def track(self, rgb):  # pragma: no cover - never built
        raise AssertionError("built")


class _HangingConstructorPlugin:
    @hookimpl
    def depthsync_register_trackers(self):
        return [Registration("build-hangs", "1", _BuildHangs)]


@pytest.fixture
def hanging_constructor(monkeypatch):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    components.clear()
    monkeypatch.setattr(components, "_REGISTRY", get_registry(get_plugin_manager(extra=[_HangingConstructorPlugin()])))
    yield ComponentSpec("tracker", "build-hangs", {})
    components.clear()


def test_a_hung_constructor_ends_in_one_line_after_the_limit(monkeypatch, hanging_constructor):
    """``components.load`` (what every task and the command line's checks build plugins with) gives up on
    a constructor after the limit; nothing half-built is kept for the next caller."""
    from depthsync_flows import watch

    monkeypatch.setenv(watch.BUILD_TIMEOUT_ENV, "0.5")
    monkeypatch.setenv(validate.TIMEOUT_ENV, "0")  # (the calls' limit is another)
    t0 = time.perf_counter()
    with pytest.raises(PluginFailure) as err:
        components.load(hanging_constructor)
    took = time.perf_counter() - t0
    assert 0.5 <= took < 3, took
    line = str(err.value)
    assert "\n" not in line and line.startswith("tracker 'build-hangs' (package ")
    assert "was not built: its constructor gave no answer after 0.5 s (DEPTHSYNC_PLUGIN_BUILD_TIMEOUT)" in line
    assert not components.built("tracker")


def test_a_hung_constructor_stops_the_command_before_any_flow(monkeypatch, capsys, tmp_path, scene_folder,
                                                              hanging_constructor):
    monkeypatch.setenv("DEPTHSYNC_PLUGIN_BUILD_TIMEOUT", "1")
    t0 = time.perf_counter()
    rc = cli.main(["run", str(scene_folder), "--model", "toy-svd", "--resolution", "64x64", "--tracker",
                   "build-hangs", "--store", str(tmp_path / "s.zarr")])
    took = time.perf_counter() - t0
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("depthsync: error: --tracker 'build-hangs': tracker 'build-hangs' "), err
    assert "its constructor gave no answer after 1 s" in err[0]
    assert took < 30, took
    assert not (tmp_path / "s.zarr").exists() or not any((tmp_path / "s.zarr").iterdir())


@pytest.mark.parametrize("value", ["soon", "-1"])
def test_a_bad_build_limit_is_one_line_exit_2(monkeypatch, capsys, tmp_path, value):
    monkeypatch.setenv("DEPTHSYNC_PLUGIN_BUILD_TIMEOUT", value)
    assert cli.main(["run", str(tmp_path / "missing.mp4")]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == [f"depthsync: error: DEPTHSYNC_PLUGIN_BUILD_TIMEOUT={value!r}: expected the longest building a "
                   f"plugin may take, in seconds (a number; 0 or unset: no limit)"]


def test_the_calls_limit_leaves_constructors_alone(monkeypatch):
    """A base model that takes longer to load than any window may take is not cut short by the calls' limit."""
    from depthsync_flows import watch

    monkeypatch.setenv(validate.TIMEOUT_ENV, "0.2")
    monkeypatch.delenv(watch.BUILD_TIMEOUT_ENV, raising=False)
    assert watch.build_timeout() is None

    def slow_build():
        time.sleep(0.5)
        return "built"

    assert components._constructed(ComponentSpec("tracker", "lk", {}), slow_build) == "built"
