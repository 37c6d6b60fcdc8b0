"""The shape of ``benchmarks/``: the tools run as modules, each study has its README, and every import
a benchmark script makes (function-local ones included) still resolves after the package changes.

The scripts themselves are measurements and are not run here; their tested functions live in the
package (``depthsync_tasks.tracking.exact``, ``depthsync_tasks.evaluation.scale_chain``,
``depthsync_tasks.training.checkpoint_export``), tested where those modules are."""
from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest
from conftest import parse_python

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
STUDIES = sorted(p for p in (BENCH / "studies").iterdir() if p.is_dir() and not p.name.startswith("__"))
SCRIPTS = sorted(p for p in BENCH.rglob("*.py") if "report" not in p.relative_to(BENCH).parts)


def _module(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def test_every_tool_is_listed_in_the_benchmarks_readme():
    readme = (BENCH / "README.md").read_text()
    tools = [p.stem for p in BENCH.glob("*.py") if p.stem not in ("__init__", "common")]
    missing = [t for t in tools if f"python -m benchmarks.{t}" not in readme]
    assert not missing, f"tools without their command in benchmarks/README.md: {missing}"
    listed = [s.name for s in STUDIES if f"studies/{s.name}/README.md" not in readme]
    assert not listed, f"studies not indexed in benchmarks/README.md: {listed}"


@pytest.mark.parametrize("study", STUDIES, ids=lambda p: p.name)
def test_every_study_has_a_readme_with_its_commands_and_figures(study):
    readme = study / "README.md"
    assert readme.exists(), f"{study.relative_to(ROOT)} has no README.md"
    text = readme.read_text()
    for part in ("**Question.**", "**Answer.**", "**Figures.**"):
        assert part in text, f"{readme.relative_to(ROOT)} lacks {part}"
    for script in study.glob("*.py"):
        if script.stem != "__init__":
            assert f"python -m {_module(script)}" in text, (
                f"{readme.relative_to(ROOT)} does not show how to run {script.name}")
    for rel in re.findall(r"`(results/[^`*{ ]+)`", text):
        assert (study / rel).exists(), f"{readme.relative_to(ROOT)} names {rel}, which is not there"
    for link in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        assert (study / link).resolve().exists(), f"{readme.relative_to(ROOT)} links to {link}, which is not there"


def test_no_script_edits_sys_path():
    users = [str(p.relative_to(ROOT)) for p in SCRIPTS if re.search(r"sys\.path\.(insert|append)", p.read_text())]
    assert not users, f"benchmark scripts importing through sys.path (import benchmarks.x instead): {users}"


def _imports(path: Path):
    for node in ast.walk(parse_python(path)):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, []


def _bench_file(module: str) -> Path | None:
    base = ROOT.joinpath(*module.split("."))
    return next((p for p in (base.with_suffix(".py"), base / "__init__.py") if p.exists()), None)


def _top_level_names(path: Path) -> set[str]:
    names = set()
    for node in parse_python(path).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
    return names


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: str(p.relative_to(BENCH)))
def test_every_import_of_a_benchmark_script_resolves(script):
    """Module level and inside functions: a renamed or moved package name breaks the script here, not
    in the middle of an hour's measurement. Package names are imported; the benchmarks' own modules are
    read, not imported (the tests import only the package)."""
    bad = []
    for line, module, names in _imports(script):
        top = module.split(".")[0]
        if top == "benchmarks":
            path = _bench_file(module)
            if path is None:
                bad.append(f"{line}: no module {module}")
            else:
                bad += [f"{line}: {module} has no {n}" for n in names
                        if n not in _top_level_names(path) and _bench_file(f"{module}.{n}") is None]
            continue
        if top not in ("depthsync_tasks", "depthsync_flows", "depthsync_plugins", "depthsync_storage"):
            continue
        try:
            mod = importlib.import_module(module)
        except ImportError as e:
            bad.append(f"{line}: {module}: {e}")
            continue
        for name in names:
            if not hasattr(mod, name):
                try:
                    importlib.import_module(f"{module}.{name}")
                except ImportError:
                    bad.append(f"{line}: {module} has no {name}")
    assert not bad, f"{script.relative_to(ROOT)}:\n" + "\n".join(bad)
