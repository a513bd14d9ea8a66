"""The Predictor, `sidechannel predict` and `evaluate`: predictions against the trainer's
own, input checks in problem terms, intervals against hand counts, bad input; on the file
a run trained on, its held-out rows (counted and scored by hand, and against the trainer's
split and test error); run folders that are not one run's."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from runners import fresh_process, in_process, one_line_error
from toy_problem import tiny_config  # also registers the toy problems

from sidechannel import Predictor
from sidechannel.data import open_dataset, save_batch
from sidechannel.errors import UserError
from sidechannel.problems import get_problem
from sidechannel.runs import load_config
from sidechannel.stats import error_interval
from sidechannel.streams import STREAM_TEST_SET, seeded
from sidechannel.train import Run, train

TINY = tiny_config(
    train_size=600, val_size=2_000, test_size=300, batch_size=32, steps=40, eval_every=20, eval_subset=100, smooth=2, precision="fp32",
)  # fmt: skip


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for name, cfg in {
        "cls": TINY,
        "reg": replace(TINY, problem="toy-distance-v1"),
        "reg-log": replace(TINY, problem="toy-distance-v1", target_transform="log", loss="huber"),
        "block": replace(TINY, problem="2d-block-v1", spec="C3/4-M2-F8", steps=3, train_size=100, test_size=50),
    }.items():
        train(cfg, root / name, progress=False)
        out[name] = root / name
    return out


def _test_set(run: Path):
    p = Predictor.from_run(run, device="cpu")
    return p, p.problem.generate(p.cfg.test_size, seeded(p.cfg.seed, STREAM_TEST_SET))  # the trainer's test pool


def test_predictions_equal_the_trainers_own(runs):
    # predictions.npz comes from the trainer's evaluation path (Normalizer + argmax; the
    # target transform's inverse for "reg-log").
    for name in ("cls", "reg", "reg-log"):
        p, test = _test_set(runs[name])
        saved = np.load(runs[name] / "predictions.npz")
        got = p(test.main, test.side)
        np.testing.assert_array_equal(saved["target"], test.target)
        if name == "cls":
            np.testing.assert_array_equal(got.value, saved["prediction"])
            np.testing.assert_allclose(got.probabilities.sum(1), 1.0, rtol=1e-6)
            np.testing.assert_array_equal(got.probabilities.argmax(1), got.value)
        else:
            assert got.probabilities is None
            np.testing.assert_allclose(got.value, saved["prediction"], rtol=1e-5, atol=1e-5)


def test_batching_does_not_change_outputs_and_bf16_stays_close(runs):
    p, test = _test_set(runs["cls"])
    whole = p.outputs(test.main, test.side)
    small = Predictor.from_run(runs["cls"], device="cpu", batch_size=7).outputs(test.main, test.side)
    np.testing.assert_allclose(small, whole, rtol=0, atol=1e-6)
    bf16 = Predictor.from_run(runs["cls"], device="cpu", precision="bf16")(test.main, test.side)
    # bf16 keeps 8 bits of mantissa: probabilities move by about 1%, the class rarely.
    assert np.abs(bf16.probabilities - whole).max() < 0.05
    assert np.mean(bf16.value == whole.argmax(1)) > 0.95


@pytest.mark.parametrize(
    "main, side, message",
    [
        (np.zeros((3, 6, 5)), np.zeros((3, 2)), r"toy-lookup-v1: main must be occupancy grids of shape \(n, 6, 6\), got shape \(3, 6, 5\)"),
        (np.zeros((3, 6, 6)), np.zeros((3, 3)), r"toy-lookup-v1: side must be side-channel vectors of shape \(n, 2\)"),
        # The torch module's layout: refused with the index that drops the channel axis.
        (np.zeros((3, 1, 6, 6)), np.zeros((3, 2)), r"got shape \(3, 1, 6, 6\) with a channel axis; .*give main\[:, 0\]$"),
        (np.zeros((3, 6, 6, 1)), np.zeros((3, 2)), r"got shape \(3, 6, 6, 1\) with a channel axis; .*give main\[\.\.\., 0\]$"),
        (np.zeros((3, 6, 6)), np.zeros((2, 2)), "3 grids but 2 side vectors"),
        (np.zeros((2, 6, 6)), np.array([[0.5, np.nan], [0.5, 1.0]]), "side holds NaN or inf"),
        (np.full((2, 6, 6), 255, dtype=np.uint8), np.zeros((2, 2)), "main must hold occupancy 0 .* or 1"),
        (np.full((2, 6, 6), np.nan), np.zeros((2, 2)), "main must hold occupancy"),
        (np.zeros((2, 6, 6), dtype=object), np.zeros((2, 2)), "main must hold numbers"),
    ],
)
def test_input_checks_speak_the_problems_terms(runs, main, side, message):
    p = Predictor.from_run(runs["cls"], device="cpu")
    with pytest.raises(UserError, match=message):
        p(main, side)


def test_not_a_finished_run(tmp_path, runs):
    with pytest.raises(UserError, match="no such run folder"):
        Predictor.from_run(tmp_path / "nope")
    # A folder that never held a run is told so, not told to resume a training it never had.
    with pytest.raises(UserError, match=r"is not a finished run: it was never a run \(no config.json\)") as never:
        Predictor.from_run(tmp_path)
    assert "--resume" not in str(never.value)
    half = tmp_path / "half"
    half.mkdir()
    for name in ("config.json", "checkpoint.pt"):
        (half / name).write_bytes((runs["cls"] / name).read_bytes())
    with pytest.raises(UserError, match=r"not a finished run \(no summary.json\); train it to the end .*--resume"):
        Predictor.from_run(half)
    with pytest.raises(UserError, match="unknown precision 'fp16'; choose one of fp32, bf16"):
        Predictor.from_run(runs["cls"], precision="fp16")


def test_error_interval_against_hand_counts():
    # 10 errors in 100: Wilson's 95% interval is 5.52% .. 17.44% (textbook value).
    pred, target = np.zeros(100, dtype=np.int64), np.r_[np.ones(10), np.zeros(90)].astype(np.int64)
    err, lo, hi = error_interval(True, pred, target)
    assert err == 0.1 and lo == pytest.approx(0.0552, abs=1e-4) and hi == pytest.approx(0.1744, abs=1e-4)
    # No errors: the interval still has width (3.7% for n = 100), unlike p +- z sqrt(p(1-p)/n).
    assert error_interval(True, target * 0, target * 0)[2] == pytest.approx(0.0370, abs=1e-4)
    # Regression: errors +-1 and +-3 in equal numbers: MSE 5, squared errors' sd 4 (ddof 1 ~).
    e = np.tile([1.0, -1.0, 3.0, -3.0], 25)
    rmse, lo, hi = error_interval(False, e.astype(np.float32), np.zeros(100, dtype=np.float32))
    se = np.std(e**2, ddof=1) / 10
    assert rmse == pytest.approx(math.sqrt(5)) and lo == pytest.approx(math.sqrt(5 - 1.96 * se), rel=1e-3)
    assert hi == pytest.approx(math.sqrt(5 + 1.96 * se), rel=1e-3)


def test_cli_predict_writes_the_predictors_outputs(tmp_path, runs):
    from typer.testing import CliRunner

    from sidechannel.cli import app

    problem = get_problem("toy-lookup-v1")
    batch = problem.generate(500, np.random.default_rng(3))
    data = save_batch(tmp_path / "d.h5", problem, batch)
    out = tmp_path / "pred.h5"
    result = CliRunner().invoke(
        app, ["predict", str(runs["cls"]), "--data", str(data), "--out", str(out), "--device", "cpu", "--batch-size", "64"]
    )
    assert result.exit_code == 0, result.output
    want = Predictor.from_run(runs["cls"], device="cpu")(batch.main, batch.side)
    with h5py.File(out) as f:
        np.testing.assert_array_equal(f["prediction"][:], want.value)
        np.testing.assert_allclose(f["probabilities"][:], want.probabilities, atol=1e-6)
        assert f.attrs["problem_id"] == "toy-lookup-v1" and f.attrs["complete"]
    result = CliRunner().invoke(app, ["evaluate", str(runs["cls"]), "--data", str(data), "--device", "cpu"])
    assert result.exit_code == 0, result.output
    errors = int(np.sum(want.value != batch.target))
    assert f"{100 * errors / 500:.2f}%" in result.output and "true class 1" in result.output


def test_cli_bad_input_is_one_line_and_writes_nothing(tmp_path, runs):
    from typer.testing import CliRunner

    from sidechannel.cli import app

    other = save_batch(tmp_path / "3d.h5", get_problem("3d-block"), get_problem("3d-block").generate(5, np.random.default_rng(0)))
    own = save_batch(tmp_path / "2d.h5", get_problem("2d-block"), get_problem("2d-block").generate(5, np.random.default_rng(0)))
    out = tmp_path / "out.h5"
    # The command line's contract, once in a real process: one line on stderr, status 2.
    result = fresh_process("predict", runs["block"], "--data", other, "--out", out, cwd=tmp_path, timeout=120)
    assert result.returncode == 2, result.stderr
    assert result.stderr == f"error: {other} holds problem 3d-block-v1, not 2d-block-v1\n"
    # The other cases in-process: the same UserError, raised before any file is made.
    cases = [
        (["evaluate", str(runs["block"]), "--data", str(other)], "holds problem 3d-block-v1, not 2d-block-v1"),
        (["predict", str(tmp_path), "--data", str(own), "--out", str(out)], "is not a finished run"),
        (
            ["predict", str(runs["block"]), "--data", str(own), "--out", str(out), "--precision", "int8"],
            "--precision must be one of fp32, bf16, got 'int8'",
        ),
        (["predict", str(runs["block"]), "--data", str(own), "--out", str(tmp_path)], "is a folder"),
    ]
    for args, message in cases:
        result = CliRunner().invoke(app, args)
        assert isinstance(result.exception, UserError) and message in str(result.exception), result.output
    assert not out.exists() and not list(tmp_path.glob(".out.h5*"))


# --- evaluate and predict know the run's data ---------------------------------------------

FILE_ROWS, VAL, TEST = 1_000, 150, 250  # the file's rows in order: 600 training, 150 validation, 250 test


@pytest.fixture(scope="module")
def file_runs(tmp_path_factory) -> dict[str, Path]:
    """Two runs on dataset files of Toy lookup: "data" on one file (its last rows held out),
    "test_data" on a training file and a test file of its own."""
    root = tmp_path_factory.mktemp("file_runs")
    problem = get_problem("toy-lookup-v1")
    files = {
        name: save_batch(root / f"{name}.h5", problem, problem.generate(FILE_ROWS, np.random.default_rng(seed)))
        for seed, name in enumerate(("train", "other", "test"))
    }
    base = replace(TINY, val_size=VAL, test_size=TEST, data=str(files["train"]))
    train(base, root / "data", progress=False)
    train(replace(base, test_data=str(files["test"])), root / "test_data", progress=False)
    return {**files, "data": root / "data", "test_data": root / "test_data"}


def test_the_row_split_is_the_trainers(file_runs):
    # TrainConfig.file_parts, the split evaluate and predict use, against the trainer's own sets and a hand count.
    for name in ("data", "test_data"):
        cfg = load_config(file_runs[name])
        run = Run(cfg, file_runs[name].parent / f"unused-{name}", resume=False)
        parts = cfg.file_parts(FILE_ROWS)
        np.testing.assert_array_equal(run.train_source.examples.rows, np.asarray(parts["training"]))
        np.testing.assert_array_equal(run.val_set.rows, np.asarray(parts["validation"]))
        if name == "data":
            np.testing.assert_array_equal(run.test_set.rows, np.asarray(parts["test"]))
            assert (len(parts["training"]), len(parts["validation"]), len(parts["test"])) == (600, 150, 250)
        else:
            assert "test" not in parts and parts["validation"] == range(850, 1_000)
        run._train_file.close()


def _hand_error(run: Path, file: Path, rows: range) -> float:
    """The error rate on `rows` of `file`, counted from the Predictor's predictions."""
    with open_dataset(file) as ds:
        batch = ds.read(rows.start, rows.stop)
    return float(np.mean(Predictor.from_run(run, device="cpu")(batch.main, batch.side).value != batch.target))


def _table_row(stdout: str, name: str) -> str:
    line = next((line for line in stdout.splitlines() if line.startswith(f"│ {name} ")), None)
    assert line is not None, f"no row {name!r} in\n{stdout}"
    return line


def test_evaluate_on_the_training_file_takes_its_held_out_rows(file_runs, tmp_path, monkeypatch, capsys):

    run = file_runs["data"]
    renamed = shutil.copy(file_runs["train"], tmp_path / "renamed.h5")  # known by content, not by name
    summary = json.loads((run / "summary.json").read_text())
    for data in (file_runs["train"], renamed):
        code, out, err = in_process(monkeypatch, capsys, "evaluate", run, "--data", data, "--device", "cpu")
        assert code == 0, err
        assert err.count("\n") == 1 and err.startswith(f"note: {data} is the file the run in {run} trained on")
        assert "its 400 held-out rows 600 to 999 (validation 150, test 250), not the 600 it trained on; --all-rows" in err
        assert "400 examples of 1,000: held out" in out
        assert f"{100 * _hand_error(run, data, range(600, 1_000)):.2f}%" in _table_row(out, "held out")
        assert f"{100 * _hand_error(run, data, range(600, 750)):.2f}%" in _table_row(out, "validation rows")
        # The test rows are the run's test set: their error is the summary's, measured by the trainer.
        assert f"{100 * summary['test_error']:.2f}%" in _table_row(out, "test rows")
        assert "training rows" not in out
    code, out, err = in_process(monkeypatch, capsys, "evaluate", run, "--data", file_runs["train"], "--device", "cpu", "--all-rows")
    assert code == 0, err
    assert "all 1,000 rows as asked (--all-rows), the 600 it trained on included" in err
    assert f"{100 * _hand_error(run, file_runs['train'], range(1_000)):.2f}%" in _table_row(out, "all")
    assert f"{100 * _hand_error(run, file_runs['train'], range(600)):.2f}%" in _table_row(out, "training rows")
    # Another file of the same problem: every row, no note.
    code, out, err = in_process(monkeypatch, capsys, "evaluate", run, "--data", file_runs["other"], "--device", "cpu")
    assert code == 0 and err == "", err
    assert "1,000 examples" in out and f"{100 * _hand_error(run, file_runs['other'], range(1_000)):.2f}%" in _table_row(out, "all")


def test_a_run_with_a_test_file_holds_out_the_validation_rows_and_the_test_file(file_runs, monkeypatch, capsys):

    run = file_runs["test_data"]
    code, out, err = in_process(monkeypatch, capsys, "evaluate", run, "--data", file_runs["train"], "--device", "cpu")
    assert code == 0, err
    assert "its 150 held-out rows 850 to 999 (validation 150), not the 850 it trained on" in err
    assert f"{100 * _hand_error(run, file_runs['train'], range(850, 1_000)):.2f}%" in _table_row(out, "held out")
    code, out, err = in_process(monkeypatch, capsys, "evaluate", run, "--data", file_runs["test"], "--device", "cpu")
    assert code == 0, err
    assert (
        err
        == f"note: {file_runs['test']} is the test file of the run in {run} (its sha256 is the one the run records): every row is held out\n"
    )
    assert f"{100 * _hand_error(run, file_runs['test'], range(1_000)):.2f}%" in _table_row(out, "all")


def test_predict_on_the_training_file_writes_the_held_out_rows(file_runs, tmp_path, monkeypatch, capsys):

    run, data = file_runs["data"], file_runs["train"]
    with open_dataset(data) as ds:
        batch = ds.load()
    want = Predictor.from_run(run, device="cpu")(batch.main, batch.side)
    for flag, first in (((), 600), (("--all-rows",), 0)):
        out = tmp_path / f"pred{first}.h5"
        code, _, err = in_process(monkeypatch, capsys, "predict", run, "--data", data, "--out", out, "--device", "cpu", *flag)
        assert code == 0 and err.startswith("note: "), err
        with h5py.File(out) as f:
            assert f.attrs["first_row"] == first and f.attrs["n"] == FILE_ROWS - first
            np.testing.assert_array_equal(f["prediction"][:], want.value[first:])
            np.testing.assert_allclose(f["probabilities"][:], want.probabilities[first:], atol=1e-6)


def test_a_comparison_folder_lists_its_runs(tmp_path, runs, monkeypatch, capsys):

    folder = tmp_path / "cmp"
    folder.mkdir()
    (folder / "compare.json").write_text("{}")
    with pytest.raises(UserError, match=r"cmp is a comparison folder, not a finished run: give one of its runs \(none has finished yet\)"):
        Predictor.from_run(folder)
    shutil.copytree(runs["cls"], folder / "toy__mixin__0")
    shutil.copytree(runs["reg"], folder / "toy__mixin__1")
    (folder / "toy__kernel__0").mkdir()  # started, not finished: not offered
    (folder / "toy__kernel__0" / "metrics.jsonl").write_text("")
    own = save_batch(tmp_path / "d.h5", get_problem("toy-lookup-v1"), get_problem("toy-lookup-v1").generate(5, np.random.default_rng(0)))
    for args in (["evaluate", folder, "--data", own], ["predict", folder, "--data", own, "--out", tmp_path / "p.h5"]):
        message = one_line_error(in_process(monkeypatch, capsys, *args))
        assert message == (
            f"error: {folder} is a comparison folder, not a finished run: give one of its runs, "
            f"e.g. {folder / 'toy__mixin__0'}, {folder / 'toy__mixin__1'}"
        )
    assert not (tmp_path / "p.h5").exists()
