"""The package's structure as the style guide states it: modules depend one way (no
import cycle; the run folder's owner sits below the trainer), and the run folder's file
names are spelled in one module only."""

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


def _imports(path: Path, top_level_only: bool) -> set[str]:
    """The sidechannel modules `path` imports (`from sidechannel import x` counts as sidechannel.x if that is a module)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("sidechannel")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sidechannel"):
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in MODULES}
    return {m for m in found if m in MODULES}


MODULES = {_module(p): p for p in SRC.rglob("*.py")}


def _graph(top_level_only: bool) -> dict[str, set[str]]:
    # The package's own __init__ is the public facade (its lazy `Predictor` re-export), not a layer.
    return {m: _imports(p, top_level_only) - {m, "sidechannel"} for m, p in MODULES.items()}


def _reach(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for m in graph[todo.pop()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return seen


def test_the_run_folder_owner_sits_below_the_trainer():
    graph = _graph(top_level_only=False)  # function-level imports count too
    assert "sidechannel.runs" in graph["sidechannel.train"]
    below_runs = _reach(graph, "sidechannel.runs")
    for higher in ("train", "compare", "report", "plots", "recipes", "tune", "tune_report", "predict", "export", "cli"):
        assert f"sidechannel.{higher}" not in below_runs, f"runs imports sidechannel.{higher}"


def test_module_level_imports_have_no_cycle():
    graph = _graph(top_level_only=True)
    # A package's __init__ importing its own submodules (registries) is not a cycle of concern.
    for m in graph:
        graph[m] = {d for d in graph[m] if not (m.startswith(d + ".") and MODULES[d].name == "__init__.py")}
    cyclic = sorted(m for m in graph if m in _reach(graph, m))
    assert not cyclic, f"import cycles through {', '.join(cyclic)}"


@pytest.mark.parametrize("name", ["config.json", "metrics.jsonl", "summary.json", "predictions.npz", "checkpoint.pt", "failed.json"])
def test_only_runs_spells_a_run_file_name(name):
    spelled = [str(p.relative_to(SRC)) for p in MODULES.values() if re.search(rf"[\"']{re.escape(name)}[\"']", p.read_text())]
    assert spelled == ["runs.py"]


def test_the_command_line_starts_without_the_heavy_modules():
    # The rule of sidechannel/cli/__init__.py: heavy imports inside the command functions.
    code = "import sys, sidechannel.cli; print(sorted(m for m in ('torch', 'matplotlib', 'h5py') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
