"""The fast preset (issue 20): its plan for each of Table II's problems, and the equal-time
Table I runs that `reproduce` adds where a comparison ran on an efficient network."""

from __future__ import annotations

import json

import numpy as np
import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from timed import table2_variant

import sidechannel.experiments.equal_time as equal_time
from sidechannel.experiments.compare import compare, plan
from sidechannel.experiments.launch import execute
from sidechannel.experiments.presets import PAPER_PROBLEMS, PRESETS
from sidechannel.experiments.report import write_report
from sidechannel.problems import get_problem
from sidechannel.runs import read_predictions, read_summary

LARGE = ("3d-block", "simulation", "col2d-f", "col2d-v", "col-arm")


@pytest.mark.parametrize("pid", PAPER_PROBLEMS)
def test_the_fast_plan_of_each_problem(tmp_path, pid):
    problem = get_problem(table2_variant(pid))
    fast = PRESETS["fast"]
    budget = fast.budget(problem.id)
    assert budget != fast.default, f"{problem.id} falls back to the default budget"
    meta, runs = plan(problem.id, tmp_path / "c", preset="fast")
    archs = [r.config.arch for r in runs]
    assert [a for a in archs if a.startswith("activation")] == ["activation:hidden=1000"]  # one width
    assert len(archs) == 5  # the paper's four families and the baseline
    for run in runs:
        c = run.config
        assert (c.online, c.schedule, c.precision) == (True, "cosine", "auto")
        assert c.augment is bool(problem.symmetries)  # no augmentation where the problem has no group
        assert c.warmup == c.steps // 50 and (c.steps, c.batch_size) == (budget.steps, budget.batch_size)
        assert c.val_size == c.test_size == budget.test_size
        # The large grids on their efficient network, the 20x20 ones on Table I's.
        assert c.spec == (problem.specs["efficient"] if pid in LARGE else problem.spec)
    assert not (tmp_path / "c").exists()  # planning creates nothing


def test_col2d_f_has_no_group_so_the_fast_preset_does_not_augment_it(tmp_path):
    problem = get_problem(table2_variant("col2d-f"))
    assert not problem.symmetries
    _, runs = plan(problem.id, tmp_path / "c", preset="fast")
    assert not any(r.config.augment for r in runs)


TINY = {"steps": 40, "train_size": 1000, "val_size": 120, "test_size": 150, "eval_every": 10, "eval_subset": 60, "time_limit": None}


def test_equal_time_trains_the_best_architecture_on_the_table1_network(tmp_path, monkeypatch):
    folder = tmp_path / "toy"
    # An "efficient" network of the toy problem: any spec other than its Table I one.
    compare(
        "toy-lookup-v1",
        folder,
        archs=["mixin", "stack"],
        overrides={**TINY, "spec": "C2/4s2-F8", "schedule": "cosine", "warmup": 8},
        progress=False,
        isolate=False,
        device="cpu",
    )
    costs = iter([{"step": 0.01, "evaluation": 0.1}, {"step": 0.04, "evaluation": 0.3}])  # efficient, then Table I
    monkeypatch.setattr(equal_time, "probe_costs", lambda *a, **k: next(costs))
    t_meta, runs = equal_time.plan_table1(folder, threads=1, device="cpu")
    best = min((read_summary(p) for p in folder.iterdir() if p.is_dir()), key=lambda s: s["val_error"])
    (run,) = runs
    assert run.path.parent == tmp_path / "toy-table1"
    assert run.config.arch == best["arch"] == t_meta["equal_time"]["arch"]
    assert run.config.spec == get_problem("toy-lookup-v1").spec
    # The efficient runs' CPU time on the CPU clock, the cosine over it; 40 steps x 0.01 / 0.04
    # = 10 steps should fill it: they set the evaluation interval and the warm-up (8 x 1/4),
    # and STEP_CAP times them caps the run.
    cfg = run.config
    assert cfg.time_limit == pytest.approx(best["cpu_seconds"]) and cfg.clock == "cpu" and cfg.schedule == "cosine-time"
    assert (cfg.steps, cfg.warmup, cfg.eval_every) == (equal_time.STEP_CAP * 10, 2, max(1, 10 // equal_time.EVALUATIONS))
    assert (cfg.test_size, cfg.val_size, cfg.seed) == (150, 120, 0)
    # Planned again, the stored probe is reused (a rerun resumes the same plan).
    run.path.parent.mkdir()
    (run.path.parent / "compare.json").write_text(json.dumps(t_meta))
    again = equal_time.plan_table1(folder, threads=1, device="cpu")  # the iterator is spent: a probe would fail
    assert again[1][0].config == cfg
    # A plan made before the rule (no "rule" stored) keeps its own: the probed steps, the
    # preset's schedule (the quick preset's: constant; the fast preset's: a cosine over them),
    # CAP times the CPU time.
    old = {**t_meta, "equal_time": {k: v for k, v in t_meta["equal_time"].items() if k != "rule"}}
    (run.path.parent / "compare.json").write_text(json.dumps(old))
    before = equal_time.plan_table1(folder, threads=1, device="cpu")[1][0].config
    assert (before.steps, before.schedule, before.warmup) == (10, "constant", 0)
    assert before.time_limit == pytest.approx(equal_time.CAP * best["cpu_seconds"])
    (run.path.parent / "compare.json").write_text(json.dumps(t_meta))
    execute(runs, threads=1, progress=False, isolate=False)
    write_report(run.path.parent)
    lines = equal_time.equal_time_section([(folder, run.path.parent)])
    (row,) = [line for line in lines if line.startswith("| Toy lookup")]
    cells = [c.strip() for c in row.strip("|").split("|")]
    a = read_summary(folder / run.path.name)
    b = read_summary(run.path)
    assert cells[1] == f"`{best['arch']}`" and cells[6] == f"{a['steps']:,}" and cells[10] == f"{b['steps']:,}"
    # The two networks were tested on the same examples: the paired test is defined.
    (_, ta), (_, tb) = read_predictions(folder / run.path.name), read_predictions(run.path)
    assert np.array_equal(ta, tb) and cells[-1] != "-"


def test_a_comparison_on_the_table1_network_gets_no_equal_time_runs(tmp_path):
    compare("toy-lookup-v1", tmp_path / "c", archs=["mixin"], overrides={**TINY, "steps": 10}, progress=False, isolate=False, device="cpu")
    assert equal_time.plan_table1(tmp_path / "c", threads=1, device="cpu") is None


def test_the_table1_runs_take_the_reproductions_seeds_not_every_seed_the_best_cell_gained(tmp_path, monkeypatch):
    # The best cell gets seeds 1 and 2 later (`compare --add`); a `reproduce` asked for seed 0 again
    # must not plan two more Table I runs of the efficient run's CPU time each.
    folder = tmp_path / "toy"
    for seeds, add in (([0], False), ([1, 2], True)):
        compare(
            "toy-lookup-v1",
            folder,
            archs=["mixin"],
            seeds=seeds,
            overrides={**TINY, "steps": 10, "spec": "C2/4s2-F8"},
            progress=False,
            isolate=False,
            device="cpu",
            add=add,
        )
    monkeypatch.setattr(equal_time, "probe_costs", lambda *a, **k: {"step": 0.01, "evaluation": 0.1})
    _, runs = equal_time.plan_table1(folder, threads=1, device="cpu", seeds=[0])
    assert [r.config.seed for r in runs] == [0]
    _, runs = equal_time.plan_table1(folder, threads=1, device="cpu", seeds=[2, 7])  # 7: never run, left out
    assert [r.config.seed for r in runs] == [2]
    _, runs = equal_time.plan_table1(folder, threads=1, device="cpu")
    assert [r.config.seed for r in runs] == [0, 1, 2]
    assert equal_time.plan_table1(folder, threads=1, device="cpu", seeds=[7]) is None  # nothing finished to match
