"""compare / report / plots, and the command line's errors for people."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from cli_batch import run_many
from runners import in_process

from sidechannel.errors import UserError
from sidechannel.experiments.compare import compare
from sidechannel.experiments.report import steps_got, write_report, write_table2
from sidechannel.runs import load_checkpoint

SMALL = {"steps": 150, "train_size": 3000, "test_size": 300, "eval_every": 25, "eval_subset": 200, "time_limit": None}


def test_compare_writes_the_report_with_every_architecture(tmp_path):
    archs = ["baseline", "activation:hidden=16", "mixin", "stack", "kernel:hidden=4"]
    summaries = compare("toy-lookup-v1", tmp_path, archs=archs, overrides=SMALL, progress=False, isolate=False, device="cpu")
    assert [s["arch"] for s in summaries] == archs
    table = json.loads((tmp_path / "table.json").read_text())
    assert [r["arch"] for r in table["rows"]] == archs
    report = (tmp_path / "report.md").read_text()
    for arch in archs:
        assert f"| {arch} |" in report
    assert (tmp_path / "learning_curves.png").stat().st_size > 10_000
    assert (tmp_path / "maps__toy-lookup-v1__activation_hidden=16__0.png").exists()
    csv_lines = (tmp_path / "table.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + len(archs)
    # Running again resumes: finished runs are kept, not retrained.
    stamp = (tmp_path / "toy-lookup-v1__mixin__0" / "summary.json").stat().st_mtime_ns
    compare("toy-lookup-v1", tmp_path, archs=archs, overrides=SMALL, progress=False, isolate=False, device="cpu")
    assert (tmp_path / "toy-lookup-v1__mixin__0" / "summary.json").stat().st_mtime_ns == stamp
    table2 = write_table2([tmp_path], tmp_path / "table2.md").read_text()
    assert "| Toy lookup |" in table2
    # Committed results keep figures but not weights: the report keeps the maps it drew.
    (tmp_path / "toy-lookup-v1__activation_hidden=16__0" / "checkpoint.pt").unlink()
    write_report(tmp_path)
    assert "(maps__toy-lookup-v1__activation_hidden=16__0.png)" in (tmp_path / "report.md").read_text()


def test_regression_report_has_the_prediction_figure(tmp_path):
    compare("toy-distance-v1", tmp_path, archs=["mixin"], overrides=SMALL, progress=False, isolate=False, device="cpu")
    assert (tmp_path / "regression__toy-distance-v1__mixin__0.png").exists()
    preds = np.load(tmp_path / "toy-distance-v1__mixin__0" / "predictions.npz")
    assert preds["prediction"].shape == preds["target"].shape == (300,)


def test_compare_checks_every_architecture_before_training(tmp_path):
    with pytest.raises(UserError, match="unknown architecture 'nope'"):
        compare("toy-lookup-v1", tmp_path, archs=["mixin", "nope"], overrides=SMALL, progress=False, isolate=False)
    assert not list(tmp_path.glob("*/metrics.jsonl"))
    with pytest.raises(UserError, match="unknown preset"):
        compare("toy-lookup-v1", tmp_path, preset="huge")


CLI_ERRORS = [
    (["compare", "no-such-problem"], "unknown problem 'no-such-problem'"),
    (["train", "--problem", "2d-block", "--arch", "bogus"], "unknown architecture 'bogus'"),
    (
        ["train", "--problem", "2d-block", "--spec", "C30/5-F10", "--steps", "1"],
        "kernel of 'C30/5' is larger than its input (1, 20, 20)",
    ),
    (["models", "--main", "1x20", "--side", "4", "--spec", "C3/5"], "bad shape '1x20'"),
    (["plot", "curves", "/nonexistent"], "holds no runs"),
]


@pytest.fixture(scope="module")
def cli_error_results(tmp_path_factory):
    """Every CLI_ERRORS case in one fresh process (cli_batch)."""
    folder = tmp_path_factory.mktemp("cli_errors")
    return dict(zip((tuple(args) for args, _ in CLI_ERRORS), run_many([(args, folder) for args, _ in CLI_ERRORS])))


@pytest.mark.xdist_group("cli_error_results")  # one worker runs the batch, not each worker its own copy
@pytest.mark.parametrize("args,message", CLI_ERRORS)
def test_cli_errors_are_one_line_without_traceback(cli_error_results, args, message):
    result = cli_error_results[tuple(args)]
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0


def test_cli_train_resume_of_another_config_and_wrong_dataset(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    args = ["train", "--problem", "2d-block", "--arch", "mixin", "--steps", "5", "--train-size", "500", "--test-size", "100"]
    args += ["--eval-every", "5", "--no-progress", "--out", str(run)]
    ok = in_process(monkeypatch, capsys, *args)
    assert ok.returncode == 0, ok.stderr
    bad = in_process(monkeypatch, capsys, *args, "--lr", "0.1", "--resume")
    assert bad.returncode == 2 and "its checkpoint is of another config (differs in lr)" in bad.stderr
    data = tmp_path / "indep.h5"
    gen = in_process(monkeypatch, capsys, "generate", "2d-indep", "--n", "300", "--seed", "0", "--out", str(data))
    assert gen.returncode == 0, gen.stderr
    wrong = in_process(
        monkeypatch,
        capsys,
        "train",
        "--problem",
        "2d-block",
        "--data",
        data,
        "--test-size",
        "100",
        "--steps",
        "1",
        "--no-progress",
        "--out",
        tmp_path / "r2",
    )
    assert wrong.returncode == 2 and "Traceback" not in wrong.stderr
    assert "2d-indep-v1" in wrong.stderr and "2d-block-v1" in wrong.stderr


# --------------------------------------------------------------------------- seeds, failures, jobs, executors

TINY = {"steps": 40, "train_size": 1000, "test_size": 200, "eval_every": 10, "eval_subset": 100, "time_limit": None}


def test_seeds_give_mean_and_std_of_the_seeds_runs(tmp_path):
    seeds = [0, 1, 2]
    compare("toy-lookup-v1", tmp_path, archs=["mixin"], seeds=seeds, overrides=TINY, progress=False, isolate=False, device="cpu")
    table = json.loads((tmp_path / "table.json").read_text())
    for row in table["rows"]:
        # Independent of the report: the runs' own summary files, and numpy's statistics.
        errors = [json.loads((tmp_path / f"toy-lookup-v1__{row['arch']}__{s}" / "summary.json").read_text())["test_error"] for s in seeds]
        assert row["seeds"] == seeds
        assert row["values"]["test_error"] == errors
        assert row["test_error"] == pytest.approx(np.mean(errors))
        assert row["std"]["test_error"] == pytest.approx(np.std(errors, ddof=1))
    report = (tmp_path / "report.md").read_text()
    assert "seeds 0, 1, 2 (mean ± standard deviation)" in report
    assert "| architecture | seed 0 | seed 1 | seed 2 |" in report
    base = table["rows"][0]
    assert f"{100 * base['test_error']:.1f}% ± {100 * base['std']['test_error']:.1f}%" in report
    table2 = write_table2([tmp_path], tmp_path / "table2.md").read_text()
    assert f"{100 * base['test_error']:.1f}% ± {100 * base['std']['test_error']:.1f}%" in table2


def test_a_failed_run_is_a_row_and_does_not_stop_the_others(tmp_path, monkeypatch):
    import sidechannel.experiments.launch as launch
    from sidechannel.train import TrainingDiverged

    real_train = launch.train

    def train_or_diverge(cfg, out, **kw):
        if cfg.arch == "mixin":
            raise TrainingDiverged("loss became nan at step 3 of mixin on toy-lookup-v1")
        return real_train(cfg, out, **kw)

    monkeypatch.setattr(launch, "train", train_or_diverge)
    archs = ["baseline", "mixin", "stack"]
    summaries = compare("toy-lookup-v1", tmp_path, archs=archs, overrides=TINY, progress=False, isolate=False, device="cpu")
    assert [s["status"] for s in summaries] == ["done", "failed", "done"]
    rows = {r["arch"]: r for r in json.loads((tmp_path / "table.json").read_text())["rows"]}
    assert rows["mixin"]["status"] == "failed: loss became nan at step 3 of mixin on toy-lookup-v1"
    assert rows["mixin"]["test_error"] is None and rows["stack"]["test_error"] is not None
    assert "| mixin | - | - | - | - |" in (tmp_path / "report.md").read_text()
    # Run again without the fault: the failed run is retried, the others are reused.
    monkeypatch.setattr(launch, "train", real_train)
    summaries = compare("toy-lookup-v1", tmp_path, archs=archs, overrides=TINY, progress=False, isolate=False, device="cpu")
    assert [s["status"] for s in summaries] == ["done"] * 3
    assert not (tmp_path / "toy-lookup-v1__mixin__0" / "failed.json").exists()


@pytest.mark.processes
def test_parallel_jobs_match_one_at_a_time_and_resume(tmp_path, monkeypatch):
    """Two runs at once in fresh processes give the same runs as one at a time in this one;
    a comparison interrupted in one run resumes it to the uninterrupted result."""
    import signal

    import sidechannel.train as train_module

    archs = ["baseline", "stack"]
    serial = compare(
        "toy-lookup-v1", tmp_path / "serial", archs=archs, overrides=TINY, progress=False, isolate=False, device="cpu", threads=1
    )
    parallel = compare("toy-lookup-v1", tmp_path / "parallel", archs=archs, overrides=TINY, progress=False, jobs=2, threads=1, device="cpu")
    key = lambda s: (s["arch"], s["steps"], s["test_error"], s["train_error"], s["smoothed_val_error"], s["val_error"])  # noqa: E731
    assert [key(s) for s in parallel] == [key(s) for s in serial]

    # Interrupt the stack run after its second evaluation (as a Ctrl-C would), then resume.
    real_evaluate, calls = train_module.Run.evaluate, []

    def evaluate_then_interrupt(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            signal.raise_signal(signal.SIGINT)  # train stops at the next step, with a checkpoint
        return real_evaluate(*args, **kw)

    monkeypatch.setattr(train_module.Run, "evaluate", evaluate_then_interrupt)
    with pytest.raises(UserError, match="interrupted; finished runs are kept") as stopped:
        compare(
            "toy-lookup-v1", tmp_path / "resumed", archs=["stack"], overrides=TINY, progress=False, isolate=False, device="cpu", threads=1
        )
    assert stopped.value.exit_code == 128 + signal.SIGINT
    run = tmp_path / "resumed" / "toy-lookup-v1__stack__0"
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 20  # stopped at the step of the second evaluation
    assert not (run / "failed.json").exists()  # stopped, not failed
    monkeypatch.setattr(train_module.Run, "evaluate", real_evaluate)
    again = compare(
        "toy-lookup-v1", tmp_path / "resumed", archs=["stack"], overrides=TINY, progress=False, isolate=False, device="cpu", threads=1
    )
    assert key(again[0]) == key(serial[1])


@pytest.mark.xdist_group("ray")
@pytest.mark.processes
def test_ray_executor_gives_the_local_executors_table(tmp_path):
    ray = pytest.importorskip("ray")
    archs = ["baseline", "mixin"]
    # A real problem: Ray's workers know the built-in problems (not the tests' toy ones).
    budget = {**TINY, "steps": 20, "eval_every": 10}
    # In this process (the parallel test shows it equals fresh processes), one thread as Ray's tasks.
    local = compare("2d-block", tmp_path / "local", archs=archs, overrides=budget, progress=False, isolate=False, threads=1, device="cpu")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = compare("2d-block", tmp_path / "ray", archs=archs, overrides=budget, progress=False, jobs=2, executor="ray", device="cpu")
    finally:
        ray.shutdown()
    key = lambda s: (s["arch"], s["steps"], s["test_error"], s["train_error"], s["smoothed_val_error"], s["val_error"], s["params"])  # noqa: E731
    assert [key(s) for s in remote] == [key(s) for s in local]
    rows = lambda p: [(r["arch"], r["test_error"], r["status"]) for r in json.loads((p / "table.json").read_text())["rows"]]  # noqa: E731
    assert rows(tmp_path / "ray") == rows(tmp_path / "local")


def test_missing_ray_is_one_line_naming_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(UserError, match=r"pip install 'sidechannel\[ray\]'"):
        compare("toy-lookup-v1", tmp_path / "c", archs=["mixin"], overrides=TINY, executor="ray", progress=False)
    assert not (tmp_path / "c").exists()


def test_cpu_preset_has_a_budget_for_each_paper_problem():
    from sidechannel.experiments.compare import default_archs
    from sidechannel.experiments.presets import PAPER_PROBLEMS, PRESETS
    from sidechannel.problems import get_problem, list_problems

    cpu = PRESETS["cpu"]
    paper = [get_problem(p).id for p in PAPER_PROBLEMS]
    # Table II's rows are the registered problems that carry the paper's numbers.
    assert sorted(paper) == sorted(p for p in list_problems() if type(get_problem(p)).__dict__.get("paper_errors"))
    for pid in paper:
        b = cpu.budget(pid)
        assert b != cpu.default, f"{pid} falls back to the default budget"
        assert b.steps * b.batch_size <= 2 * b.train_size, f"{pid}: the budget passes over the training set more than twice"
        assert b.time_limit is not None
    assert "stack:at=1" in default_archs(get_problem("col2d-v"), cpu)
    assert [a for a in default_archs(get_problem("2d-block"), cpu) if a.startswith("activation")] == [
        "activation:hidden=10",
        "activation:hidden=1000",
        "activation:hidden=2000",
    ]
    assert PRESETS["quick"].budget("col2d-v-v1") == PRESETS["quick"].default


def test_report_header_states_the_budget(tmp_path):
    compare(
        "toy-lookup-v1", tmp_path, archs=["mixin"], overrides={**TINY, "time_limit": 100.0}, progress=False, isolate=False, device="cpu"
    )
    report = (tmp_path / "report.md").read_text()
    assert "40 steps of batch 100, 1,000 training examples, test pool 200, at most 100 s per run" in report
    assert "| Toy lookup |" in write_table2([tmp_path], tmp_path / "t2.md").read_text()
    assert "40 x 100, 1,000 ex, ≤100 s" in (tmp_path / "t2.md").read_text()


def test_the_budget_says_when_the_time_cap_stopped_runs_early():
    config = {"steps": 1500}

    def rows(*per_arch):  # one row per architecture, its per-seed steps as aggregate() keeps them
        return [{"values": {"steps": list(seeds)}} for seeds in per_arch]

    assert steps_got(config, rows([1500.0], [1500.0])) == "1,500"
    assert steps_got(config, rows([335.0], [245.0], [1500.0])) == "245-1,500 of 1,500"
    assert steps_got(config, rows([245.0], [245.0])) == "245 of 1,500"
    assert steps_got(config, rows([245.0, 1500.0])) == "245-1,500 of 1,500"  # not the mean over seeds, 872
    assert steps_got(config, rows([None])) == "1,500"  # a failed run has no steps


def test_an_output_path_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="exists and is not a folder"):
        compare("toy-lookup-v1", tmp_path / "file", archs=["mixin"], overrides=TINY, progress=False, isolate=False)


def test_a_folder_of_another_budget_is_refused_before_any_work(tmp_path):
    compare("toy-lookup-v1", tmp_path, archs=["mixin"], overrides=TINY, progress=False, isolate=False, device="cpu")
    stamp = (tmp_path / "compare.json").stat().st_mtime_ns
    with pytest.raises(UserError, match=r"holds a comparison of another config \(differs in steps \(40 there, 41 here\)\)"):
        compare("toy-lookup-v1", tmp_path, archs=["mixin"], overrides={**TINY, "steps": 41}, progress=False, isolate=False, device="cpu")
    assert (tmp_path / "compare.json").stat().st_mtime_ns == stamp


@pytest.mark.parametrize(
    "args,message",
    [
        (["compare", "toy-lookup", "--jobs", "0"], "--jobs 0: runs at once must be an integer >= 1"),
        (["compare", "toy-lookup", "--jobs", "two"], "--jobs two: runs at once must be an integer >= 1"),
        (["compare", "toy-lookup", "--seeds", "0,x"], "--seeds 0,x: 'x' is not a seed"),
        (["compare", "toy-lookup", "--seeds", "1,1"], "a seed is repeated"),
        (["compare", "toy-lookup", "--seeds", "-1"], "'-1' is not a seed"),
        (["compare", "toy-lookup", "--preset", "huge"], "unknown preset 'huge'; known: quick, cpu, fast, long, paper"),
        (["compare", "toy-lookup", "--executor", "dask"], "--executor 'dask': known executors are local, ray"),
        (["compare", "toy-lookup", "--steps", "0"], "--steps must be a whole number >= 1 and <= 1,000,000,000, got 0"),
        (["compare", "toy-lookup", "--time-limit", "-5"], "--time-limit must be a finite number > 0 and <= 1,000,000,000, got -5.0"),
        (["compare", "toy-lookup", "--threads", "0"], "--threads must be a whole number >= 1 and <= 256, got 0"),
        (["compare", "toy-lookup", "--arch", "mixin", "--arch", "mixin"], "an architecture is named twice"),
        (["compare", "toy-lookup", "--spec", "C9/4-F8"], "larger than its input"),
        (["reproduce", "--problems", "2d-block,,col2d-v"], "--problems '2d-block,,col2d-v': an empty name"),
        (["reproduce", "--problems", "2d-block,nope"], "unknown problem 'nope'"),
        (["reproduce", "--problems", "2d-block,2d-block-v1"], "a problem is named twice"),
        (["reproduce", "--jobs", "-2"], "--jobs -2: runs at once must be an integer >= 1"),
        (["reproduce", "--seeds", ""], "--seeds must not be empty, got ''"),
        (["reproduce", "--preset", "slow"], "unknown preset 'slow'"),
    ],
)
def test_compare_and_reproduce_options_are_checked_before_any_folder(tmp_path, args, message):
    from typer.testing import CliRunner

    from sidechannel.cli import app

    out = tmp_path / "out"
    result = CliRunner().invoke(app, [*args, "--out", str(out), "--no-progress"])
    assert isinstance(result.exception, UserError), result.output
    assert message in str(result.exception)
    assert not out.exists()
