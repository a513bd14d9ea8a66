"""The recipe comparison: both recipes train under one budget, the report and figure are written."""

from __future__ import annotations

import json

import pytest
from runners import in_process

from sidechannel.errors import UserError
from sidechannel.experiments.probe import STEP_CAP
from sidechannel.experiments.recipes import plan_machine, recipe_comparison, recipe_overrides, step_budget
from sidechannel.problems import get_problem


def test_recipes_are_what_they_say():
    block, fixed = get_problem("2d-block"), get_problem("col2d-f")
    assert recipe_overrides("paper", block, 100) == {
        "precision": "fp32",
        "online": False,
        "augment": False,
        "schedule": "constant",
        "warmup": 0,
    }
    fast = recipe_overrides("fast", block, 100)
    assert fast["online"] and fast["augment"] and fast["schedule"] == "cosine" and fast["warmup"] == 2
    assert recipe_overrides("fast", fixed, 100)["augment"] is False  # no symmetry group: no augmentation


@pytest.mark.studies
def test_a_recipe_comparison_writes_its_report(tmp_path):
    path = recipe_comparison(
        "2d-block",
        tmp_path / "r",
        archs=["mixin"],
        seconds=2,
        batch_size=32,
        spec="C3/4-M2-F16",
        train_size=2000,
        test_size=300,
        isolate=False,
    )
    text = path.read_text()
    assert text.count("| paper | mixin | 0 |") == 1 and text.count("| fast | mixin | 0 |") == 1
    assert "warm-up + cosine over the time budget" in text
    assert (tmp_path / "r" / "recipes.png").stat().st_size > 0
    fast = json.loads((tmp_path / "r" / "fast" / "mixin" / "2d-block-v1__mixin__0" / "summary.json").read_text())
    assert fast["recipe"]["online"] and fast["recipe"]["augment"] and fast["recipe"]["schedule"] == "cosine-time"
    paper = json.loads((tmp_path / "r" / "paper" / "mixin" / "2d-block-v1__mixin__0" / "summary.json").read_text())
    # Both arms run the whole budget: the clock stops both (the fast arm's cosine follows it),
    # unless the fast arm's step came out more than STEP_CAP times cheaper than probed.
    assert paper["status"] == "time limit" and paper["cpu_seconds"] >= 2
    assert fast["status"] == "time limit" and fast["cpu_seconds"] >= 2 or fast["steps"] == STEP_CAP * fast_steps(tmp_path / "r")


def fast_steps(out):
    plan = json.loads((out / "plan.json").read_text())
    return step_budget(plan["seconds"], plan["costs"]["fast mixin"])


def test_a_plan_from_another_machine_is_refused_before_any_work(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "plan.json").write_text(
        json.dumps({"seconds": 2.0, "clock": "cpu", "machine": "Some Other CPU, 64 cores, bf16 native", "overrides": {}, "costs": {}})
    )
    with pytest.raises(UserError, match="was planned on Some Other CPU"):
        recipe_comparison("2d-block", out, archs=["mixin"], seconds=2, isolate=False)
    assert sorted(p.name for p in out.iterdir()) == ["plan.json"]
    assert plan_machine().endswith(("bf16 native", "bf16 emulated"))


def test_bad_recipe_arguments_are_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    proc = in_process(monkeypatch, capsys, "recipes", "2d-block", "--arch", "nope")
    assert proc.returncode == 2 and "unknown architecture" in proc.stderr and "Traceback" not in proc.stderr
