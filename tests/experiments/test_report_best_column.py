"""The comparison report says which of its two validation columns chose the best
architecture, and the one it names is the one that did."""

from __future__ import annotations

import toy_problem  # noqa: F401  (registers the toy problems)

from sidechannel.experiments.compare import compare
from sidechannel.experiments.report import write_report
from sidechannel.runs import read_summary, write_summary

TINY = {"steps": 20, "train_size": 500, "test_size": 100, "eval_every": 10, "eval_subset": 50, "time_limit": None}


def test_the_report_names_the_column_that_chose_the_best(tmp_path):
    compare("toy-lookup-v1", tmp_path, archs=["mixin", "stack"], overrides=TINY, progress=False, isolate=False, device="cpu")
    # By hand: mixin leads the smoothed curve, stack the full validation set. The best must
    # be stack, and the sentence must name the column that says so.
    for arch, smoothed, full in (("mixin", 0.01, 0.40), ("stack", 0.30, 0.20)):
        run = tmp_path / f"toy-lookup-v1__{arch}__0"
        write_summary(run, {**read_summary(run), "smoothed_val_error": smoothed, "val_error": full})
    report = write_report(tmp_path).read_text()
    assert "| mixin | 1.0% | 40.0% |" in report and "| stack | 30.0% | 20.0% |" in report  # the two columns as read
    assert 'The best architecture is the one with the lowest "validation" ("validation (smoothed)" chooses nothing' in report
    assert "Best architecture, chosen on the validation error: **stack**" in report
