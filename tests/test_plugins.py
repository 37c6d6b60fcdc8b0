"""The plugin surface: hook specifications, the manager, the registry, third-party discovery."""
from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import depthsync_plugins
import pytest
import torch
from depthsync_plugins import Registration, get_plugin_manager, get_registry, hookimpl, hookspecs
from depthsync_plugins.manager import DISABLE_AUTOLOAD_ENV, PluginError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tests" / "plugins" / "depthsync-sample-plugin"
EXAMPLE_MODEL = ROOT / "tests" / "plugins" / "depthsync-example-model"
HOOK_NAMES = sorted(n for n in dir(hookspecs) if n.startswith("depthsync_"))


@pytest.fixture(scope="session")
def sample_plugin_path(tmp_path_factory):
    """Install the two example third-party plugin packages (real wheel builds: the sample tracker +
    normal estimator and the example base model) into a private folder and put it on sys.path, so
    that they are found through their entry points like any installed distribution."""
    target = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(SAMPLE), str(EXAMPLE_MODEL)],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stderr
    sys.path.insert(0, str(target))
    importlib.invalidate_caches()
    yield target
    sys.path.remove(str(target))
    for mod in [m for m in sys.modules if m.startswith(("depthsync_sample_plugin", "depthsync_example_model"))]:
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


def test_duplicate_names_are_listed_and_only_using_the_name_fails(pm, capsys):
    class Clash:
        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("lk", "9", lambda: None)]

    pm.register(Clash(), name="clashing-plugin")
    reg = get_registry(pm)  # does not fail: everything else stays usable
    assert "dis" in reg.names("tracker") and reg.get("tracker", "dis").name == "dis"
    with pytest.raises(PluginError) as err:
        reg.get("tracker", "lk")
    msg = str(err.value)
    assert "'lk'" in msg and "depthsync.builtin" in msg and "clashing-plugin" in msg and "registered twice" in msg
    rows = [r for r in reg.rows() if r["name"] == "lk"]
    assert len(rows) == 2 and all(r["status"].startswith("clash with") for r in rows)
    assert "registered twice" in capsys.readouterr().err


def test_misspelt_hook_fails_at_startup_with_a_suggestion(monkeypatch):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")

    class Typo:
        @hookimpl
        def depthsync_register_tracker(self):  # missing "s"
            return []

    with pytest.raises(PluginError, match="depthsync_register_tracker .did you mean depthsync_register_trackers"):
        get_plugin_manager(extra=[Typo()])


def test_wrong_return_type_makes_the_plugin_broken(pm, capsys):
    class Bad:
        @hookimpl
        def depthsync_register_models(self):
            return ["not a registration"]

        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("from-bad", "1", lambda: None)]

    pm.register(Bad(), name="bad-plugin")
    reg = get_registry(pm)
    assert [b.entry_point for b in reg.broken] == ["bad-plugin"] and "Registration" in reg.broken[0].error
    assert "from-bad" not in reg.names("tracker")  # a broken plugin is skipped whole
    assert "toy-svd" in reg.names("model")
    err = capsys.readouterr().err.splitlines()
    assert sum("bad-plugin" in ln and "broken" in ln for ln in err) == 1
    assert reg.rows()[-1]["status"] == "broken"
    with pytest.raises(KeyError, match="unknown base model 'mine'.*bad-plugin.*broken"):
        reg.get("model", "mine")


def test_hook_that_raises_makes_the_plugin_broken(pm):
    class Raises:
        @hookimpl
        def depthsync_register_trackers(self):
            raise ImportError("no module named cv3")

    pm.register(Raises(), name="raising-plugin")
    reg = get_registry(pm)
    assert reg.broken[0].entry_point == "raising-plugin" and "cv3" in reg.broken[0].error
    assert "lk" in reg.names("tracker")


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
    reg = get_registry(pm)
    assert reg.broken and "Has Spaces" in reg.broken[0].error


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


def test_hook_depthsync_register_camera_estimators(pm):
    """The fourth kind (tests/test_cameras_estimators.py runs a separate package's estimator through a run)."""
    import numpy as np

    from depthsync_plugins.builtin.cameras import InputCameras

    class P:
        @hookimpl
        def depthsync_register_camera_estimators(self):
            return [Registration("c-test", "5", InputCameras), Registration("c-bad", "1", lambda: object())]

    pm.register(P(), name="cameras-plugin")
    reg = get_registry(pm)
    assert reg.get("cameras", "c-test").version == "5" and "input" in reg.names("cameras")
    est = reg.create("cameras", "c-test")
    cams = est.estimate(np.zeros((2, 4, 6, 3), np.uint8), poses=np.tile(np.eye(4), (2, 1, 1)))
    assert cams.registered.all() and cams.intrinsics.shape == (3, 3) and cams.info["intrinsics"] == "default"
    with pytest.raises(PluginError, match="CameraEstimator: missing estimate, name, version"):
        reg.create("cameras", "c-bad")


def _load_sample_module():
    spec = importlib.util.spec_from_file_location(
        "depthsync_sample_plugin_src", SAMPLE / "depthsync_sample_plugin" / "__init__.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_hook_is_documented_with_its_signature():
    readme = (ROOT / "docs" / "plugins.md").read_text()
    assert HOOK_NAMES, "no hooks found"
    for name in HOOK_NAMES:
        fn = getattr(hookspecs, name)
        assert inspect.getdoc(fn), f"hook {name} has no docstring"
        sig = f"def {name}{inspect.signature(fn)}"
        sig = sig.replace("'", "")
        assert sig in readme, f"docs/plugins.md does not document hook {name} with its exact signature: {sig}"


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
    assert (ComponentSpec("normals", "depthsync-small-normals", {"weights": str(copy)}).version().split("+")[1]
            == changed.split("+")[1])
    assert ComponentSpec("tracker", "lk", {"max_points": 10}).version() == get_registry().get("tracker", "lk").version


def test_version_for_must_return_a_string(pm):
    class P:
        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("t-bad-version", "1", lambda **o: None, version_for=lambda **o: 3)]

    pm.register(P(), name="bad-version-plugin")
    with pytest.raises(PluginError, match="t-bad-version.*non-empty string"):
        get_registry(pm).get("tracker", "t-bad-version").version_for()


# ---------------------------------------------------------------- entry points loaded one by one
def _fake_distribution(site: Path, dist: str, version: str, entry: str, module: str, code: str) -> None:
    """A minimal installed distribution (a ``.dist-info`` folder and a module) on ``site``."""
    info = site / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    (info / "entry_points.txt").write_text(f"[depthsync]\n{entry} = {module}\n")
    (site / f"{module}.py").write_text(code)


@pytest.fixture
def fake_site(tmp_path, monkeypatch):
    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.delenv(DISABLE_AUTOLOAD_ENV, raising=False)
    importlib.invalidate_caches()
    yield site
    for mod in [m for m in sys.modules if m.startswith("dsfake_")]:
        del sys.modules[mod]
    importlib.invalidate_caches()


def test_broken_entry_point_is_skipped_with_one_warning(fake_site, capsys):
    _fake_distribution(fake_site, "depthsync-flowplug", "0.3.0", "flowplug", "dsfake_flowplug",
                       "import no_such_module_anywhere\n")
    _fake_distribution(fake_site, "depthsync-typo", "1.0", "typo", "dsfake_typo",
                       "from depthsync_plugins import hookimpl\n\n@hookimpl\n"
                       "def depthsync_register_tracker():\n    return []\n")
    _fake_distribution(fake_site, "depthsync-good", "2.0", "good", "dsfake_good",
                       "from depthsync_plugins import Registration, hookimpl\n"
                       "from depthsync_tasks.tracking import LucasKanadeTracker\n\n"
                       "@hookimpl\ndef depthsync_register_trackers():\n"
                       "    return [Registration('good-lk', '2.0', LucasKanadeTracker)]\n")
    reg = get_registry(get_plugin_manager())
    assert reg.get("tracker", "good-lk").package == "depthsync-good 2.0"  # the others did not block it
    broken = {b.entry_point: b for b in reg.broken}
    assert set(broken) == {"flowplug = dsfake_flowplug", "typo = dsfake_typo"}
    assert broken["flowplug = dsfake_flowplug"].package == "depthsync-flowplug 0.3.0"
    assert "no_such_module_anywhere" in broken["flowplug = dsfake_flowplug"].error
    assert "did you mean depthsync_register_trackers?" in broken["typo = dsfake_typo"].error
    warnings = [ln for ln in capsys.readouterr().err.splitlines()
                if ln.startswith("depthsync: warning: ") and "broken" in ln]
    assert len(warnings) == 2 and any("flowplug = dsfake_flowplug" in w and "depthsync-flowplug 0.3.0" in w
                                      for w in warnings)
    # asking for a component that is not there names the broken plugin
    with pytest.raises(KeyError, match="unknown tracker 'farneback'.*flowplug.*depthsync-flowplug 0.3.0"):
        reg.get("tracker", "farneback")


def test_example_model_plugin_runs_through_the_sampler(sample_plugin_path, monkeypatch):
    """The second example package registers a base model in a few lines; the sampler, scale
    guidance and the stitching run on it unchanged."""
    monkeypatch.delenv(DISABLE_AUTOLOAD_ENV, raising=False)
    import torch

    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.sampler import denoise_window
    from depthsync_tasks.method.windows import WindowInputs

    reg = get_registry(get_plugin_manager())
    entry = reg.get("model", "example-prior")
    assert entry.package == "depthsync-example-model 0.1.0" and entry.plugin_name == "example_model"
    model = reg.create("model", "example-prior", spread=0.2)
    cfg = get_preset("scale").override({"window.size": 4, "window.overlap": 2, "scale.lr_mode": "contraction"})
    rgb = torch.rand(4, 3, 16, 24)
    first = denoise_window(model, WindowInputs(rgb, seed=0), cfg)
    second = denoise_window(model, WindowInputs(rgb, overlap=2, seed=1), cfg, first)
    assert second.values.shape == (4, 16, 24) and torch.isfinite(second.values).all()
    with pytest.raises(ValueError, match="spread must be > 0"):
        reg.create("model", "example-prior", spread=0)


def _model_plugin(pm, make):
    class P:
        @hookimpl
        def depthsync_register_models(self):
            return [Registration("m-proto", "1", make)]

    pm.register(P(), name="proto-plugin")
    return get_registry(pm)


def _example_model():
    spec = importlib.util.spec_from_file_location(
        "depthsync_example_model_src", EXAMPLE_MODEL / "depthsync_example_model" / "__init__.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.ExamplePriorModel


@pytest.mark.parametrize("change, message", [
    ({"schedule": None}, "schedule: expected a SigmaSchedule"),
    ({"output_space": "inverse-depth"}, "output_space: expected 'disparity' or 'depth', got 'inverse-depth'"),
    ({"invariance": "none"}, "invariance: expected 'affine', 'scale' or 'metric'"),
    ({"latent_scale": 3}, "resolution_multiple: expected a multiple of latent_scale 3"),
    ({"latent_scale": 2, "encode": lambda self, v: torch.nn.functional.avg_pool2d(v[:, None], 4)},
     "encode: expected latents [T,C,h,w] = (2, 1, 4, 4) for values (2, 8, 8) (latent_channels, latent_scale), "
     "got (2, 1, 2, 2)"),
    ({"predict_clean": lambda self, z, sigma, cond: z[:1]},
     "predict_clean: expected clean latents of the input's shape"),
    ({"decode": lambda self, lat: lat}, "decode: expected model-space values [T,H,W] = (2, 8, 8)"),
    ({"decode": lambda self, lat: lat[:, 0].repeat_interleave(4, 1).repeat_interleave(4, 2) / 0.0},
     "decode: expected finite values"),
    ({"encode_condition": lambda self, rgb: 1 / 0},
     "a round trip on 2 frames at 8x8 to work (it raised ZeroDivisionError"),
    ({"latent_channels": 4}, "encode: expected latents [T,C,h,w] = (2, 4, 2, 2)"),
    ({"default_resolution": (64,)}, "default_resolution: expected (height, width)"),
    ({"version": 3}, "version: expected a non-empty string"),
])
def test_model_protocol_checked_when_built(pm, change, message):
    base = _example_model()
    Bad = type("Bad", (base,), dict(change))
    reg = _model_plugin(pm, Bad)
    with pytest.raises(PluginError) as err:
        reg.create("model", "m-proto")
    msg = str(err.value)
    assert "base model 'm-proto' from plugin 'proto-plugin'" in msg and "BaseDepthModel" in msg
    assert message in msg, msg


def test_model_missing_a_method_is_named(pm):
    base = _example_model()

    NoDecode = type("NoDecode", (),
                    {k: v for k, v in vars(base).items() if k not in ("decode", "__dict__", "__weakref__")})

    reg = _model_plugin(pm, NoDecode)
    with pytest.raises(PluginError, match="m-proto.*proto-plugin.*missing decode"):
        reg.create("model", "m-proto")


def test_a_disagreeing_version_is_flagged(pm, capsys):
    sample = _load_sample_module()

    class P:
        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("t-ver", "1.0", sample.StaticGridTracker)]  # the tracker says 0.2.0

    pm.register(P(), name="ver-plugin")
    get_registry(pm).create("tracker", "t-ver")
    assert "'0.2.0' differs from its registration's '1.0'" in capsys.readouterr().err


def test_check_all_builds_every_component(pm):
    class NotATracker:
        name = "x"
        version = "1"

    class P:
        @hookimpl
        def depthsync_register_trackers(self):
            return [Registration("t-broken", "1", NotATracker), Registration("lk", "2", NotATracker)]

    pm.register(P(), name="check-plugin")
    rows = {(r["kind"], r["name"], r["package"][:9]): r for r in get_registry(pm).check_all()}
    by_name = {}
    for (kind, name, _), r in rows.items():
        by_name.setdefault((kind, name), []).append(r["result"])
    assert by_name[("tracker", "dis")] == ["ok"] and by_name[("normals", "none")] == ["ok"]
    assert by_name[("tracker", "t-broken")] == ["failed"]
    assert set(by_name[("tracker", "lk")]) == {"clash"}
    assert by_name[("model", "depthcrafter")] == ["failed"]  # no weights here: reported, not raised


def test_trace_hooks_prints_every_hook_call(monkeypatch, capsys):
    monkeypatch.setenv(DISABLE_AUTOLOAD_ENV, "1")
    monkeypatch.setenv("DEPTHSYNC_TRACE_HOOKS", "1")
    get_registry(get_plugin_manager())
    err = capsys.readouterr().err
    assert "depthsync: trace: plugin loaded: depthsync.builtin" in err
    for hook in HOOK_NAMES:
        assert f"depthsync: trace: hook: {hook}" in err
