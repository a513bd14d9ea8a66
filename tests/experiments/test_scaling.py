"""`sidechannel scaling`: test error against CPU time per architecture, a power law fitted
to it, and where that law reaches the paper's best cell."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import toy_problem
from cli_batch import run_many
from timed import use_tiny_timed_preset
from typer.testing import CliRunner

from sidechannel.cli import app
from sidechannel.errors import UserError
from sidechannel.experiments import scaling as scaling_module
from sidechannel.experiments.scaling import (
    DOES_NOT_CROSS,
    HORIZON,
    PowerLaw,
    _reach_text,
    budget_name,
    crossing,
    fit_power_law,
    parse_budgets,
    scaling,
)
from sidechannel.runs import read_predictions, read_summary

# --------------------------------------------------------------------------- the fit


def test_the_fit_recovers_a_hand_made_power_law_and_its_crossing():
    a, b = 3.7, 0.42
    t = np.array([225.0, 900.0, 1800.0, 3600.0])
    law = fit_power_law(t, a * t**-b)
    assert law.a == pytest.approx(a, rel=1e-9) and law.b == pytest.approx(b, rel=1e-9) and law.points == 4
    target = 0.05
    by_hand = (a / target) ** (1 / b)  # a * t^-b = target solved for t
    assert by_hand < HORIZON * 3600
    assert crossing(law, target, largest=3600) == pytest.approx(by_hand, rel=1e-9)
    # Three seeds per budget, scattered by the same factors around the law at each: the
    # least-squares line in logs goes through the law.
    t3 = np.repeat(t, 3)
    scatter = np.tile([0.8, 1.0, 1.25], 4)
    noisy = fit_power_law(t3, a * t3**-b * scatter)
    assert noisy.b == pytest.approx(b, rel=1e-9) and noisy.a == pytest.approx(a * math.exp(np.log(scatter).mean()), rel=1e-9)


def test_a_flat_or_rising_curve_or_a_far_crossing_does_not_cross():
    t = np.array([1.0, 4.0, 16.0])
    flat = fit_power_law(t, [0.1, 0.1, 0.1])
    assert flat.b == pytest.approx(0.0, abs=1e-12)
    assert crossing(flat, 0.05, largest=16) is None
    rising = fit_power_law(t, 0.1 * t**0.2)
    assert rising.b == pytest.approx(-0.2) and crossing(rising, 0.05, largest=16) is None
    # A slow fall: the crossing at (a / target)^(1/b) lies beyond HORIZON times the largest budget (a plateau).
    slow = PowerLaw(a=1.0, b=0.1, points=3)
    assert (1.0 / 0.5) ** 10 == 1024 and crossing(slow, 0.5, largest=1024 / (HORIZON / 2)) == pytest.approx(1024)
    assert crossing(slow, 0.5, largest=1024 / (2 * HORIZON)) is None
    assert crossing(PowerLaw(a=1.0, b=1e-300, points=3), 0.5, largest=1.0) is None  # no overflow on a slope near 0
    # A nearly flat fit below the target "crosses" it at exp(-877) s, which a float holds as 0:
    # no crossing time, and the text says it was below the target before any budget.
    below = PowerLaw(a=0.018, b=0.003, points=3)
    assert math.exp((math.log(0.018) - math.log(0.25)) / 0.003) == 0.0 and crossing(below, 0.25, largest=2.0) is None
    assert _reach_text(below, None, 0.25, [0.25, 0.5, 2.0]) == "below it already, from before the smallest budget"
    assert _reach_text(slow, None, 0.5, [1.0, 2.0]) == DOES_NOT_CROSS


def test_runs_at_zero_error_are_left_out_of_the_fit():
    t = np.array([1.0, 2.0, 4.0, 8.0])
    law = fit_power_law(t, [0.2 * 1.0**-0.5, 0.2 * 2.0**-0.5, 0.0, 0.2 * 8.0**-0.5])
    assert law.points == 3 and law.b == pytest.approx(0.5)
    assert fit_power_law([1.0, 2.0], [0.1, 0.0]) is None  # one usable point
    assert fit_power_law([2.0, 2.0], [0.1, 0.2]) is None  # no spread in time


def test_budgets_are_sorted_and_named_as_folders():
    assert parse_budgets("1800, 225,900") == [225.0, 900.0, 1800.0]
    assert parse_budgets([0.5, 1, 4]) == [0.5, 1.0, 4.0]
    assert [budget_name(s) for s in (225.0, 0.5, 1800)] == ["cpu225", "cpu0.5", "cpu1800"]


# --------------------------------------------------------------------------- the command line

CLI_ERRORS = [
    (["no-such-problem", "--arch", "mixin", "--budgets", "225,900,1800"], "unknown problem 'no-such-problem'"),
    (["2d-block", "--arch", "bogus", "--budgets", "225,900,1800"], "unknown architecture 'bogus'"),
    (["2d-block", "--arch", "mixin", "--arch", "mixin", "--budgets", "225,900,1800"], "an architecture is named twice"),
    (["2d-block", "--arch", "mixin", "--budgets", "225,1800"], "2 budgets; a scaling law needs at least 3"),
    (["2d-block", "--arch", "mixin", "--budgets", "225,900,1000"], "span 4.44x"),
    (["2d-block", "--arch", "mixin", "--budgets", "0,900,1800"], "0 is not a budget"),
    (["2d-block", "--arch", "mixin", "--budgets", "-225,900,1800"], "-225 is not a budget"),
    (["2d-block", "--arch", "mixin", "--budgets", "225,inf,1800"], "inf is not a budget"),
    (["2d-block", "--arch", "mixin", "--budgets", "225,abc,1800"], "'abc' is not a number of CPU seconds"),
    (["2d-block", "--arch", "mixin", "--budgets", "225,225.0,1800"], "a budget is repeated"),
    (
        ["2d-block", "--arch", "mixin", "--budgets", "225,900,1800", "--preset", "quick"],
        "--preset quick: its budget for 2d-block-v1 is in steps",
    ),
    (["2d-block", "--arch", "mixin", "--budgets", "225,900,1800", "--preset", "huge"], "unknown preset 'huge'"),
    (["2d-block", "--arch", "mixin", "--budgets", "225,900,1800", "--jobs", "0"], "--jobs 0"),
    (["2d-block", "--arch", "mixin", "--budgets", "225,900,1800", "--seeds", "x"], "'x' is not a seed"),
    (["2d-block", "--arch", "mixin", "--budgets", "225,900,1800", "--reuse", "nowhere"], "--reuse nowhere: not a comparison folder"),
]


def test_bad_input_is_one_line_before_any_folder(tmp_path):
    cases = [(["scaling", *args, "--out", str(tmp_path / f"s{i}")], tmp_path) for i, (args, _) in enumerate(CLI_ERRORS)]
    for i, ((args, message), result) in enumerate(zip(CLI_ERRORS, run_many(cases))):
        assert result.returncode == 2, (args, result.stderr)
        assert message in result.stderr, (args, result.stderr)
        assert "Traceback" not in result.stderr and result.stderr.strip().count("\n") == 0, result.stderr
        assert not (tmp_path / f"s{i}").exists(), args
    # The library refuses the same before its folder lock leaves a folder behind.
    with pytest.raises(UserError, match="span 4x"):
        scaling("toy-lookup-v1", tmp_path / "lib", archs=["mixin"], budgets="1,2,4", progress=False)
    assert not (tmp_path / "lib").exists()


def test_the_command_passes_its_options_on(tmp_path, monkeypatch):
    seen = {}

    def fake(problem_id, out, **kw):
        seen.update(kw, problem=problem_id, out=out)
        path = tmp_path / "scaling.md"
        path.write_text("# Scaling\n")
        return path

    monkeypatch.setattr(scaling_module, "scaling", fake)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "table").mkdir()
    meta = {"problem": "toy-lookup-v1", "preset": {"name": "long"}, "config": {"time_limit": 900.0, "clock": "cpu"}, "costs": {"mixin": {}}}
    (tmp_path / "table" / "compare.json").write_text(json.dumps(meta))
    args = ["scaling", "toy-lookup", "--arch", "mixin", "--arch", "film", "--budgets", "1800,225,900", "--seeds", "0,1", "--jobs", "2"]
    result = CliRunner().invoke(app, [*args, "--threads", "1", "--no-progress", "--reuse", "table"])
    assert result.exit_code == 0, result.output
    assert seen["problem"] == "toy-lookup-v1" and str(seen["out"]) == "runs/scaling__toy-lookup-v1__long__0-1"
    assert (seen["archs"], seen["budgets"], seen["seeds"], seen["jobs"], seen["threads"]) == (
        ["mixin", "film"],
        [225, 900, 1800],
        [0, 1],
        2,
        1,
    )
    assert seen["preset"] == "long" and seen["progress"] is False and str(seen["reuse"]) == "table"


# --------------------------------------------------------------------------- a tiny study, end to end


@pytest.mark.studies
def test_a_tiny_scaling_study_fits_every_arch_and_a_rerun_reuses_its_runs(tmp_path, monkeypatch):
    probed = use_tiny_timed_preset(monkeypatch)
    monkeypatch.setattr(toy_problem.ToyLookup, "paper_errors", {"mixin": 0.3, "kernel": 0.25, "stack": None})
    archs, budgets = ["mixin", "baseline"], [0.25, 0.5, 2.0]
    out = tmp_path / "s"
    kwargs = dict(archs=archs, budgets="2,0.25,0.5", preset="tiny-long", progress=False, isolate=False, threads=1)
    path = scaling("toy-lookup-v1", out, **kwargs)
    assert sorted(probed) == ["baseline", "mixin"]  # each architecture probed once, for all budgets

    assert path == out / "scaling.md" and (out / "scaling.png").stat().st_size > 10_000
    record = json.loads((out / "scaling.json").read_text())
    assert record["paper_best"] == 0.25 and record["budgets"] == budgets
    assert set(record["fits"]) == set(archs)
    kept = {}
    for arch in archs:
        # A second method: numpy's lstsq on the runs' own files, errors counted by hand.
        t, e = [], []
        for seconds in budgets:
            run = out / budget_name(seconds) / f"toy-lookup-v1__{arch}__0"
            summary = read_summary(run)
            assert summary["status"] == "time limit" and summary["cpu_seconds"] >= seconds  # the CPU clock ended it
            pred, target = read_predictions(run)
            t.append(summary["cpu_seconds"])
            e.append(float(np.mean(pred != target)))
        # A run on the clock makes as many steps as the machine allows, so a toy run may reach
        # zero test error (150 examples); the study leaves such runs out of the fit (log 0).
        keep = [i for i in range(3) if e[i] > 0]
        kept[arch] = len(keep)
        fit = record["fits"][arch]
        assert fit["points"] == (len(keep) if len(keep) >= 2 else 0), e
        if len(keep) < 2:
            assert fit["a"] is None and fit["crossing_seconds"] is None
            continue
        (log_a, slope), *_ = np.linalg.lstsq(np.stack([np.ones(len(keep)), -np.log(np.array(t)[keep])], 1), np.log(np.array(e)[keep]))
        assert fit["a"] == pytest.approx(math.exp(log_a), rel=1e-6) and fit["b"] == pytest.approx(slope, rel=1e-6, abs=1e-9)
        if fit["crossing_seconds"] is not None:
            assert fit["a"] * fit["crossing_seconds"] ** -fit["b"] == pytest.approx(0.25)
            assert fit["crossing_seconds"] <= HORIZON * 2
        else:  # no fall, a crossing beyond the horizon, or one too early for a float (log t below about -745)
            log_t = (math.log(fit["a"]) - math.log(0.25)) / fit["b"] if fit["b"] > 0 else None
            assert log_t is None or log_t > math.log(HORIZON * 2) or math.exp(log_t) == 0.0
    report = path.read_text()
    assert report.count("| mixin | ") == 4 and report.count("| baseline | ") == 4  # three runs and a fit each
    assert ("fitted on 3 points" in report) == (3 in kept.values()) and "![" in report
    assert ("zero test error" in report) == any(n < 3 for n in kept.values())
    for seconds in budgets:
        assert (out / budget_name(seconds) / "report.md").exists()

    stamps = {p: p.stat().st_mtime_ns for p in out.glob("cpu*/*/summary.json")}
    assert len(stamps) == 6
    again = scaling("toy-lookup-v1", out, **kwargs)
    assert sorted(probed) == ["baseline", "mixin"]  # the kept costs plan the re-run: no new probe
    assert {p: p.stat().st_mtime_ns for p in out.glob("cpu*/*/summary.json")} == stamps  # no run trained again
    assert json.loads((out / "scaling.json").read_text())["fits"] == record["fits"] and again == path


@pytest.mark.studies
def test_a_study_reuses_a_finished_comparison_as_one_budget(tmp_path, monkeypatch):
    from sidechannel.experiments.compare import compare

    probed = use_tiny_timed_preset(monkeypatch)
    source = tmp_path / "table"
    compare("toy-lookup-v1", source, preset="tiny-long", archs=["mixin", "baseline"], progress=False, isolate=False, threads=1)
    assert sorted(probed) == ["baseline", "mixin"]
    kept = source / "toy-lookup-v1__mixin__0"

    # The comparison's budget (1.5 CPU s) is one of the study's; the other budgets are planned
    # from its probed costs (no new probe) and trained; its run of the study's architecture is
    # copied as it is, the other architecture's is not.
    out = tmp_path / "s"
    kwargs = dict(archs=["mixin"], budgets="0.1875,0.5,1.5", preset="tiny-long", progress=False, isolate=False, threads=1)
    path = scaling("toy-lookup-v1", out, reuse=source, **kwargs)
    assert sorted(probed) == ["baseline", "mixin"]
    copied = out / "cpu1.5" / kept.name
    for name in ("summary.json", "predictions.npz", "metrics.jsonl", "config.json"):
        assert (copied / name).read_bytes() == (kept / name).read_bytes(), name
    assert not (out / "cpu1.5" / "toy-lookup-v1__baseline__0").exists()
    for seconds in (0.1875, 0.5):
        assert [r.parent.name for r in (out / budget_name(seconds)).glob("*/summary.json")] == [kept.name]  # trained here
    record = json.loads((out / "scaling.json").read_text())
    assert record["reused"] == {
        "cpu1.5": {"from": str(source), "machine": record["machine"], "torch": record["torch"], "runs": [kept.name]}
    }
    assert [p["state"] for p in record["runs"]] == ["done"] * 3
    assert f"trained in {source} and copied here" in path.read_text()

    # A re-run without --reuse trains nothing and keeps the record of where that run came from.
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("cpu*/*/summary.json")}
    scaling("toy-lookup-v1", out, **kwargs)
    assert {p: p.stat().st_mtime_ns for p in out.glob("cpu*/*/summary.json")} == stamps
    assert json.loads((out / "scaling.json").read_text())["reused"] == record["reused"]


def test_a_reused_comparison_must_be_of_the_study(tmp_path, monkeypatch):
    from sidechannel.experiments.compare import compare

    use_tiny_timed_preset(monkeypatch)
    source = tmp_path / "table"
    compare("toy-lookup-v1", source, preset="tiny-long", archs=["mixin"], progress=False, isolate=False, threads=1)
    kwargs = dict(archs=["mixin"], preset="tiny-long", progress=False, isolate=False, threads=1)
    cases = [
        (dict(reuse=tmp_path, budgets="0.25,1,2"), "not a comparison folder"),
        (dict(reuse=source, budgets="0.25,1,2"), "its runs had 1.5 CPU s a run, not one of --budgets 0.25,1,2"),
        (dict(reuse=source, budgets="0.25,1.5,2", preset="long"), "under the tiny-long preset, not long"),
    ]
    for i, (given, message) in enumerate(cases):
        with pytest.raises(UserError, match=message):
            scaling("toy-lookup-v1", tmp_path / f"s{i}", **{**kwargs, **given})
        assert not (tmp_path / f"s{i}").exists()
    with pytest.raises(UserError, match="its runs are of toy-lookup-v1, not"):
        scaling("toy-distance-v1", tmp_path / "p", reuse=source, budgets="0.25,1.5,2", **kwargs)

    # A source run of another plan (here: another step cap) is refused before anything is copied.
    config = json.loads((source / "toy-lookup-v1__mixin__0" / "config.json").read_text())
    (source / "toy-lookup-v1__mixin__0" / "config.json").write_text(json.dumps({**config, "steps": config["steps"] + 1}))
    with pytest.raises(UserError, match="differs from the study's plan in steps"):
        scaling("toy-lookup-v1", tmp_path / "d", reuse=source, budgets="0.25,1.5,2", **kwargs)
    assert not list((tmp_path / "d").glob("cpu*/*/summary.json"))
