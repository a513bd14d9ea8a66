"""The budget rule (a --steps or --epochs given without --time-limit is the whole budget: a
preset's time lifts), the line a command prints before its runs, and the progress a log
gets where there is no terminal (FORCE_COLOR or not): a line per run at its evaluations, at
most every PLAIN_EVERY seconds, and one at its end with the step it really stopped at; a run
the clock stopped logs its last step, and a comparison none of whose runs logged one still
gets its report."""

from __future__ import annotations

import io
import json
from dataclasses import replace

import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from rich.console import Console
from timed import use_tiny_timed_preset

import sidechannel.experiments.compare as compare_module
import sidechannel.experiments.launch as launch
from sidechannel.config import TrainConfig
from sidechannel.experiments.compare import compare, plan
from sidechannel.experiments.launch import PlannedRun, RunBoard, budget_line
from sidechannel.experiments.presets import PRESETS, Budget
from sidechannel.runs import append_metrics, read_metrics
from sidechannel.train import _Progress, train

CAP = 1e-4  # seconds: a time cap no step fits in, so that a run under it stops at its first or second step on any machine


@pytest.mark.parametrize(
    "given, steps, time_limit",
    [
        ({}, 1500, 150.0),  # the preset's own budget: its steps, and its 150 s safety net
        ({"steps": 500}, 500, None),  # the user's steps are the budget: the cap lifts
        ({"epochs": 2.0}, 1500, None),  # so are the user's epochs
        ({"steps": 500, "time_limit": 60.0}, 500, 60.0),  # both given: whichever comes first
        ({"time_limit": 60.0}, 1500, 60.0),  # a time limit alone replaces the preset's, its steps kept
    ],
)
def test_the_budget_rule_on_a_preset_with_a_time_cap(tmp_path, given, steps, time_limit):
    assert (PRESETS["quick"].default.steps, PRESETS["quick"].default.time_limit) == (1500, 150.0)
    _, runs = plan("2d-block", tmp_path / "c", preset="quick", archs=["mixin"], overrides=given)
    assert (runs[0].config.steps, runs[0].config.time_limit) == (steps, time_limit)


def use_capped_preset(monkeypatch) -> None:
    """Register `tiny-capped`: 30 steps on Toy lookup, with a time cap (CAP) no step fits in."""
    budget = Budget(steps=30, batch_size=16, train_size=200, test_size=50, eval_every=1, eval_subset=50, smooth=3, time_limit=CAP)
    monkeypatch.setitem(compare_module.PRESETS, "tiny-capped", replace(PRESETS["quick"], name="tiny-capped", default=budget))


def test_an_explicit_steps_runs_them_all_under_a_preset_with_a_time_cap(tmp_path, monkeypatch, capsys):
    use_capped_preset(monkeypatch)
    kwargs = dict(preset="tiny-capped", archs=["mixin"], progress=False, isolate=False, device="cpu", threads=1)
    capped = compare("toy-lookup-v1", tmp_path / "capped", **kwargs)[0]
    err = capsys.readouterr().err
    assert capped["status"] == "time limit" and capped["steps"] < 30  # the control: the cap stops it
    assert "each run stops at 30 steps or 0.0001 s of wall time, whichever comes first; 1 torch thread per run, 1 at once" in err
    assert f"[toy-lookup-v1__mixin__0] done at {capped['steps']}/30 steps (time limit) in " in err

    given = compare("toy-lookup-v1", tmp_path / "given", overrides={"steps": 30}, **kwargs)[0]
    err = capsys.readouterr().err
    assert given["status"] == "done" and given["steps"] == 30
    assert json.loads((tmp_path / "given" / "toy-lookup-v1__mixin__0" / "config.json").read_text())["time_limit"] is None
    assert "each run stops at 30 steps; 1 torch thread per run, 1 at once" in err
    assert "[toy-lookup-v1__mixin__0] done at 30/30 steps in " in err


def test_the_start_line_names_each_budget():
    def run(problem, **fields):
        return PlannedRun(TrainConfig(problem=problem, **fields), launch.Path("/c") / f"{problem}__{len(fields)}")

    same = [run("2d-block-v1", steps=500), run("2d-block-v1", steps=500)]
    assert budget_line(same) == "each run stops at 500 steps"
    timed = [run("3d-block-v1", steps=2400, time_limit=1800.0, clock="cpu"), run("3d-block-v1", steps=9600, time_limit=1800.0, clock="cpu")]
    assert budget_line(timed) == "each run stops at 2,400-9,600 steps or 1,800 CPU s, whichever comes first"
    mixed = [run("2d-block-v1", steps=500), run("col-arm-v1", epochs=2.0, time_limit=90.0)]
    assert budget_line(mixed) == (
        "each run stops at 500 steps (2d-block-v1); 2 epochs or 90 s of wall time, whichever comes first (col-arm-v1)"
    )


def _planned(tmp_path) -> PlannedRun:
    cfg = TrainConfig(problem="toy-lookup-v1", arch="stack", steps=4000, time_limit=1800.0, clock="cpu")
    path = tmp_path / "c" / "toy-lookup-v1__stack__0"
    path.mkdir(parents=True)
    return PlannedRun(cfg, path)


def _row(step: int) -> dict:
    return {"step": step, "examples": 32 * step, "time": 500.0, "cpu_time": 412.3, "loss": 0.2, "val_error": 0.13, "smoothed_error": 0.124}


SUMMARY = {"steps": 1400, "status": "time limit", "seconds": 1801.2, "val_error": 0.12, "test_error": 0.13}


def test_a_log_gets_a_line_per_evaluation_at_most_every_so_often_and_one_at_the_end(tmp_path, monkeypatch, capsys):
    run = _planned(tmp_path)
    board = RunBoard([run], live=True)  # asked for live progress, but stderr is no terminal here: plain lines
    board.set(run, "running")
    append_metrics(run.path, _row(1200))
    board.refresh()
    append_metrics(run.path, _row(1300))
    board.refresh()  # a second evaluation within PLAIN_EVERY seconds of the first line: held back
    monkeypatch.setattr(launch, "PLAIN_EVERY", 0.0)
    board.refresh()  # its turn now
    board.set(run, "done", summary=SUMMARY)
    board.close()
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("[toy")]
    assert lines == [
        "[toy-lookup-v1__stack__0] running",
        "[toy-lookup-v1__stack__0] 1,200/4,000 steps  val 12.4%  412 CPU s of 1,800",
        "[toy-lookup-v1__stack__0] 1,300/4,000 steps  val 12.4%  412 CPU s of 1,800",
        "[toy-lookup-v1__stack__0] done at 1,400/4,000 steps (time limit) in 1,801 s; validation 12.0%, test 13.0%",
    ]


def test_the_live_display_ends_on_the_step_a_run_stopped_at_and_why(tmp_path, monkeypatch):
    screen = io.StringIO()
    monkeypatch.setattr(launch, "Console", lambda **kwargs: Console(file=screen, force_terminal=True, color_system=None, width=200))
    monkeypatch.setattr(launch, "live_display", lambda console, stream: True)  # stderr a terminal
    run = _planned(tmp_path)
    board = RunBoard([run], live=True)
    assert board.enabled  # a terminal: the live display
    board.set(run, "running")
    append_metrics(run.path, _row(1200))
    board.refresh()
    board.set(run, "done", summary=SUMMARY)
    task = board.progress.tasks[board.rows[run.path]]
    assert (task.completed, task.total, task.fields["note"], task.fields["state"]) == (1400, 4000, "time limit", "done")
    board.close()
    last = screen.getvalue().rsplit("all runs", 1)[1]  # the last frame: not 4000/4000
    assert "1400/4000 time limit" in last and "4000/4000" not in last


def test_force_color_on_a_log_keeps_plain_lines(tmp_path, monkeypatch):
    """FORCE_COLOR (set by CI services) makes rich take any stream for a terminal; the live
    display would then write frame after frame into the log."""
    monkeypatch.setenv("FORCE_COLOR", "1")
    assert Console(stderr=True).is_terminal  # rich's own reading, on pytest's captured stderr
    board = RunBoard([_planned(tmp_path)], live=True)
    assert (board.enabled, board.plain) == (False, True)
    board.close()
    bar = _Progress(10, 0, enabled=True, label="run", note=str)  # train's own bar reads stdout the same way
    assert (bar.live, bar.plain) == (False, True)


TOY = dict(problem="toy-lookup-v1", arch="mixin", train_size=200, val_size=50, test_size=50, batch_size=16, eval_subset=50, device="cpu")


def test_a_run_the_clock_stops_logs_the_step_it_stopped_at(tmp_path):
    cfg = TrainConfig(**TOY, steps=10**6, eval_every=10**6, time_limit=0.3)  # no evaluation before the clock stops it
    summary = train(cfg, tmp_path / "r", progress=False)
    rows = read_metrics(tmp_path / "r")
    assert summary["status"] == "time limit" and 0 < summary["steps"] < 10**6
    assert [row["step"] for row in rows] == [summary["steps"]]  # the curve ends where the run did


def test_a_comparison_whose_runs_all_stopped_before_their_first_step_gets_its_report(tmp_path):
    kwargs = dict(archs=["mixin", "baseline"], progress=False, isolate=False, device="cpu", threads=1)
    fields = {k: v for k, v in TOY.items() if k not in ("problem", "arch", "device")}
    compare("toy-lookup-v1", tmp_path / "c", overrides={**fields, "steps": 30, "eval_every": 10, "time_limit": 1e-9}, **kwargs)
    for arch in ("mixin", "baseline"):
        assert json.loads((tmp_path / "c" / f"toy-lookup-v1__{arch}__0" / "summary.json").read_text())["steps"] == 0
        assert not (tmp_path / "c" / f"toy-lookup-v1__{arch}__0" / "metrics.jsonl").exists()
    assert (tmp_path / "c" / "report.md").is_file() and (tmp_path / "c" / "learning_curves.png").is_file()


def test_the_probes_of_a_budget_in_cpu_seconds_are_plain_lines_under_no_progress(tmp_path, monkeypatch, capsys):
    """Before the runs and their board, a line each, --no-progress too (it said nothing there)."""
    use_tiny_timed_preset(monkeypatch)
    probed = []
    monkeypatch.setattr(compare_module, "probe_costs", lambda pid, arch, *a, **k: probed.append(arch) or {"step": 1e-3, "evaluation": 1e-3})

    class Planned(Exception):
        pass

    def no_runs(runs, **kwargs):
        raise Planned  # planned and probed: the runs themselves are not this test's

    monkeypatch.setattr(compare_module, "execute", no_runs)
    with pytest.raises(Planned):
        compare(
            "toy-lookup-v1", tmp_path / "c", preset="tiny-long", archs=["mixin"], progress=False, isolate=False, device="cpu", threads=1
        )
    assert probed == ["mixin"]
    assert "toy-lookup-v1: probing a step of mixin (1.5 CPU s a run)" in capsys.readouterr().err.splitlines()
