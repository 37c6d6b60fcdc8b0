"""The documents against the code: what README.md and docs/ promise must be what the code does.

Checked here, without running a flow: the presets the README and docs/usage.md list are the code's
presets; the ``depthsync`` subcommands the documents name are the parser's; the store tree of
docs/operations.md is made of the names in ``depthsync_storage.layout``; every entry of the contracts
in docs/architecture.md imports and has the parameters it documents; the environment variables the
documents name are read by the code; the README's test command is the one ``.ci/run`` runs; and every
relative link and ``#anchor`` in README.md and docs/*.md resolves by GitHub's rules, and the files and
benchmark scripts they name exist.
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DOCUMENTS = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
PACKAGE_DIRS = ["depthsync_tasks", "flows", "plugins", "storage"]

_FENCE = re.compile(r"^```.*?^```[^\n]*$", re.MULTILINE | re.DOTALL)
_INLINE_CODE = re.compile(r"`[^`\n]*`")


# ---------------------------------------------------------------------------- helpers
def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def section(text: str, heading: str) -> str:
    """The body of the section whose heading line is ``heading`` (e.g. ``## Presets``), up to the
    next heading of the same or a higher level."""
    level = len(heading) - len(heading.lstrip("#"))
    lines = text.split("\n")
    try:
        start = lines.index(heading)
    except ValueError:
        raise AssertionError(f"no section {heading!r}") from None
    out = []
    fenced = False
    for line in lines[start + 1:]:
        if line.startswith("```"):
            fenced = not fenced
        m = re.match(r"^(#+) ", line)
        if not fenced and m and len(m.group(1)) <= level:
            break
        out.append(line)
    return "\n".join(out)


def code_blocks(text: str) -> list[str]:
    return [m.group(0) for m in _FENCE.finditer(text)]


def table_first_cells(text: str) -> list[str]:
    """The first cell of every body row of the markdown tables in ``text``."""
    cells = []
    for line in text.split("\n"):
        if line.startswith("|") and not re.match(r"^\|\s*-", line):
            cells.append(line.split("|")[1].strip())
    return cells[1:] if cells else cells  # without the header row


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: markup dropped, lower case, punctuation removed (letters,
    digits, ``-``, ``_`` and spaces kept), spaces as hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    text = text.replace("`", "").replace("*", "")
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every heading anchor of a markdown text; a repeated slug gets ``-1``, ``-2``, ... as on GitHub."""
    seen: dict[str, int] = {}
    out = set()
    for m in re.finditer(r"^#{1,6} (.+?)\s*#*$", _FENCE.sub("", text), re.MULTILINE):
        slug = github_slug(m.group(1))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def links(text: str) -> list[str]:
    """The targets of the inline links of a markdown text, code spans and blocks left out."""
    prose = _INLINE_CODE.sub("", _FENCE.sub("", text))
    return re.findall(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", prose)


def split_params(text: str) -> list[str]:
    """``a, b=(1, 2), *, c=None, **kw`` -> ``["a", "b", "c", "kw"]``: the names of a parameter list."""
    parts, depth, cur, quote = [], 0, "", None
    for ch in text:
        if quote:
            cur += ch
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        cur += ch
    parts.append(cur)
    names = []
    for p in (p.strip() for p in parts):
        if not p or p == "*" or p == "/":
            continue
        m = re.match(r"\*{0,2}(\w+)", p)
        assert m, f"cannot read a parameter name in {p!r}"
        names.append(m.group(1))
    return names


def resolve(dotted: str):
    """The object a dotted name documents: the longest importable module prefix, then attributes."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


# ---------------------------------------------------------------------------- the helpers themselves
def test_github_slug_follows_githubs_rules():
    assert github_slug("The input's aspect ratio") == "the-inputs-aspect-ratio"
    assert github_slug("`paper` on three validation walks") == "paper-on-three-validation-walks"
    assert github_slug("7-Scenes with per-frame noise, first run") == "7-scenes-with-per-frame-noise-first-run"
    assert github_slug("Where a store stands: `depthsync status`") == "where-a-store-stands-depthsync-status"
    assert anchors("# A\n## B\n## B\n```\n## not a heading\n```\n") == {"a", "b", "b-1"}


def test_split_params_reads_names_not_defaults():
    assert split_params('a, b=(1, 2), *, c="x, y", **kw') == ["a", "b", "c", "kw"]
    assert split_params("") == []


# ---------------------------------------------------------------------------- presets
def _code_presets() -> set[str]:
    import depthsync_tasks

    return set(depthsync_tasks.presets())


def _documented_presets(text: str) -> set[str]:
    names: set[str] = set()
    for cell in table_first_cells(text):
        found = re.findall(r"`([a-z][a-z0-9-]*)`", cell)
        assert found, f"a preset table row without a preset name: {cell!r}"
        names.update(found)
    return names


@pytest.mark.parametrize("doc, heading", [("README.md", "## Presets"), ("docs/usage.md", "## Presets in detail")])
def test_documented_presets_are_the_codes(doc, heading):
    body = section(_text(ROOT / doc), heading)
    table = "\n".join(line for line in body.split("\n") if line.startswith("|"))
    documented = _documented_presets(table)
    code = _code_presets()
    assert documented - code == set(), f"{doc} documents presets the code does not have: {sorted(documented - code)}"
    assert code - documented == set(), f"{doc} does not document presets: {sorted(code - documented)}"


# ---------------------------------------------------------------------------- the command line
def _subcommands() -> set[str]:
    from depthsync_flows.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return set(sub.choices)


def _commands_in(text: str) -> set[str]:
    found = set()
    for block in code_blocks(text):
        found.update(re.findall(r"(?:^|[\s;&|(])depthsync ([a-z][a-z-]*)", block, re.MULTILINE))
    return found


def test_usage_lists_every_subcommand():
    documented = _commands_in(section(_text(DOCS / "usage.md"), "## The command line"))
    code = _subcommands()
    assert code - documented == set(), f"docs/usage.md's command list lacks {sorted(code - documented)}"
    assert documented - code == set(), f"docs/usage.md lists commands the parser lacks: {sorted(documented - code)}"


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda p: p.name)
def test_every_command_shown_exists(doc):
    unknown = _commands_in(_text(doc)) - _subcommands()
    assert not unknown, f"{doc.name} shows `depthsync` subcommands the parser does not have: {sorted(unknown)}"


def test_readme_test_command_is_the_ci_command():
    ci = [line for line in _text(ROOT / ".ci" / "run").split("\n") if line.startswith("python3 -m venv")]
    assert len(ci) == 1, ".ci/run should run one install-and-test line"
    two = section(_text(ROOT / "README.md"), "## Two commands")
    assert f"```bash\n{ci[0]}\n```" in two, "the README's test command is not byte for byte the one .ci/run runs"
    assert "torch==2.13.0" in ci[0]


# ---------------------------------------------------------------------------- the store
def _layout_tree() -> list[str]:
    body = section(_text(DOCS / "operations.md"), "## The store layout")
    blocks = code_blocks(body)
    assert blocks, "docs/operations.md's store layout has no tree"
    lines = blocks[0].split("\n")[1:-1]
    assert lines[0].startswith("<video>/")
    return lines


def test_store_tree_uses_the_layouts_names():
    from depthsync_storage import layout

    constants = {v for k, v in vars(layout).items() if k.isupper() and isinstance(v, str)}
    groups = {v for v in constants if "/" not in v and v != layout.LAYOUT_VERSION
              and (v not in layout.DIMS or v == layout.NORMALS)}
    documented_groups, documented_arrays = set(), set()
    for line in _layout_tree()[1:]:
        path = line.split()[0]
        parts = path.split("/")
        assert parts[0] in groups, f"docs/operations.md: {path} is under no group of depthsync_storage.layout"
        assert parts[1] == "<key>", f"docs/operations.md: {path} should be keyed, <group>/<key>/..."
        documented_groups.add(parts[0])
        leaf = "/".join(parts[2:]) if len(parts) > 2 else ""
        if re.match(r"w\d{3}/", leaf):
            assert leaf[:4] == layout.window_name(0)
            leaf = leaf[5:]
        if leaf:
            assert leaf in constants or leaf in layout.DIMS, f"docs/operations.md: {path}: {leaf} is no layout name"
            documented_arrays.add(leaf.rsplit("/", 1)[-1])
        elif parts[0] in layout.DIMS:
            documented_arrays.add(parts[0])
    absent = groups - documented_groups
    assert not absent, f"groups of the layout not in docs/operations.md's tree: {sorted(absent)}"
    missing = set(layout.DIMS) - documented_arrays
    assert not missing, f"arrays of the layout (layout.DIMS) not in docs/operations.md's tree: {sorted(missing)}"


def test_store_video_attributes_are_written():
    head = _layout_tree()[0]
    documented = [a.strip() for a in head.split("attrs:", 1)[1].split(",")]
    source = "\n".join(p.read_text() for p in (ROOT / "storage").glob("*.py"))
    for attr in documented:
        assert f'"{attr}":' in source, f"the video attribute {attr!r} of docs/operations.md is not written by storage/"


# ---------------------------------------------------------------------------- contracts
_ENTRY = re.compile(r"`(depthsync_(?:tasks|flows|plugins|storage)(?:\.\w+)+)(?:\(([^`]*)\))?`")


def _contract_entries() -> list[tuple[str, str | None]]:
    body = section(_text(DOCS / "architecture.md"), "## Contracts between modules")
    return [(m.group(1), m.group(2)) for m in _ENTRY.finditer(body)]


def test_contracts_name_enough_entries():
    entries = _contract_entries()
    assert len(entries) >= 40, f"only {len(entries)} contract entries found in docs/architecture.md"
    assert sum(params is not None for _, params in entries) >= 25


def _entry_id(value):
    return value if isinstance(value, str) and value.startswith("depthsync") else ""


@pytest.mark.parametrize("name, params", _contract_entries(), ids=_entry_id)
def test_contract_entry_matches_the_code(name, params):
    try:
        obj = resolve(name)
    except (ImportError, AttributeError) as e:
        pytest.fail(f"docs/architecture.md names {name}, which does not import: {e}")
    if params is None:
        return
    sig = inspect.signature(obj)
    actual = [p for p in sig.parameters if p not in ("self", "cls")]
    documented = split_params(params)
    assert documented == actual, (f"docs/architecture.md: {name}({', '.join(documented)}), "
                                  f"but the code has ({', '.join(actual)})")


# ---------------------------------------------------------------------------- environment variables
def test_documented_environment_variables_are_read():
    source = "\n".join(p.read_text() for d in PACKAGE_DIRS for p in (ROOT / d).rglob("*.py"))
    named = set()
    for doc in DOCUMENTS:
        named.update(re.findall(r"\bDEPTHSYNC_[A-Z0-9_]*[A-Z0-9]\b", _text(doc)))
    assert named, "no DEPTHSYNC_ variables found in the documents"
    unread = sorted(v for v in named if f'"{v}"' not in source)
    assert not unread, f"documented variables no package module reads: {unread}"


# ---------------------------------------------------------------------------- files and scripts
_TOP = ("benchmarks", "tests", "depthsync_tasks", "flows", "plugins", "storage", "docs", ".ci")


def _repo_paths(text: str) -> list[str]:
    """The repository paths a document names in code spans (patterns and placeholders left out)."""
    pattern = r"`((?:" + "|".join(re.escape(t) for t in _TOP) + r")/[^`\s]*)`"
    found = re.findall(pattern, text)
    return [p for p in found if not re.search(r"[*{<]|\.\.\.|…", p)]


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda p: p.name)
def test_named_files_exist(doc):
    missing = sorted({p for p in _repo_paths(_text(doc)) if not (ROOT / p).exists()})
    assert not missing, f"{doc.name} names files that are not in the repository: {missing}"


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda p: p.name)
def test_benchmark_commands_name_scripts_that_exist(doc):
    text = _text(doc)
    missing = []
    for module in re.findall(r"python\s+-m\s+(benchmarks(?:\.\w+)+)", text):
        path = ROOT / module.replace(".", "/")
        if not (path.with_suffix(".py").exists() or (path / "__main__.py").exists()):
            missing.append(module)
    for script in re.findall(r"python\s+(benchmarks/[\w/]+\.py)", text):
        if not (ROOT / script).exists():
            missing.append(script)
    assert not missing, f"{doc.name} runs benchmark scripts that do not exist: {sorted(set(missing))}"


# ---------------------------------------------------------------------------- links
def _link_cases() -> list[tuple[Path, str]]:
    return [(doc, target) for doc in DOCUMENTS for target in links(_text(doc))
            if not re.match(r"[a-z][a-z0-9+.-]*:", target)]


def test_documents_have_links():
    assert len(_link_cases()) > 50


@pytest.mark.parametrize("doc, target", _link_cases(), ids=lambda v: v.name if isinstance(v, Path) else v)
def test_link_resolves(doc, target):
    path, _, anchor = target.partition("#")
    dest = (doc.parent / path).resolve() if path else doc
    assert dest.exists(), f"{doc.relative_to(ROOT)}: the link {target} points at a missing file"
    if anchor:
        assert dest.suffix == ".md", f"{doc.relative_to(ROOT)}: {target}: an anchor into a file that is not markdown"
        assert anchor in anchors(_text(dest)), f"{doc.relative_to(ROOT)}: {target}: no heading with that anchor"


def test_readme_maps_every_document():
    readme = section(_text(ROOT / "README.md"), "## Documents")
    mapped = {Path(t).name for t in links(readme)}
    here = {p.name for p in DOCS.glob("*.md")}
    assert here - mapped == set(), f"documents in docs/ the README's map does not list: {sorted(here - mapped)}"
