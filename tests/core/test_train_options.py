"""Trainer options beyond the paper's recipe, and the checks of every config value:
precision in the run's files, online data, learning-rate schedules, bad values."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from toy_problem import tiny_config  # also registers the toy problems

from sidechannel.batches import EpochBatches, Examples, OnlineBatches, batch_indices
from sidechannel.data import save_batch
from sidechannel.errors import UserError
from sidechannel.problems import get_problem
from sidechannel.train import lr_at, train

BASE = tiny_config(
    train_size=2000, val_size=2_000, test_size=300, batch_size=32, steps=60, eval_every=20, eval_subset=100, smooth=2,
    checkpoint_every=30, precision="fp32",
)  # fmt: skip


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_the_precision_used_is_in_the_summary(tmp_path, precision):
    summary = train(replace(BASE, precision=precision), tmp_path / "r", progress=False)
    assert summary["precision"] == precision
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["precision"] == precision
    assert math.isfinite(summary["test_error"])


def test_online_batches_are_fresh_and_a_pure_function_of_seed_and_step():
    problem = get_problem("toy-lookup-v1")
    a, b = OnlineBatches(problem, 3, 16), OnlineBatches(problem, 3, 16, prefetch=0)
    try:
        first = [a.batch(s) for s in range(5)]
        again = [b.batch(s) for s in (4, 0, 2)]  # any order, no prefetch: the same examples
        for x, y in zip(again, (first[4], first[0], first[2])):
            assert np.array_equal(x.main, y.main) and np.array_equal(x.side, y.side)
        assert not np.array_equal(first[0].main, first[1].main)
        assert not np.array_equal(OnlineBatches(problem, 4, 16, prefetch=0).batch(0).main, first[0].main)
        sample = a.sample(40, 5)  # the last steps trained on
        assert np.array_equal(sample.main, np.concatenate([b.main for b in first[2:]])[-40:])
    finally:
        a.close()
        b.close()


def test_an_online_run_learns(tmp_path):
    summary = train(replace(BASE, online=True, steps=300), tmp_path / "o", progress=False)
    assert summary["recipe"]["online"] and summary["test_error"] < 0.15


def test_schedules_by_hand():
    cfg = replace(BASE, lr=0.1, warmup=4, schedule="cosine")
    assert [lr_at(cfg, s, 14) for s in range(4)] == pytest.approx([0.025, 0.05, 0.075, 0.1])
    assert lr_at(cfg, 4, 14) == pytest.approx(0.1)  # cosine starts at the peak after warm-up
    assert lr_at(cfg, 9, 14) == pytest.approx(0.05)  # half way: half the rate
    assert lr_at(cfg, 14, 14) == pytest.approx(0.0, abs=1e-12)
    const = replace(cfg, schedule="constant", warmup=0)
    assert {lr_at(const, s, 14) for s in range(14)} == {0.1}


def test_cosine_time_decays_over_whichever_budget_is_further_along():
    cfg = replace(BASE, lr=0.1, warmup=4, schedule="cosine-time", time_limit=10.0)
    assert lr_at(cfg, 2, 14, time_used=9.0) == pytest.approx(0.075)  # the warm-up is in steps
    assert lr_at(cfg, 5, 14, time_used=5.0) == pytest.approx(0.05)  # a tenth of the steps, half the time
    assert lr_at(cfg, 9, 14, time_used=1.0) == pytest.approx(0.05)  # half the steps, a tenth of the time
    assert lr_at(cfg, 5, 14, time_used=10.0) == pytest.approx(0.0, abs=1e-12)
    assert lr_at(replace(cfg, schedule="cosine"), 5, 14, time_used=5.0) == pytest.approx(0.1 * 0.5 * (1 + math.cos(math.pi / 10)))
    with pytest.raises(UserError, match="give a time_limit"):
        replace(cfg, time_limit=None).validate()


def test_a_cosine_time_run_the_clock_stops_ends_annealed(tmp_path):
    from sidechannel.runs import load_checkpoint

    cfg = replace(BASE, steps=10**6, eval_every=10**5, schedule="cosine-time", warmup=5, time_limit=1.5, clock="cpu")
    summary = train(cfg, tmp_path / "t", progress=False)
    assert summary["status"] == "time limit" and summary["steps"] < 10**6
    last = load_checkpoint(tmp_path / "t" / "checkpoint.pt")["optim"]["param_groups"][0]["lr"]
    assert last < 0.05 * cfg.lr  # the cosine (over the steps, still near its peak) followed the clock to ~0
    assert summary["recipe"]["schedule"] == "cosine-time"


def test_weight_decay_uses_adamw_and_shrinks_weights(tmp_path):
    from sidechannel.runs import load_checkpoint

    plain = train(replace(BASE, steps=40), tmp_path / "a", progress=False)
    decayed = train(replace(BASE, steps=40, weight_decay=50.0, lr=1e-2), tmp_path / "b", progress=False)
    assert plain and decayed

    def norm(run):
        return sum(float((v.float() ** 2).sum()) for k, v in load_checkpoint(run / "checkpoint.pt")["model"].items() if "weight" in k)

    assert norm(tmp_path / "b") < norm(tmp_path / "a")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"batch_size": 0}, "batch_size must be a whole number >= 1 and <= 1,000,000, got 0"),
        ({"steps": -5}, "steps must be a whole number >= 1 and <= 1,000,000,000, got -5"),
        ({"eval_every": 0}, "eval_every must be"),
        ({"checkpoint_every": 0}, "checkpoint_every must be"),
        ({"smooth": 0}, "smooth must be"),
        ({"eval_subset": 0}, "eval_subset must be"),
        ({"train_size": 0}, "train_size must be"),
        ({"seed": -1}, "seed must be a whole number >= 0"),
        ({"lr": 0.0}, "lr must be a finite number > 0"),
        ({"lr": float("nan")}, "lr must be a finite number > 0"),
        ({"lr": float("inf")}, "lr must be a finite number > 0"),
        ({"epochs": -1.0}, "epochs must be a finite number > 0"),
        ({"time_limit": 0.0}, "time_limit must be a finite number > 0"),
        ({"warmup": -1}, "warmup must be a whole number >= 0"),
        ({"weight_decay": -0.1}, "weight_decay must be a finite number >= 0"),
        ({"schedule": "linear"}, "schedule must be one of constant, cosine"),
        ({"precision": "fp8"}, "precision must be one of"),
        ({"precision": "fp16"}, "fp16 needs a CUDA device"),
        ({"memory_format": "nhwc"}, "memory_format must be one of"),
        ({"device": "cuda:7"}, "device 'cuda:7' is not available here"),
        ({"device": "banana"}, "unknown device"),
        ({"online": True, "data": "x.h5"}, "cannot be combined with a dataset file"),
        ({"online": True, "epochs": 2.0}, "an online run has none"),
        ({"test_data": "x.h5"}, "test_data given without data"),
        ({"error_levels": (0.1, float("nan"))}, "error_levels must be a finite number > 0"),
        ({"lr": 1e300}, "lr must be a finite number > 0 and <= 10, got 1e.300"),
        ({"epochs": 1e300}, "epochs must be a finite number > 0 and <= 1,000,000"),
        ({"epochs": 1e6, "batch_size": 1}, "are 2,000,000,000 steps, more than 1,000,000,000; give fewer epochs"),
        ({"error_levels": (0.5, 2.0)}, "error_levels 2 is above 1"),
        ({"batch_size": 2001}, "batch_size 2,001 is larger than the training set (train_size 2,000)"),
        ({"spec": ""}, "spec must not be empty"),
    ],
)
def test_every_bad_value_is_one_line_and_leaves_no_folder(tmp_path, change, message):
    out = tmp_path / "run"
    with pytest.raises(UserError, match=message.replace("(", r"\(").replace(")", r"\)")) as err:
        train(replace(BASE, **change), out, progress=False)
    assert "\n" not in str(err.value)
    assert not out.exists()


def test_augment_needs_a_symmetry_group_and_keeps_runs_exact(tmp_path):
    with pytest.raises(UserError, match="no symmetry group to augment with"):
        train(replace(BASE, problem="col2d-f", augment=True), tmp_path / "f", progress=False)
    assert not (tmp_path / "f").exists()
    cfg = replace(BASE, problem="2d-block", spec="C3/4-M2-F16", augment=True, online=True, steps=30, test_size=200)
    a = train(cfg, tmp_path / "a", progress=False)
    b = train(cfg, tmp_path / "b", progress=False)
    assert a["recipe"]["augment"] and a["test_error"] == b["test_error"]


def test_an_existing_file_is_not_a_run_folder(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(UserError, match="exists and is not a folder"):
        train(BASE, tmp_path / "f", progress=False)


# --- a mini-batch is never larger than the set it draws from ------------------------------


def test_every_epoch_batch_holds_batch_size_distinct_examples():
    # 23 examples, batches of 5: 4 a permutation (3 left over), so 12 steps are 3 epochs,
    # 60 examples drawn, no row twice within an epoch.
    problem = get_problem("toy-lookup-v1")
    examples = Examples(problem.generate(23, np.random.default_rng(0)))
    source = EpochBatches(examples, seed=1, batch_size=5)
    for epoch in range(3):
        rows = np.concatenate([batch_indices(1, 4 * epoch + s, 23, 5) for s in range(4)])
        assert len(rows) == 20 and len(set(rows.tolist())) == 20
    assert sum(len(source.batch(s).target) for s in range(12)) == 12 * 5
    with pytest.raises(ValueError, match="a mini-batch of 24 cannot be drawn from 23 examples"):
        EpochBatches(examples, seed=1, batch_size=24)


def test_a_batch_larger_than_the_files_training_rows_is_refused_and_equal_is_trained(tmp_path):
    problem = get_problem("toy-lookup-v1")
    data = save_batch(tmp_path / "d.h5", problem, problem.generate(60, np.random.default_rng(0)))
    cfg = replace(BASE, data=str(data), val_size=20, test_size=20, steps=6, eval_every=3, eval_subset=20)  # 20 training rows
    with pytest.raises(UserError, match=r"batch_size 21 is larger than the training set \(20 rows of .*d\.h5 before the 40 held out\)"):
        train(replace(cfg, batch_size=21), tmp_path / "big", progress=False)
    assert not (tmp_path / "big").exists()
    summary = train(replace(cfg, batch_size=20), tmp_path / "run", progress=False)
    assert summary["steps"] == 6 and summary["examples_seen"] == 6 * 20  # each step drew the whole set
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["examples"] for r in rows] == [60, 120]


def test_a_generated_set_takes_a_batch_of_its_size_and_online_any(tmp_path):
    summary = train(replace(BASE, train_size=32, batch_size=32, steps=2, eval_every=2), tmp_path / "a", progress=False)
    assert summary["examples_seen"] == 64
    train(replace(BASE, train_size=10, batch_size=32, online=True, steps=2, eval_every=2), tmp_path / "b", progress=False)
    with pytest.raises(UserError, match="batch_size 33 is larger than the training set"):
        replace(BASE, train_size=32, batch_size=33).validate()
