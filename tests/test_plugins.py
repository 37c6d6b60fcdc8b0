"""The plugin surface: hook specifications, the manager, the registry, third-party discovery."""
from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import depthsync_plugins
import pytest
from depthsync_plugins import Registration, get_plugin_manager, get_registry, hookimpl, hookspecs
from depthsync_plugins.manager import DISABLE_AUTOLOAD_ENV, PluginError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tests" / "plugins" / "depthsync-sample-plugin"
HOOK_NAMES = sorted(n for n in dir(hookspecs) if n.startswith("depthsync_"))


@pytest.fixture(scope="session")
def sample_plugin_path(tmp_path_factory):
    """Install the sample third-party plugin package (a real wheel build) into a private folder
    and put it on sys.path, so that it is found through its entry point like any installed
    distribution."""
    target = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(SAMPLE)],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stderr
    sys.path.insert(0, str(target))
    importlib.invalidate_caches()
    yield target
    sys.path.remove(str(target))
    for mod in [m for m in sys.modules if m.startswith("depthsync_sample_plugin")]:
        del sys.modules[mod]
    importlib.invalidate_caches()


@pytest.fixture
def pm(monkeypatch):
    """A fresh plugin manager per test, entry points off unless the test asks for them."""
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    return get_plugin_manager()


def test_builtins_registered_first(pm):
    reg = get_registry(pm)
    assert {"toy-svd", "depthcrafter"} <= set(reg.names("model"))
    assert {"lk", "dis"} <= set(reg.names("tracker"))
    assert "none" in reg.names("normals")
    assert pm.get_plugins() and pm.get_name(pm.get_plugins().pop()) == "depthsync.builtin"
    entry = reg.get("tracker", "lk")
    assert entry.plugin_name == "depthsync.builtin"
    assert entry.package.startswith("depthsync")


def test_third_party_plugin_discovered_through_entry_point(sample_plugin_path, monkeypatch):
    monkeypatch.delenv(DISABLE_AUTOLOAD_ENV, raising=False)
    reg = get_registry(get_plugin_manager())
    entry = reg.get("tracker", "sample-static")
    assert entry.version == "0.2.0"
    assert entry.package == "depthsync-sample-plugin 0.2.0"
    assert reg.get("normals", "sample-fronto").plugin_name == "sample"
    tracker = reg.create("tracker", "sample-static", spacing=4)
    import torch

    tracks = tracker.track(torch.zeros(3, 3, 16, 16))
    assert tracks.points.shape == (16, 3, 2) and tracks.visible.all()


def test_autoload_can_be_turned_off(sample_plugin_path, monkeypatch):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    reg = get_registry(get_plugin_manager())
    assert "sample-static" not in reg.names("tracker")
    # explicit argument wins over the environment
    assert "sample-static" in get_registry(get_plugin_manager(load_entrypoints=True)).names("tracker")


def test_duplicate_names_fail_naming_both(pm):
    class Clash:
        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("lk", "9", lambda: None)]

    pm.register(Clash(), name="clashing-plugin")
    with pytest.raises(PluginError) as err:
        get_registry(pm)
    msg = str(err.value)
    assert "'lk'" in msg and "depthsync.builtin" in msg and "clashing-plugin" in msg


def test_misspelt_hook_fails_at_startup(monkeypatch):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")

    class Typo:
        @hookimpl
        def depthsync_register_tracker(self):  # missing "s"
            return []

    with pytest.raises(PluginError, match="depthsync_register_tracker"):
        get_plugin_manager(extra=[Typo()])


def test_wrong_return_type_fails_naming_plugin(pm):
    class Bad:
        @hookimpl
        def depthsync_register_models(self):
            return ["not a registration"]

    pm.register(Bad(), name="bad-plugin")
    with pytest.raises(PluginError, match="bad-plugin.*Registration"):
        get_registry(pm)


def test_component_must_satisfy_protocol(pm):
    class NotATracker:
        name = "x"
        version = "1"

    class P:
        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("broken", "1", NotATracker)]

    pm.register(P(), name="broken-plugin")
    reg = get_registry(pm)
    with pytest.raises(PluginError, match="broken.*broken-plugin.*PointTracker.*track"):
        reg.create("tracker", "broken")


def test_unknown_name_lists_choices(pm):
    reg = get_registry(pm)
    with pytest.raises(KeyError, match="unknown tracker 'nope'; expected one of .*lk"):
        reg.get("tracker", "nope")
    with pytest.raises(KeyError, match="unknown base model"):
        reg.get("model", "nope")


def test_invalid_component_name_rejected(pm):
    class P:
        @hookimpl
        def depthsync_register_normal_estimators(self):
            return [Registration("Has Spaces", "1", lambda: None)]

    pm.register(P(), name="p")
    with pytest.raises(PluginError, match="Has Spaces"):
        get_registry(pm)


# ---------------------------------------------------------------- one test per hook
def test_hook_depthsync_register_models(pm):
    class P:
        @hookimpl
        def depthsync_register_models(self):
            from depthsync_plugins.builtin.normals import NoNormals  # any object; checked below

            return [Registration("m-test", "1.2", lambda **kw: NoNormals())]

    pm.register(P(), name="models-plugin")
    reg = get_registry(pm)
    assert reg.get("model", "m-test").version == "1.2"
    with pytest.raises(PluginError, match="BaseDepthModel"):
        reg.create("model", "m-test")


def test_hook_depthsync_register_trackers(pm):
    sample = _load_sample_module()

    class P:
        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("t-test", "3", sample.StaticGridTracker)]

    pm.register(P(), name="trackers-plugin")
    tracker = get_registry(pm).create("tracker", "t-test", spacing=5)
    assert tracker.spacing == 5


def test_hook_depthsync_register_normal_estimators(pm):
    sample = _load_sample_module()

    class P:
        @hookimpl
        def depthsync_register_normal_estimators(self):
            return [Registration("n-test", "4", sample.FrontoParallelNormals)]

    pm.register(P(), name="normals-plugin")
    import torch

    est = get_registry(pm).create("normals", "n-test")
    n = est.estimate(torch.zeros(2, 3, 4, 5))
    assert n.shape == (2, 3, 4, 5) and torch.allclose(n.norm(dim=1), torch.ones(2, 4, 5))


def _load_sample_module():
    spec = importlib.util.spec_from_file_location(
        "depthsync_sample_plugin_src", SAMPLE / "depthsync_sample_plugin" / "__init__.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_hook_is_documented_with_its_signature():
    readme = (ROOT / "README.md").read_text()
    assert HOOK_NAMES, "no hooks found"
    for name in HOOK_NAMES:
        fn = getattr(hookspecs, name)
        assert inspect.getdoc(fn), f"hook {name} has no docstring"
        sig = f"def {name}{inspect.signature(fn)}"
        sig = sig.replace("'", "")
        assert sig in readme, f"README does not document hook {name} with its exact signature: {sig}"


def test_every_hook_has_a_test():
    here = Path(__file__).read_text()
    for name in HOOK_NAMES:
        assert f"def test_hook_{name}(" in here, f"hook {name} has no test_hook_{name}"


def test_public_names_exported():
    for n in depthsync_plugins.__all__:
        assert hasattr(depthsync_plugins, n)


def test_version_for_options_follows_the_weights_file(tmp_path):
    """A cache key must follow the weights a ``weights=`` option names, not the shipped ones."""
    import shutil

    from depthsync_flows.components import ComponentSpec
    from depthsync_plugins.builtin.small import SMALL_VERSION, weights_paths

    st, js = weights_paths()
    assert ComponentSpec("model", "depthsync-small").version() == SMALL_VERSION
    copy = tmp_path / "copy.safetensors"
    shutil.copyfile(st, copy)
    shutil.copyfile(js, tmp_path / "copy.json")
    spec = ComponentSpec("model", "depthsync-small", {"weights": str(copy)})
    assert spec.version() == SMALL_VERSION  # same bytes, same version
    data = bytearray(copy.read_bytes())
    data[-1] ^= 0xFF
    copy.write_bytes(bytes(data))
    changed = spec.version()
    assert changed != SMALL_VERSION and changed.startswith("1+")
    assert ComponentSpec("model", "depthsync-small", {"weights": str(tmp_path / "none")}).version() == "1+noweights"
    assert ComponentSpec("normals", "depthsync-small-normals", {"weights": str(copy)}).version().split("+")[1] == changed.split("+")[1]
    assert ComponentSpec("tracker", "lk", {"max_points": 10}).version() == get_registry().get("tracker", "lk").version


def test_version_for_must_return_a_string(pm):
    class P:
        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("t-bad-version", "1", lambda **o: None, version_for=lambda **o: 3)]

    pm.register(P(), name="bad-version-plugin")
    with pytest.raises(PluginError, match="t-bad-version.*non-empty string"):
        get_registry(pm).get("tracker", "t-bad-version").version_for()
