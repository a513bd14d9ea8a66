"""compare / report / plots, and the command line's errors for people."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import toy_problem  # noqa: F401  (registers the toy problems)
from sidechannel.compare import compare
from sidechannel.errors import UserError
from sidechannel.report import write_table2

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


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sidechannel", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(
    "args,message",
    [
        (["compare", "no-such-problem"], "unknown problem 'no-such-problem'"),
        (["train", "--problem", "2d-block", "--arch", "bogus"], "unknown architecture 'bogus'"),
        (["train", "--problem", "2d-block", "--spec", "C30/5-F10", "--steps", "1"], "kernel of 'C30/5' is larger than its input (1, 20, 20)"),
        (["models", "--main", "1x20", "--side", "4", "--spec", "C3/5"], "bad shape '1x20'"),
        (["plot", "curves", "/nonexistent"], "holds no runs"),
    ],
)
def test_cli_errors_are_one_line_without_traceback(args, message):
    result = run_cli(*args)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0


def test_cli_train_resume_of_another_config_and_wrong_dataset(tmp_path):
    run = tmp_path / "run"
    ok = run_cli("train", "--problem", "2d-block", "--arch", "mixin", "--steps", "5", "--train-size", "500",
                 "--test-size", "100", "--eval-every", "5", "--no-progress", "--out", str(run))
    assert ok.returncode == 0, ok.stderr
    bad = run_cli("train", "--problem", "2d-block", "--arch", "mixin", "--steps", "5", "--train-size", "500",
                  "--test-size", "100", "--eval-every", "5", "--lr", "0.1", "--no-progress", "--out", str(run), "--resume")
    assert bad.returncode == 2 and "its checkpoint is of another config (differs in lr)" in bad.stderr
    data = tmp_path / "indep.h5"
    gen = run_cli("generate", "2d-indep", "--n", "300", "--seed", "0", "--out", str(data))
    assert gen.returncode == 0, gen.stderr
    wrong = run_cli("train", "--problem", "2d-block", "--data", str(data), "--test-size", "100", "--steps", "1",
                    "--no-progress", "--out", str(tmp_path / "r2"))
    assert wrong.returncode == 2 and "Traceback" not in wrong.stderr
    assert "2d-indep-v1" in wrong.stderr and "2d-block-v1" in wrong.stderr
