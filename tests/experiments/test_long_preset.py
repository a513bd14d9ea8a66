"""The `long` preset: every architecture of a problem gets the same CPU seconds (steps only
a cap, set with the warm-up and the evaluations from a probe of its step), the project's
own architectures run beside the paper's, and Table II chooses among all of them."""

from __future__ import annotations

import json

import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from timed import table2_variant, use_tiny_timed_preset

import sidechannel.experiments.equal_time as equal_time
from sidechannel.experiments.compare import compare, plan
from sidechannel.experiments.presets import PAPER_PROBLEMS
from sidechannel.experiments.probe import EVALUATIONS, STEP_CAP
from sidechannel.experiments.report import table_rows, write_table2
from sidechannel.models import build_model
from sidechannel.problems import get_problem
from sidechannel.runs import read_summary, run_name

SECONDS = {"2d-block": 600, "2d-indep": 600, "3d-block": 1800, "simulation": 1800, "col2d-f": 1800, "col2d-v": 1800, "col-arm": 3600}


@pytest.mark.parametrize("pid", PAPER_PROBLEMS)
def test_the_long_plan_gives_every_architecture_the_same_cpu_seconds(tmp_path, pid):
    problem = get_problem(table2_variant(pid))
    _, nominal = plan(problem.id, tmp_path / "c", preset="long")
    archs = [r.config.arch for r in nominal]
    deconv = "activation-deconv:out_act=relu" if pid == "simulation" else "activation-deconv"  # plateaus.md: sigmoid stays at chance there
    assert {"activation:hidden=1000", "baseline", "mixin", "kernel", deconv, "film"} <= set(archs)
    assert any(a.startswith("hybrid") for a in archs) and any(a.startswith("stack") for a in archs)
    # The point map where the side channel is a start and a goal in the grid (it starts on their segment).
    assert ("activation-points:points=32,init=segment" in archs) == (pid in {"2d-block", "2d-indep", "3d-block", "simulation"})
    # Where it is a position and a velocity, the point map started along the ray, the side channel in the head too.
    assert ("activation-points:init=ray,heights=1,mix=1" in archs) == (pid == "col2d-v")
    # Two architectures whose steps cost 1:4, as a probe would have measured them.
    costs = {a: {"step": 0.01 if i % 2 else 0.04, "evaluation": 0.5} for i, a in enumerate(archs)}
    meta, runs = plan(problem.id, tmp_path / "c", preset="long", costs=costs)
    assert meta["costs"] == costs
    for run in runs:
        c = run.config
        assert (c.time_limit, c.clock, c.schedule, c.precision, c.online) == (SECONDS[pid], "cpu", "cosine-time", "fp32", True)
        fits = int((SECONDS[pid] - EVALUATIONS * 0.5) / costs[c.arch]["step"])  # steps the budget holds, by hand
        assert (c.steps, c.warmup, c.eval_every) == (STEP_CAP * fits, fits // 50, fits // EVALUATIONS)
    assert not (tmp_path / "c").exists()  # planning creates nothing


def test_an_explicit_step_budget_replaces_the_cpu_seconds(tmp_path):
    """The budget rule: --steps alone is the whole budget, so the CPU seconds lift and the
    cosine follows the steps; with --time-limit too, both hold and the probe sets the rest."""
    costs = {a: {"step": 0.01, "evaluation": 0.1} for a in ("mixin",)}
    meta, runs = plan("2d-block", tmp_path / "c", preset="long", archs=["mixin"], overrides={"steps": 600}, costs=costs)
    c = runs[0].config
    assert (c.steps, c.time_limit, c.schedule, c.eval_every, c.warmup) == (600, None, "cosine", 600 // EVALUATIONS, 600 // 50)
    assert meta["preset"]["budget"]["cpu_seconds"] is None and "costs" not in meta  # nothing probed: no seconds to turn into steps
    _, runs = plan("2d-block", tmp_path / "c", preset="long", archs=["mixin"], overrides={"steps": 77, "time_limit": 300.0}, costs=costs)
    c = runs[0].config
    fits = int((300 - EVALUATIONS * 0.1) / 0.01)  # steps the 300 s hold, by hand
    assert (c.steps, c.time_limit, c.clock, c.schedule, c.eval_every) == (77, 300.0, "cpu", "cosine-time", fits // EVALUATIONS)


def test_a_timed_comparison_probes_once_and_table2_chooses_among_all(tmp_path, monkeypatch):
    probed = use_tiny_timed_preset(monkeypatch)
    folder = tmp_path / "c"
    kwargs = dict(preset="tiny-long", archs=["mixin", "film"], progress=False, isolate=False, device="cpu")
    results = compare("toy-lookup-v1", folder, **kwargs)
    assert sorted(probed) == ["film", "mixin"]
    for summary in results:
        assert summary["status"] == "time limit"  # the clock, not the cap, ended it
        assert 1.5 <= summary["cpu_seconds"] < 1.5 + 2.0  # the budget, plus at most an evaluation's overshoot
        assert summary["machine"]
    saved = json.loads((folder / "compare.json").read_text())
    compare("toy-lookup-v1", folder, **kwargs)  # a re-run reuses the runs and plans them from the kept costs
    assert sorted(probed) == ["film", "mixin"]
    assert json.loads((folder / "compare.json").read_text())["costs"] == saved["costs"]

    path = write_table2([folder], tmp_path / "table2.md")
    _, rows, _ = table_rows(folder)
    best = min(rows, key=lambda r: r["val_error"])
    line = next(x for x in path.read_text().splitlines() if x.startswith("| Toy"))
    ours = line.split(" | ")[6]  # problem, five families, then ours
    assert f"`{best['arch']}`" in ours and "[" in ours
    assert "1.5 CPU s" in line


def test_the_equal_time_runs_of_a_timed_comparison_probe_and_plan(tmp_path, monkeypatch):
    # The long preset's runs decay over their CPU seconds (cosine-time), so the equal-time
    # probe must carry the time budget too: without it the probe's config was refused
    # ("cosine-time ... give a time_limit too") after all of 3D Block's runs had finished.
    use_tiny_timed_preset(monkeypatch)
    folder = tmp_path / "c"
    overrides = {"spec": "C2/4s2-F8"}  # an "efficient" network: any spec but the toy's Table I one
    compare("toy-lookup-v1", folder, preset="tiny-long", archs=["mixin"], overrides=overrides, progress=False, isolate=False, device="cpu")
    t_meta, runs = equal_time.plan_table1(folder, threads=1, device="cpu")  # the real probe, not a stand-in
    (run,) = runs
    efficient = read_summary(folder / run_name("toy-lookup-v1", "mixin", 0))
    assert run.config.spec == get_problem("toy-lookup-v1").spec
    assert run.config.schedule == "cosine-time" and run.config.clock == "cpu"
    assert run.config.time_limit == pytest.approx(efficient["cpu_seconds"])
    assert t_meta["equal_time"]["rule"] == "cpu-time"


@pytest.mark.parametrize("pid", PAPER_PROBLEMS)
def test_every_architecture_of_the_long_plan_builds_on_its_problem(tmp_path, pid):
    """An option a model refuses for its problem (a point map started on a side channel too
    short for it, say) fails here, not in a campaign's first probe."""
    problem = get_problem(table2_variant(pid))
    _, runs = plan(problem.id, tmp_path / "c", preset="long")
    for run in runs:
        c = run.config
        model = build_model(c.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=c.spec)
        assert sum(p.numel() for p in model.parameters()) > 0, c.arch
