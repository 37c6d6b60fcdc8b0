"""The layout of the code: imports between the sub-packages of ``depthsync_tasks`` go one way, no
module of the project takes part in an import cycle (function-local imports counted), no module
imports another module's private name, the README's layout table names every sub-package, and the
layout change left every cache key as it was.

Module sizes are a report (``python -m tests.test_layout``), not a rule."""
from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest
from conftest import parse_python

ROOT = Path(__file__).resolve().parents[1]
TASKS = ROOT / "depthsync_tasks"

#: sub-package -> the sub-packages it may import (besides itself); the same table is in
#: depthsync_tasks/__init__.py and the README
ALLOWED = {
    "protocols": set(),
    "geometry": {"protocols"},
    "tracking": {"protocols"},
    "method": {"protocols", "geometry"},
    "evaluation": {"protocols", "geometry"},
    "outputs": {"protocols", "geometry"},
    "inputs": {"protocols", "geometry", "outputs"},
    "models": {"protocols"},
    "training": {"protocols", "geometry", "method", "evaluation", "outputs", "inputs", "tracking", "models"},
}


def _part(path: Path) -> str:
    rel = path.relative_to(TASKS)
    return rel.parts[0].removesuffix(".py")


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every ``depthsync_tasks.<part>`` a module imports, module level or inside functions."""
    out = []
    for node in ast.walk(parse_python(path)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = ([node.module] if node.module != "depthsync_tasks"
                     else [f"depthsync_tasks.{a.name}" for a in node.names])
        elif isinstance(node, ast.ImportFrom) and node.level:
            raise AssertionError(f"{path}:{node.lineno}: relative import; depthsync_tasks uses absolute imports")
        for n in names:
            parts = n.split(".")
            if parts[0] == "depthsync_tasks" and len(parts) > 1:
                out.append((node.lineno, parts[1]))
    return out


def test_every_module_belongs_to_a_known_subpackage():
    parts = {_part(p) for p in TASKS.rglob("*.py") if p.name != "__init__.py" or p.parent != TASKS}
    assert parts <= set(ALLOWED), f"modules outside the declared sub-packages: {sorted(parts - set(ALLOWED))}"


def test_imports_between_subpackages_go_one_way():
    bad = []
    for path in TASKS.rglob("*.py"):
        if path.parent == TASKS and path.name == "__init__.py":
            continue  # the package's lazy re-exports
        part = _part(path)
        for line, target in _imports(path):
            if target != part and target not in ALLOWED[part] and target != "__version__":
                bad.append(f"{path.relative_to(ROOT)}:{line}: {part} imports {target}")
    assert not bad, "imports against the allowed directions:\n" + "\n".join(bad)


def test_allowed_directions_have_no_cycle():
    def visit(n: str, stack: tuple[str, ...]) -> None:
        assert n not in stack, f"cycle: {' -> '.join(stack + (n,))}"
        for m in ALLOWED[n]:
            visit(m, stack + (n,))

    for n in ALLOWED:
        visit(n, ())


def test_the_pipeline_never_imports_training():
    users = []
    for folder in (ROOT / "flows", ROOT / "plugins", ROOT / "storage"):
        for path in folder.rglob("*.py"):
            if "cli" in path.relative_to(ROOT).parts or path.stem.startswith("train"):
                continue  # the training subcommands are the tools' own front end
            if re.search(r"depthsync_tasks\.training\b|from depthsync_tasks import training", path.read_text()):
                users.append(str(path.relative_to(ROOT)))
    assert not users, f"pipeline modules importing the training tools: {users}"


#: import name -> folder, for every package of the project
PACKAGES = {"depthsync_tasks": TASKS, "depthsync_plugins": ROOT / "plugins", "depthsync_storage": ROOT / "storage",
            "depthsync_flows": ROOT / "flows", "benchmarks": ROOT / "benchmarks"}


def _module_name(path: Path) -> str:
    for name, folder in PACKAGES.items():
        if path.is_relative_to(folder):
            parts = [name, *path.relative_to(folder).with_suffix("").parts]
            return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
    raise ValueError(path)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for folder in PACKAGES.values() for p in folder.rglob("*.py")}


def _project_imports(mods: dict[str, Path]) -> list[tuple[str, int, str, str | None]]:
    """Every import of a project module by a project module, anywhere in its body:
    ``(importer, line, imported module, imported name or None)``."""
    def owner(name: str) -> str | None:
        parts = name.split(".")
        while parts and ".".join(parts) not in mods:
            parts.pop()
        return ".".join(parts) or None

    out = []
    for mod, path in mods.items():
        package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        for node in ast.walk(parse_python(path)):
            if isinstance(node, ast.Import):
                out += [(mod, node.lineno, o, None) for a in node.names if (o := owner(a.name))]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
                for a in node.names:
                    if f"{base}.{a.name}" in mods:
                        out.append((mod, node.lineno, f"{base}.{a.name}", None))
                    elif o := owner(base):
                        out.append((mod, node.lineno, o, a.name))
    return out


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while comp[-1:] != [v]:
                comp.append(stack.pop())
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def _is_package_of(a: str, b: str) -> bool:
    """``a`` is a package that contains ``b`` (a package's ``__init__`` re-exports are no cycle
    of their own: importing ``pkg.mod`` runs ``pkg/__init__`` first, whatever imports what)."""
    return b.startswith(a + ".")


def test_no_module_takes_part_in_an_import_cycle():
    mods = _modules()
    edges: dict[str, set[str]] = {}
    for mod, _, target, _ in _project_imports(mods):
        if target != mod and not _is_package_of(mod, target) and not _is_package_of(target, mod):
            edges.setdefault(mod, set()).add(target)
    cycles = _cycles(edges)
    assert not cycles, "import cycles (function-local imports counted):\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_no_module_imports_a_private_name_of_another():
    bad = [f"{mods[m].relative_to(ROOT)}:{line}: {name} from {target}"
           for mods in [_modules()] for m, line, target, name in _project_imports(mods)
           if name and name.startswith("_") and not name.startswith("__") and target != m]
    assert not bad, "private names imported across modules (make them public in their owner):\n" + "\n".join(bad)


def test_the_experiments_are_not_imported_by_the_package():
    users = [f"{m}:{line}" for mods in [_modules()] for m, line, target, _ in _project_imports(mods)
             if target.split(".")[0] == "benchmarks" and m.split(".")[0] != "benchmarks"]
    assert not users, f"package modules importing benchmarks/: {users}"


def module_sizes() -> list[tuple[int, str]]:
    """Lines per module of the package folders, longest first: a report, not a rule."""
    folders = [TASKS, ROOT / "flows", ROOT / "plugins", ROOT / "storage"]
    return sorted(((len(p.read_text().splitlines()), str(p.relative_to(ROOT)))
                   for f in folders for p in f.rglob("*.py")),
                  reverse=True)


def test_readme_layout_table_names_every_subpackage():
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## Layout"):]
    section = section[: section.index("\n## ", 4)]
    for part in ALLOWED:
        assert f"`{part}" in section, f"the README's layout section does not mention depthsync_tasks/{part}"
    for folder in ("flows", "plugins", "storage", "tests", "benchmarks", "docs", "depthsync_tasks"):
        assert f"`{folder}/`" in section, f"the README's layout table does not list {folder}/"


def test_public_names_stay_importable():
    import depthsync_tasks

    for name in depthsync_tasks.__all__:
        assert getattr(depthsync_tasks, name) is not None
    from depthsync_tasks.inputs import InputError, VideoInput, open_input  # noqa: F401
    from depthsync_tasks.protocols import BaseDepthModel, NormalEstimator, PointTracker, Tracks  # noqa: F401
    from depthsync_tasks.training import Trainer, TrainConfig  # noqa: F401
    from depthsync_tasks.geometry import relative_poses_pnp, warp_depth  # noqa: F401
    with pytest.raises(AttributeError):
        depthsync_tasks.no_such_name  # noqa: B018


def test_cache_keys_are_those_recorded_before_the_layout_change(monkeypatch):
    """tests/data/demo_cache_keys.json holds the keys `depthsync demo` computed with the code before
    the sub-package layout; the same settings and decoded input must give the same keys, so a store
    made before the change answers a rerun without computing anything."""
    from depthsync_flows import tasks
    from depthsync_flows.settings import RunSettings
    from depthsync_tasks.method.windows import plan_windows

    g = json.loads((ROOT / "tests" / "data" / "demo_cache_keys.json").read_text())
    # the components' versions as recorded (new weights change keys on purpose; this test is about
    # how keys are made from settings, inputs and versions)
    from depthsync_flows import components

    recorded = g["plugin_versions"]
    monkeypatch.setattr(components.ComponentSpec, "version", lambda self: recorded[self.kind])
    # those stores were made with per-window noise, the default then: asked for explicitly, it
    # leaves the hash as it was (config.ADDED_AT_DEFAULT); the new default gives new window keys
    settings = json.loads(json.dumps(g["settings"]))
    settings["config"]["sampler"]["noise"] = "window"
    s = RunSettings.from_dict({**settings, "store": "memory://unused"})
    default = RunSettings.from_dict({**g["settings"], "store": "memory://unused"})
    assert default.method().sampler.noise == "frame" and s.method().sampler.noise == "window"
    fr = g["frames_ref"]
    cfg = s.method()
    windows = plan_windows(fr["frames"], cfg.window.size, cfg.window.overlap)
    assert tasks.normals_key(s, fr) == g["normals_key"]
    tracks_set = tasks.tracks_key(s, fr, windows)
    assert tracks_set == g["tracks_set"]
    from depthsync_flows.settings import key

    assert [key(tracks_set, i, a, b) for i, (a, b) in enumerate(windows)] == g["tracks_keys"]
    windows_set = tasks.windows_key(s, fr, windows, tracks_set, {"key": g["normals_key"]})
    assert windows_set == g["windows_set"]
    assert tasks.tracks_key(default, fr, windows) == tracks_set and tasks.normals_key(default, fr) == g["normals_key"]
    assert tasks.windows_key(default, fr, windows, tracks_set, {"key": g["normals_key"]}) != windows_set
    prev = None
    keys = []
    for i, w in enumerate(windows):
        prev = tasks.window_key(windows_set, i, w, prev)
        keys.append(prev)
    assert keys == g["window_keys"]
    stitch = tasks.stitch_key(s, prev, windows)
    assert f"stitched/{stitch}" == g["stitched"]
    assert tasks.evaluate_key({"key": stitch}, fr) == g["evaluate_key"]


if __name__ == "__main__":
    for n, path in module_sizes()[:30]:
        print(f"{n:6d}  {path}")
