"""What a reviewer's trust rests on: streams that cannot collide, validation and test sets
apart from training and from each other, choices that never read the test set, and the
paired tests and intervals checked against hand computations."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import shutil
from fractions import Fraction
from pathlib import Path

import h5py
import numpy as np
import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from scipy import stats as scipy_stats

from sidechannel import streams
from sidechannel.config import TrainConfig
from sidechannel.data import write_dataset
from sidechannel.experiments.compare import compare
from sidechannel.experiments.recipes import verdict
from sidechannel.problems import get_problem
from sidechannel.stats import mcnemar_exact, paired_squared, wilson
from sidechannel.streams import seeded
from sidechannel.train import Run

STREAM_IDS = [getattr(streams, name) for name in dir(streams) if name.startswith("STREAM_")]
# Adversarial seeds: each collided with another run's stream under SeedSequence([seed, *key]),
# which split a seed >= 2**32 into two words that ran into the key's.
ADVERSARIAL = [0, 1, 2, 3, 6, 2**32, 2**32 + 1, 2**33, 3 * 2**32, 6 * 2**32, 2**62 + 5, 2**63 - 1]


def _fingerprint(rng: np.random.Generator) -> tuple[int, ...]:
    return tuple(int(v) for v in rng.integers(0, 2**63, size=4))


def test_the_old_construction_collided_and_the_new_one_does_not():
    old = lambda seed, *key: _fingerprint(np.random.default_rng(np.random.SeedSequence([seed, *key])))  # noqa: E731
    # seed 0's online batch of step 1 was seed 6 * 2**32's training set; [0, 2] and [0, 2, 0] were alike.
    assert old(0, streams.STREAM_ONLINE, 1) == old(streams.STREAM_ONLINE * 2**32, 1)
    assert old(0, 2) == old(0, 2, 0)
    assert _fingerprint(seeded(0, streams.STREAM_ONLINE, 1)) != _fingerprint(
        seeded(streams.STREAM_ONLINE * 2**32, streams.STREAM_TRAIN_SET)
    )
    assert _fingerprint(seeded(0, 2)) != _fingerprint(seeded(0, 2, 1))


def test_every_stream_of_every_seed_is_its_own():
    seeds = ADVERSARIAL + [int(s) for s in np.random.default_rng(12345).integers(0, 2**63, size=20)]
    seen: dict[tuple[int, ...], tuple[int, int, int]] = {}
    for seed, stream, index in itertools.product(seeds, STREAM_IDS, range(4)):
        fp = _fingerprint(seeded(seed, stream, index))
        assert fp not in seen, f"{(seed, stream, index)} shares its generator with {seen[fp]}"
        seen[fp] = (seed, stream, index)
    assert len(seen) == len(seeds) * len(STREAM_IDS) * 4


def test_out_of_range_stream_is_refused():
    with pytest.raises(ValueError):
        seeded(0, 2**32)
    with pytest.raises(ValueError):
        seeded(-1, 1)


def _hashes(batch) -> set[bytes]:
    return {hashlib.sha1(m.tobytes() + s.tobytes()).digest() for m, s in zip(batch.main, batch.side)}


def _all(examples):
    return examples.get(np.arange(len(examples)))


@pytest.mark.parametrize("seeds", [(0, 6 * 2**32), (1, 2**32 + 1), (0, 2**33)])
def test_two_runs_never_share_a_scene(tmp_path, seeds):
    """Training, online, validation and test examples of two runs (adversarial seed pairs),
    hashed scene by scene: every set is disjoint from every other, within a run and across."""
    sets: dict[str, set[bytes]] = {}
    for seed in seeds:
        for online in (False, True):
            cfg = TrainConfig(
                problem="2d-block",
                arch="mixin",
                seed=seed,
                train_size=300,
                val_size=200,
                test_size=200,
                batch_size=50,
                online=online,
                device="cpu",
                spec="C3/4-M2-F16",
            )
            run = Run(cfg, tmp_path / f"r{seed}{online}", resume=False)
            try:
                if online:
                    sets[f"{seed} online"] = set().union(*(_hashes(run.train_source.batch(s)) for s in range(6)))
                else:
                    sets[f"{seed} train"] = _hashes(_all(run.train_source.examples))
                sets[f"{seed} val"] = _hashes(_all(run.val_set))
                sets[f"{seed} test"] = _hashes(_all(run.test_set))
            finally:
                run.train_source.close()
    for (a, ha), (b, hb) in itertools.combinations(sets.items(), 2):
        assert not ha & hb, f"{a} and {b} share {len(ha & hb)} scenes"
    assert all(len(h) >= 200 for h in sets.values())


def test_a_data_file_is_cut_into_train_validation_and_test(tmp_path):
    problem = get_problem("2d-block")
    data = write_dataset(tmp_path / "d.h5", problem, 600, seed=3, progress=False)
    run = Run(
        TrainConfig(problem="2d-block", arch="mixin", data=str(data), val_size=100, test_size=150, device="cpu", spec="C3/4-M2-F16"),
        tmp_path / "run",
        resume=False,
    )
    assert list(run.train_source.examples.rows) == list(range(350))
    assert list(run.val_set.rows) == list(range(350, 450)) and list(run.test_set.rows) == list(range(450, 600))
    parts = [_hashes(_all(run.train_source.examples)), _hashes(_all(run.val_set)), _hashes(_all(run.test_set))]
    assert all(not a & b for a, b in itertools.combinations(parts, 2))
    # With a test file, the validation rows are the data file's last.
    test = write_dataset(tmp_path / "t.h5", problem, 80, seed=4, progress=False)
    run = Run(
        TrainConfig(problem="2d-block", arch="mixin", data=str(data), test_data=str(test), val_size=100, device="cpu", spec="C3/4-M2-F16"),
        tmp_path / "run2",
        resume=False,
    )
    assert list(run.train_source.examples.rows) == list(range(500)) and list(run.val_set.rows) == list(range(500, 600))
    assert len(run.test_set) == 80


def _toy_file(path: Path, seed: int = 0, n: int = 1200) -> Path:
    return write_dataset(path, get_problem("toy-lookup"), n, seed=seed, progress=False)


TINY = {"steps": 120, "eval_every": 20, "eval_subset": 100, "smooth": 3, "time_limit": None, "test_size": 200, "val_size": 200}


@pytest.mark.studies
def test_the_choice_never_reads_the_test_set(tmp_path):
    """Two comparisons on files that differ only in the test rows' labels: the curves, the
    validation errors and the chosen architecture are the same; the test errors are not."""
    a = _toy_file(tmp_path / "a.h5")
    b = tmp_path / "b.h5"
    shutil.copy(a, b)
    with h5py.File(b, "r+") as f:
        target = f["target"][...]
        target[-200:] = 1 - target[-200:]  # the test rows: flip every label
        f["target"][...] = target
    archs = ["baseline", "mixin", "stack"]
    for name, data in (("A", a), ("B", b)):
        compare("toy-lookup", tmp_path / name, archs=archs, data=str(data), overrides=TINY, progress=False, isolate=False, device="cpu")
    ta, tb = (json.loads((tmp_path / n / "table.json").read_text()) for n in "AB")
    assert ta["choice"] == tb["choice"] and ta["choice"]["chosen_on"] == "validation"
    for ra, rb in zip(ta["rows"], tb["rows"]):
        assert ra["val_error"] == rb["val_error"] and ra["smoothed_val_error"] == rb["smoothed_val_error"]
        assert ra["test_error"] == pytest.approx(1 - rb["test_error"])  # the flipped test labels show in the test error only

    def curve(folder: Path) -> list[dict]:
        rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
        return [{k: v for k, v in r.items() if k not in ("time", "cpu_time")} for r in rows]

    for arch in archs:
        run = f"toy-lookup-v1__{arch}__0"
        assert curve(tmp_path / "A" / run) == curve(tmp_path / "B" / run)
    best = min(ta["rows"], key=lambda r: r["val_error"])["arch"]
    assert ta["choice"]["best"] == best
    # The report's paired counts are a hand count over the two runs' test predictions.
    other = next(r for r in ta["paired"] if r["arch"] != best)
    pa, pb = (np.load(tmp_path / "A" / f"toy-lookup-v1__{x}__0" / "predictions.npz") for x in (other["arch"], best))
    assert other["test"]["only_this_worse"] == int(np.sum((pa["prediction"] != pa["target"]) & (pb["prediction"] == pb["target"])))
    assert other["test"]["only_best_worse"] == int(np.sum((pa["prediction"] == pa["target"]) & (pb["prediction"] != pb["target"])))
    assert f"chosen on the validation error: **{best}**" in (tmp_path / "A" / "report.md").read_text()


def _mcnemar_by_hand(b: int, c: int) -> float:
    n, k = b + c, min(b, c)
    return float(min(Fraction(1), 2 * Fraction(sum(math.comb(n, i) for i in range(k + 1)), 2**n)))


def _pairs(b: int, c: int, both_wrong: int = 3, both_right: int = 5):
    """Predictions of two classifiers with b examples only A gets wrong, c only B."""
    target = np.zeros(b + c + both_wrong + both_right, dtype=np.int64)
    a = np.array([1] * b + [0] * c + [1] * both_wrong + [0] * both_right)
    bb = np.array([0] * b + [1] * c + [1] * both_wrong + [0] * both_right)
    return a, bb, target


def test_mcnemar_against_hand_counts_and_a_textbook_value():
    # b = 1, c = 9: p = 2 * (1 + 10) / 2**10 = 0.021484375.
    t = mcnemar_exact(*_pairs(1, 9))
    assert (t.only_a_worse, t.only_b_worse) == (1, 9) and t.p == pytest.approx(22 / 1024, rel=1e-12)
    for b, c in [(0, 0), (5, 5), (0, 7), (12, 30), (40, 41)]:
        assert mcnemar_exact(*_pairs(b, c)).p == pytest.approx(_mcnemar_by_hand(b, c), rel=1e-9), (b, c)
    # Large counts (a full test set's) stay finite, as the binomial test's.
    assert mcnemar_exact(*_pairs(900, 1100)).p == pytest.approx(scipy_stats.binomtest(900, 2000, 0.5).pvalue, rel=1e-6)


def test_paired_regression_test_against_enumeration():
    """Wilcoxon signed-rank on squared-error differences: the exact p-value by enumerating all
    2^10 sign patterns of the ranks (no ties), against the implementation."""
    target = np.zeros(10)
    pred_a = np.array([0.3, 1.1, 0.2, 2.0, 0.9, 1.7, 0.4, 1.4, 2.6, 0.75])
    pred_b = np.array([0.5, 0.2, 1.3, 0.1, 1.2, 0.6, 2.2, 0.35, 0.15, 1.05])
    d = pred_a**2 - pred_b**2
    ranks = scipy_stats.rankdata(np.abs(d))
    w_plus = ranks[d > 0].sum()
    total = ranks.sum()
    observed = min(w_plus, total - w_plus)
    count = sum(
        1
        for signs in itertools.product((0, 1), repeat=10)
        if min(s := sum(r for r, g in zip(ranks, signs) if g), total - s) <= observed + 1e-9
    )
    t = paired_squared(pred_a, pred_b, target)
    assert t.p == pytest.approx(count / 2**10, rel=1e-9)
    assert (t.only_a_worse, t.only_b_worse) == (int(np.sum(d > 0)), int(np.sum(d < 0)))


def test_wilson_interval_against_a_textbook_value():
    # Newcombe (1998), Table I: 81 of 263 -> [0.2553, 0.3662].
    lo, hi = wilson(81, 263)
    assert (round(lo, 4), round(hi, 4)) == (0.2553, 0.3662)


def test_verdict_beats_only_outside_the_interval():
    assert verdict([(0.011, 0.016), (0.012, 0.015)], 0.017) == "beats"
    assert verdict([(0.011, 0.018), (0.012, 0.015)], 0.017) == "reaches"  # the paper's cell inside one interval
    assert verdict([(0.018, 0.025)], 0.017) == "misses"
