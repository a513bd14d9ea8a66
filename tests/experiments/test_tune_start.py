"""Where a study starts (`--start-from`): by default from the known-good set, so that a
study of few trials runs what `compare` would before it samples; and the best trial's run
folder, which the report offers as it is, really exports and predicts."""

from __future__ import annotations

import inspect
import json
import re
import shlex
from pathlib import Path

import h5py
import numpy as np
import pytest

optuna = pytest.importorskip("optuna")

import toy_problem  # noqa: E402,F401  (registers the toy problems)
from runners import in_process  # noqa: E402

from sidechannel import Predictor  # noqa: E402
from sidechannel.cli import tune_cmd  # noqa: E402
from sidechannel.data import save_batch  # noqa: E402
from sidechannel.deploy.export import run_torchscript  # noqa: E402
from sidechannel.errors import UserError  # noqa: E402
from sidechannel.experiments import tune as tune_module  # noqa: E402
from sidechannel.experiments.compare import default_archs  # noqa: E402
from sidechannel.experiments.presets import PRESETS  # noqa: E402
from sidechannel.experiments.tune_space import start_archs  # noqa: E402
from sidechannel.problems import get_problem  # noqa: E402
from sidechannel.streams import STREAM_TEST_SET, seeded  # noqa: E402

# 10 steps a trial: what is tested is the queue and the run folder, not the training. fp32, so
# that the study's test predictions and the Predictor's (fp32) are the same arithmetic.
TINY = {"train_size": 3000, "val_size": 300, "test_size": 300, "eval_every": 5, "eval_subset": 200, "smooth": 3, "precision": "fp32"}

# The known-good set of toy-lookup (classification) at the quick preset, by hand: the project's
# best for classification at its default options (only the space's options are named), then
# compare's paper set at the quick widths (10, 1000) in the classification order, the narrow
# map last.
KNOWN_GOOD_TOY = [
    "activation-deconv:hidden=64,depth=2,width=32",
    "kernel:hidden=32",
    "activation:hidden=1000,depth=2",
    "stack:at=0",
    "mixin",
    "activation:hidden=10,depth=2",
]


def _trials(out: Path, name: str = "toy-lookup-v1"):
    return optuna.load_study(study_name=name, storage=f"sqlite:///{out / 'study.db'}").trials


@pytest.fixture(scope="module")
def default_study(tmp_path_factory):
    """A study made without --start-from, one trial past the known-good set, run from inside
    its parent folder (so the report names the run folder by a relative path)."""
    root = tmp_path_factory.mktemp("default_study")
    mp = pytest.MonkeyPatch()
    mp.chdir(root)
    try:
        tune_module.tune("toy-lookup", Path("s"), trials=len(KNOWN_GOOD_TOY) + 1, steps=10, overrides=TINY, progress=False, isolate=False)
    finally:
        mp.undo()
    return root


@pytest.mark.studies
def test_the_default_study_runs_the_known_good_set_first(default_study):
    trials = _trials(default_study / "s")
    archs = [t.user_attrs["config"]["arch"] for t in trials]
    assert archs[: len(KNOWN_GOOD_TOY)] == KNOWN_GOOD_TOY
    assert [t.user_attrs.get("start") for t in trials] == ["known-good"] * len(KNOWN_GOOD_TOY) + [None]  # then TPE
    report = (default_study / "s" / "report.md").read_text()
    assert f"started from the known-good set (`--start-from known-good`, the default): its first {len(KNOWN_GOOD_TOY)} trials" in report
    assert all(f"`{a}`" in report for a in KNOWN_GOOD_TOY)
    # The command line's default is the library's.
    cli = inspect.signature(tune_cmd.tune).parameters["start_from"].default
    assert cli == inspect.signature(tune_module.tune).parameters["start_from"].default == "known-good"


@pytest.mark.studies
def test_a_study_shorter_than_the_set_runs_its_head_and_says_what_stays_queued(tmp_path):
    tune_module.tune("toy-lookup", tmp_path / "s", trials=2, steps=10, overrides=TINY, progress=False, isolate=False)
    trials = _trials(tmp_path / "s")
    ran = [t.user_attrs["config"]["arch"] for t in trials if t.state.name == "COMPLETE"]
    assert ran == KNOWN_GOOD_TOY[:2] and sum(t.state.name == "WAITING" for t in trials) == len(KNOWN_GOOD_TOY) - 2
    assert f"its first 2 trials were queued (`{ran[0]}`, `{ran[1]}`)" in (tmp_path / "s" / "report.md").read_text()
    assert f"{len(KNOWN_GOOD_TOY) - 2} more stay queued, for a larger --trials." in (tmp_path / "s" / "report.md").read_text()


def test_start_from_none_samples_every_trial(tmp_path):
    tune_module.tune("toy-lookup", tmp_path / "s", trials=3, steps=10, overrides=TINY, progress=False, isolate=False, start_from="none")
    trials = _trials(tmp_path / "s")
    assert len(trials) == 3 and not any("start" in t.user_attrs for t in trials)
    assert "Every trial was sampled (`--start-from none`)." in (tmp_path / "s" / "report.md").read_text()
    # Made without a start, the study refuses to go on under the default one (its queue would differ).
    with pytest.raises(UserError, match=r"another start \(--start-from\) \(\"none\", not \"known-good\"\)"):
        tune_module.tune("toy-lookup", tmp_path / "s", trials=4, steps=10, overrides=TINY, progress=False, isolate=False)


@pytest.mark.parametrize(
    "problem, preset, want",
    [
        # three widths: the widest in the family's place, the two narrower ones last, in compare's order
        (
            "2d-block-v1",
            "cpu",
            [
                "activation-deconv",
                "kernel",
                "activation:hidden=2000",
                "stack",
                "mixin",
                "baseline",
                "activation:hidden=10",
                "activation:hidden=1000",
            ],
        ),
        # regression: FiLM first, then the regression order; the paper stacked after the first pooling layer here
        ("col2d-v-v1", "quick", ["film", "activation:hidden=1000", "kernel", "stack:at=1", "mixin", "baseline", "activation:hidden=10"]),
        # a preset whose own architectures hold the best lists it once; the ones the order does not rank come after it
        (
            "2d-block-v1",
            "long",
            [
                "activation-deconv",
                "kernel",
                "activation:hidden=1000",
                "stack",
                "mixin",
                "hybrid:hidden=1000",
                "film",
                "activation-points:points=32,init=segment",
                "baseline",
            ],
        ),
    ],
)
def test_known_good_order_by_hand(problem, preset, want):
    assert start_archs(get_problem(problem), PRESETS[preset], "known-good") == want
    assert start_archs(get_problem(problem), PRESETS[preset], "paper") == default_archs(get_problem(problem), PRESETS[preset])
    assert start_archs(get_problem(problem), PRESETS[preset], "none") == []


def test_the_best_trials_run_folder_exports_and_predicts_as_it_is(default_study, monkeypatch, capsys):
    """The report's commands name the best trial's run folder; that folder, untouched, exports
    (the export checks itself against the Predictor), and its Predictor gives back, on the
    trainer's own test pool, the predictions the study's end wrote."""
    trials = _trials(default_study / "s")
    best = min((t for t in trials if t.state.name == "COMPLETE"), key=lambda t: (t.value, t.number))
    run = Path("s") / "trials" / f"{best.number:04d}" / "run"
    report = (default_study / "s" / "report.md").read_text()
    assert f"sidechannel export {run} --format onnx --out model.onnx" in report
    assert f"sidechannel predict {run} --data FILE --out predictions.h5" in report
    named = shlex.split(re.search(r"^sidechannel export (.+) --format", report, re.M).group(1))[0]

    monkeypatch.chdir(default_study)
    result = in_process(monkeypatch, capsys, "export", named, "--format", "torchscript", "--out", "m.pt")
    assert result.returncode == 0, result.stderr
    predictor = Predictor.from_run(named, device="cpu")
    test = predictor.problem.generate(predictor.cfg.test_size, seeded(predictor.cfg.seed, STREAM_TEST_SET))
    np.testing.assert_array_equal(predictor(test.main, test.side).value, np.load(default_study / run / "predictions.npz")["prediction"])
    fresh = predictor.problem.generate(9, np.random.default_rng(5))
    np.testing.assert_allclose(run_torchscript(Path("m.pt"), fresh.main, fresh.side), predictor.outputs(fresh.main, fresh.side), atol=1e-5)

    data = save_batch(default_study / "d.h5", predictor.problem, fresh)
    result = in_process(monkeypatch, capsys, "predict", named, "--data", data, "--out", "p.h5", "--device", "cpu")
    assert result.returncode == 0, result.stderr
    with h5py.File(default_study / "p.h5") as f:
        np.testing.assert_array_equal(f["prediction"][:], predictor(fresh.main, fresh.side).value)
    assert json.loads((default_study / run / "config.json").read_text())["arch"] == best.user_attrs["config"]["arch"]
