"""The Predictor, `sidechannel predict` and `evaluate`: predictions against the trainer's
own, input checks in problem terms, intervals against hand counts, bad input."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from runners import fresh_process
from toy_problem import tiny_config  # also registers the toy problems

from sidechannel import Predictor
from sidechannel.data import save_batch
from sidechannel.errors import UserError
from sidechannel.problems import get_problem
from sidechannel.stats import error_interval
from sidechannel.streams import STREAM_TEST_SET, seeded
from sidechannel.train import train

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
        "block": replace(TINY, problem="2d-block-v1", spec="C3/4-M2-F8", steps=3, train_size=100, test_size=50),
    }.items():
        train(cfg, root / name, progress=False)
        out[name] = root / name
    return out


def _test_set(run: Path):
    p = Predictor.from_run(run, device="cpu")
    return p, p.problem.generate(p.cfg.test_size, seeded(p.cfg.seed, STREAM_TEST_SET))  # the trainer's test pool


def test_predictions_equal_the_trainers_own(runs):
    # predictions.npz comes from the trainer's evaluation path (Normalizer + argmax).
    for name in ("cls", "reg"):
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
    with pytest.raises(UserError, match=r"is not a finished run \(no config.json, checkpoint.pt, summary.json\)"):
        Predictor.from_run(tmp_path)
    half = tmp_path / "half"
    half.mkdir()
    for name in ("config.json", "checkpoint.pt"):
        (half / name).write_bytes((runs["cls"] / name).read_bytes())
    with pytest.raises(UserError, match=r"not a finished run \(no summary.json\)"):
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
        (["predict", str(runs["block"]), "--data", str(own), "--out", str(out), "--precision", "int8"], "unknown precision 'int8'"),
        (["predict", str(runs["block"]), "--data", str(own), "--out", str(tmp_path)], "is a folder"),
    ]
    for args, message in cases:
        result = CliRunner().invoke(app, args)
        assert isinstance(result.exception, UserError) and message in str(result.exception), result.output
    assert not out.exists() and not list(tmp_path.glob(".out.h5*"))
