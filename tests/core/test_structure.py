"""The package's structure as the style guide states it: modules depend one way, counting
the imports inside functions too (no circle; the run folder's owner sits below the trainer
and the output policy; lower folders never import higher ones; fsio is a leaf), the run
folder's file names are spelled in one module only, and docs/development.md's "## Layout"
block is the source tree, listed from the bottom layer up."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src" / "sidechannel"


def _module(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module(p): p for p in SRC.rglob("*.py")}


def _imported(module: str, node: ast.AST, *, package: bool) -> set[str]:
    """The names an import statement of `module` (a package's __init__ if `package`)
    brings in: `from sidechannel import fsio` names sidechannel.fsio, `from sidechannel
    import __version__` names sidechannel; a relative import is made absolute."""
    if isinstance(node, ast.Import):
        return {a.name for a in node.names}
    if not isinstance(node, ast.ImportFrom):
        return set()
    source = node.module or ""
    if node.level:
        parts = module.split(".")[: len(module.split(".")) - node.level + package]
        source = ".".join(parts + ([node.module] if node.module else []))
    names = {f"{source}.{a.name}" for a in node.names}
    return (names & MODULES.keys()) | ({source} if names - MODULES.keys() else set())


def _read_imports(module: str, text: str, top_level_only: bool, *, package: bool = False) -> set[str]:
    """The sidechannel modules that the code `text` of `module` imports, at its top only or
    anywhere (inside functions, classes, `if` and `try` blocks too)."""
    tree = ast.parse(text)
    nodes = tree.body if top_level_only else ast.walk(tree)
    return {m for node in nodes for m in _imported(module, node, package=package) if m in MODULES and m != module}


def _imports(module: str, top_level_only: bool) -> set[str]:
    path = MODULES[module]
    return _read_imports(module, path.read_text(), top_level_only, package=path.name == "__init__.py")


def _loaded(importer: str, imported: set[str]) -> set[str]:
    """What importing `imported` runs: each module and the packages above it (importing
    sidechannel.cli.paths runs cli/__init__, which imports every command), less the
    packages above `importer`, which Python has loaded before `importer` runs."""
    above = {".".join(importer.split(".")[:i]) for i in range(1, importer.count(".") + 1)}
    return {".".join(d.split(".")[:i]) for d in imported for i in range(1, d.count(".") + 2)} - above - {importer}


def _not_a_layer(importer: str, imported: str) -> bool:
    """Edges that do not make one module sit above another:
    - into the package root `sidechannel` (its `__version__`): Python runs the root before
      any module of the package anyway; its own lazy `Predictor` re-export is the public
      facade, not a layer;
    - a command module into `sidechannel.cli`: it registers its commands on `app`, and
      cli/__init__ imports it for that."""
    return imported == "sidechannel" or (importer.startswith("sidechannel.cli.") and imported == "sidechannel.cli")


# Imports inside functions allowed to close a circle: (importer, imported) -> why. None is
# needed: the command line's imports of the heavy modules inside its command functions
# (torch, the trainer, compare, plots; `sidechannel --help` loads none of them) close none,
# since nothing below the command line imports it (test_nothing_outside_the_command_line_imports_it).
ALLOWED_CIRCLES: dict[tuple[str, str], str] = {}


def _graph(top_level_only: bool, allowed: dict = ALLOWED_CIRCLES) -> dict[str, set[str]]:
    return {m: {d for d in _loaded(m, _imports(m, top_level_only)) if not _not_a_layer(m, d) and (m, d) not in allowed} for m in MODULES}


def _reach(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for m in graph[todo.pop()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return seen


def _circle(graph: dict[str, set[str]], start: str) -> list[str] | None:
    """A shortest import path from `start` back to itself, or None."""
    paths, seen = [[start]], set()
    while paths:
        path = paths.pop(0)
        for m in sorted(graph[path[-1]]):
            if m == start:
                return path + [m]
            if m not in seen:
                seen.add(m)
                paths.append(path + [m])
    return None


def _circles(graph: dict[str, set[str]]) -> list[str]:
    return [" -> ".join(c) for m in sorted(graph) if (c := _circle(graph, m)) is not None]


def test_module_level_imports_have_no_circle():
    circles = _circles(_graph(top_level_only=True, allowed={}))
    assert not circles, "import circles:\n" + "\n".join(circles)


def test_imports_inside_functions_close_no_circle_either():
    circles = _circles(_graph(top_level_only=False))
    assert not circles, "import circles (imports inside functions counted):\n" + "\n".join(circles)
    full = _graph(top_level_only=False, allowed={})
    for importer, imported in ALLOWED_CIRCLES:  # an entry leaves the list once its import is gone
        assert imported in full[importer] and importer in _reach(full, imported), f"{importer} -> {imported} closes no circle now"


def _under(module: str, *packages: str) -> bool:
    return any(module == f"sidechannel.{p}" or module.startswith(f"sidechannel.{p}.") for p in packages)


def test_the_run_folder_owner_sits_below_the_trainer_and_the_output_policy():
    graph = _graph(top_level_only=False, allowed={})
    assert "sidechannel.runs" in graph["sidechannel.train"]
    assert "sidechannel.runs" in _imports("sidechannel.outputs", top_level_only=True)
    higher = [m for m in _reach(graph, "sidechannel.runs") if _under(m, "train", "outputs", "experiments", "deploy", "cli")]
    assert not higher, f"runs imports, directly or not, {', '.join(sorted(higher))}"


def test_nothing_outside_the_command_line_imports_it():
    # sidechannel.__main__ (`python -m sidechannel`) is the command line's entry point, above it.
    found = [
        f"{m} -> {d}"
        for m in MODULES
        if not _under(m, "cli") and m != "sidechannel.__main__"
        for d in _imports(m, top_level_only=False)
        if _under(d, "cli")
    ]
    assert not found, "imports of the command line from below it: " + ", ".join(sorted(found))


def test_models_and_problems_import_no_higher_layer():
    found = [
        f"{m} -> {d}"
        for m in MODULES
        if _under(m, "models", "problems", "robots")
        for d in _imports(m, top_level_only=False)
        if _under(d, "experiments", "deploy", "data", "train", "runs", "outputs", "cli")
    ]
    assert not found, "lower folders importing higher ones: " + ", ".join(sorted(found))


@pytest.mark.parametrize(
    ("leaf", "allowed"),
    [("sidechannel.fsio", {"sidechannel.errors", "sidechannel.limits"}), ("sidechannel.figures", set())],
)
def test_a_leaf_imports_nothing_of_the_package(leaf, allowed):
    extra = _imports(leaf, top_level_only=False) - allowed
    assert not extra, f"{leaf} imports {', '.join(sorted(extra))}; it may import only {sorted(allowed) or 'nothing of sidechannel'}"


def test_the_import_reader_sees_every_kind_of_import():
    # The reader itself, on made-up code: each kind of import, at the top and inside a function.
    code = (
        "import sidechannel.runs as r\nfrom sidechannel import fsio, __version__\nfrom . import report\n"
        "def f():\n    from ..data import read\n    import sidechannel.cli\n    from sidechannel.models.spec import parse_spec\n"
    )
    top = {"sidechannel.runs", "sidechannel.fsio", "sidechannel", "sidechannel.experiments.report"}
    inside = {"sidechannel.data.read", "sidechannel.cli", "sidechannel.models.spec"}
    assert _read_imports("sidechannel.experiments.x", code, top_level_only=True) == top
    assert _read_imports("sidechannel.experiments.x", code, top_level_only=False) == top | inside
    as_package = _read_imports("sidechannel.experiments", "from . import report\nfrom .compare import plan\n", False, package=True)
    assert as_package == {"sidechannel.experiments.report", "sidechannel.experiments.compare"}


@pytest.mark.parametrize("name", ["config.json", "metrics.jsonl", "summary.json", "predictions.npz", "checkpoint.pt", "failed.json"])
def test_only_runs_spells_a_run_file_name(name):
    spelled = [str(p.relative_to(SRC)) for p in MODULES.values() if re.search(rf"[\"']{re.escape(name)}[\"']", p.read_text())]
    assert spelled == ["runs.py"]


def test_the_command_line_starts_without_the_heavy_modules():
    # The rule of sidechannel/cli/__init__.py: heavy imports inside the command functions.
    code = "import sys, sidechannel.cli; print(sorted(m for m in ('torch', 'matplotlib', 'h5py') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


# --------------------------------------------------------------------------- docs/development.md's Layout

DOC = SRC.parents[1] / "docs" / "development.md"
FILE = re.compile(r"(?<![\w/.])[A-Za-z_]\w*\.py\b")


def _block(text: str) -> list[str]:
    """The lines of the Layout section's code block that describe src/sidechannel/."""
    section = text.split("\n## Layout\n", 1)[1]
    block = section.split("```\n", 2)[1]
    lines = block.splitlines()
    start = lines.index("src/sidechannel/")
    rest = lines[start + 1 :]
    end = next((i for i, line in enumerate(rest) if line and not line.startswith(" ")), len(rest))
    return rest[:end]


def _listed(text: str) -> list[str]:
    """The entries the block names, in order: `x.py` at the top, `folder/` for a folder (its
    __init__), `folder/x.py` for a file named on the folder's lines. A folder's lines are
    the one starting `  folder/` and those indented deeper under it; `  # ...` is a heading."""
    entries, folder = [], None
    for line in _block(text):
        body = line.strip()
        if not body or body.startswith("#"):
            folder = None if not line.startswith("   ") else folder
            continue
        if not line.startswith("   "):  # a new entry at the block's first level
            first = body.split()[0]
            folder = first if first.endswith("/") else None
            if folder:
                entries.append(folder)
        entries += [f"{folder or ''}{name}" for name in FILE.findall(body)]
    return entries


def _in_tree() -> set[str]:
    found = set()
    for path in MODULES.values():
        parts = path.relative_to(SRC).parts
        if len(parts) > 1:
            found.add(parts[0] + "/")
        if len(parts) == 1 or parts[-1] != "__init__.py":
            found.add("/".join(parts))
    return found


def test_the_layout_block_is_the_source_tree():
    names = _listed(DOC.read_text())
    assert len(names) == len(set(names)), f"named twice: {sorted({n for n in names if names.count(n) > 1})}"
    missing, extra = sorted(_in_tree() - set(names)), sorted(set(names) - _in_tree())
    assert not missing, f"docs/development.md's Layout does not list {missing}"
    assert not extra, f"docs/development.md's Layout lists {extra}, which src/sidechannel does not hold"


def _unit(module: str) -> str:
    parts = MODULES[module].relative_to(SRC).parts
    return parts[0] + "/" if len(parts) > 1 else parts[0]


def test_the_layout_block_lists_from_the_bottom_up():
    order = {name: i for i, name in enumerate(n for n in _listed(DOC.read_text()) if "/" not in n[:-1])}
    graph = _graph(top_level_only=False, allowed={})
    late = {
        f"{_unit(m)} imports {_unit(d)}"
        for m, deps in graph.items()
        if m != "sidechannel"  # the package's facade: its lazy Predictor
        for d in deps
        if order.get(_unit(d), -1) > order.get(_unit(m), len(order))  # one not listed: the test above says so
    }
    assert not late, "listed above what they import, in docs/development.md's Layout: " + ", ".join(sorted(late))


def test_the_reader_of_the_block():
    text = (
        "# x\n\n## Layout\n\n```\nsrc/sidechannel/\n  a.py       one     b.py  two (not c.txt)\n  # heading\n"
        "  pkg/       a folder: d.py e.py\n               f.py\n  g.py       last, after pkg/x.py\ntests/   t.py\n```\n"
    )
    assert _listed(text) == ["a.py", "b.py", "pkg/", "pkg/d.py", "pkg/e.py", "pkg/f.py", "g.py"]
