"""benchmarks/gpu_check.py without a GPU: one line per skipped part, exit 0, no results
file unless asked for; `--cpu-smoke` runs its parts 2 and 3 in miniature through the real
trainer, and its JSON holds what the GPU check's would."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sidechannel.experiments.presets import PRESETS
from sidechannel.models import arch_family, list_models
from sidechannel.problems import get_problem

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "gpu_check.py"
SKIPS = (
    "no CUDA device: skipping the CUDA and AMP tests",
    "no CUDA device: skipping the steps-per-second table",
    "no CUDA device: skipping the paper-length 2D Block run",
)


def _check(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": ""}  # the same on a machine with a GPU
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300, env=env, cwd=SCRIPT.parents[1])


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("benchmarks_gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


@pytest.mark.processes
def test_without_a_gpu_every_part_says_it_is_skipped_and_no_results_file_is_written(tmp_path):
    results = SCRIPT.parent / "results" / "gpu_check.json"
    before = results.stat().st_mtime_ns if results.exists() else None
    done = _check()
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    for skip in SKIPS:
        assert lines.count(skip) == 1, done.stdout
    assert "not writing benchmarks/results/gpu_check.json" in done.stdout
    assert (results.stat().st_mtime_ns if results.exists() else None) == before


@pytest.mark.processes
def test_cpu_smoke_runs_parts_2_and_3_through_the_trainer(tmp_path):
    out = tmp_path / "check.json"
    done = _check("--cpu-smoke", "--json", str(out))
    assert done.returncode == 0, done.stdout + done.stderr
    for skip in SKIPS:
        assert skip in done.stdout.splitlines()
    result = json.loads(out.read_text())
    meta = result["meta"]
    assert meta["mode"] == "cpu-smoke" and meta["device"] == "cpu" and meta["gpu"] is None
    assert meta["torch"] and "cores" in meta["machine"] and "cuda" in meta
    assert result["skipped"] == list(SKIPS) and result["tests"] is None and result["ok"] is True

    # Two architectures on each of the three networks, bf16 and fp32: 12 cells, each timed.
    speed = result["speed"]
    assert len(speed) == 12 and all("error" not in r for r in speed)
    block, col = get_problem("2d-block"), get_problem("col2d-v")
    networks = {(r["problem"], r["network"], r["spec"]) for r in speed}
    assert networks == {(block.id, "Table I", block.spec), (col.id, "efficient", col.specs["efficient"]), (col.id, "Table I", col.spec)}
    archs = {r["arch"] for r in speed}
    assert len(archs) == 2 and {arch_family(a) for a in archs} <= set(list_models())
    assert all(a == "activation:hidden=1000" for a in archs if arch_family(a) == "activation")
    assert {r["precision"] for r in speed} == {"bf16", "fp32"}
    for r in speed:
        assert r["steps_per_second"] * r["ms_per_step"] == pytest.approx(1e3)
        assert r["examples_per_second"] == pytest.approx(r["steps_per_second"] * r["batch"])
        assert r["params"] > 0 and r["loss"] > 0

    # The paper run: the paper preset's batch and training recipe, cut to 20 steps.
    paper = result["paper_run"]
    assert paper["problem"] == block.id and paper["arch"] == "activation:hidden=1000"
    assert paper["steps"] == paper["steps_target"] == 20 and paper["status"] == "done"
    assert paper["batch"] == PRESETS["paper"].budget(block.id).batch_size
    assert 0 <= paper["test_error"] <= 1 and paper["paper_error"] == block.paper_errors["activation"]
    assert paper["seconds_for_all_steps"] == pytest.approx(paper["steps_target"] / paper["steps_per_second"])


@pytest.mark.parametrize(
    ("line", "counts"),
    [
        ("54 passed, 831 deselected in 40.12s", {"passed": 54, "failed": 0, "skipped": 0, "errors": 0}),
        ("2 failed, 50 passed, 1 skipped, 831 deselected, 1 error in 41.0s", {"passed": 50, "failed": 2, "skipped": 1, "errors": 1}),
        ("3 errors in 2.00s", {"passed": 0, "failed": 0, "skipped": 0, "errors": 3}),
    ],
)
def test_pytest_counts_read_pytests_last_line(script, line, counts):
    assert script.pytest_counts(line) == counts
