"""Intervals and paired tests for the errors the reports print (beyond the paper, which
gives single numbers): one interval everywhere, and a paired test wherever two models are
compared on the same test examples.

    wilson            95% Wilson score interval of an error rate (every classification cell)
    error_interval    the error of a task with its 95% interval (Wilson; for RMSE the
                      normal interval of the mean squared error through the square root)
    mcnemar_exact     exact McNemar test of two classifiers on the same examples
    paired_squared    Wilcoxon signed-rank test on the paired squared errors of two regressors
    paired_test       the one of the two that fits the task
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

Z95 = 1.959964


def wilson(errors: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of an error rate `errors / n`."""
    if n <= 0:
        raise ValueError("an interval needs at least one example")
    p = errors / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(centre - half, 0.0), min(centre + half, 1.0)


def error_interval(classification: bool, pred: np.ndarray, target: np.ndarray, z: float = Z95) -> tuple[float, float, float]:
    """(error, low, high): the error rate with its Wilson interval, or the RMSE with the
    normal interval of the mean squared error (its standard error from the squared errors'
    spread) taken through the square root."""
    n = len(target)
    if n == 0:
        raise ValueError("no examples to evaluate")
    if classification:
        wrong = int(np.sum(pred != target))
        return wrong / n, *wilson(wrong, n, z)
    sq = (np.asarray(pred, np.float64) - np.asarray(target, np.float64)) ** 2
    mse = float(sq.mean())
    se = float(sq.std(ddof=1) / math.sqrt(n)) if n > 1 else float("inf")
    return math.sqrt(mse), math.sqrt(max(mse - z * se, 0.0)), math.sqrt(mse + z * se)


@dataclass(frozen=True)
class Paired:
    """A paired test of model A against model B on the same examples.

    only_a_worse: examples where A is wrong and B right (regression: A's squared error larger);
    only_b_worse: the other way round; p: two-sided p-value; test: its name."""

    only_a_worse: int
    only_b_worse: int
    p: float
    test: str


def mcnemar_exact(pred_a: np.ndarray, pred_b: np.ndarray, target: np.ndarray) -> Paired:
    """Exact McNemar test: under the null the discordant examples split as Binomial(b + c, 1/2);
    the two-sided p-value is twice the smaller tail, capped at 1."""
    wrong_a, wrong_b = np.asarray(pred_a) != target, np.asarray(pred_b) != target
    b, c = int(np.sum(wrong_a & ~wrong_b)), int(np.sum(~wrong_a & wrong_b))
    n = b + c
    if n == 0:
        return Paired(0, 0, 1.0, "exact McNemar")
    k = min(b, c)
    # Sum in log space: n reaches the test set's size, where C(n, k) / 2^n underflows.
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2) for i in range(k + 1)]
    top = max(logs)
    tail = math.exp(top) * sum(math.exp(v - top) for v in logs)
    return Paired(b, c, min(1.0, 2 * tail), "exact McNemar")


def paired_squared(pred_a: np.ndarray, pred_b: np.ndarray, target: np.ndarray) -> Paired:
    """Wilcoxon signed-rank test on the differences of squared errors (zero differences dropped)."""
    t = np.asarray(target, np.float64)
    d = (np.asarray(pred_a, np.float64) - t) ** 2 - (np.asarray(pred_b, np.float64) - t) ** 2
    worse_a, worse_b = int(np.sum(d > 0)), int(np.sum(d < 0))
    if worse_a + worse_b == 0:
        return Paired(0, 0, 1.0, "Wilcoxon signed-rank")
    from scipy import stats  # two seconds of start-up, paid by the reports that test a regression

    p = float(stats.wilcoxon(d, zero_method="wilcox", alternative="two-sided").pvalue)
    return Paired(worse_a, worse_b, p, "Wilcoxon signed-rank")


def paired_test(classification: bool, pred_a: np.ndarray, pred_b: np.ndarray, target: np.ndarray) -> Paired:
    """McNemar for classification, Wilcoxon on squared errors for regression."""
    if len(pred_a) != len(target) or len(pred_b) != len(target):
        raise ValueError("a paired test needs both models' predictions on the same examples")
    return (mcnemar_exact if classification else paired_squared)(pred_a, pred_b, target)


def format_p(p: float) -> str:
    """p-values as people read them: 0.032, 4e-07, <1e-300."""
    if p < 1e-300:
        return "<1e-300"
    return f"{p:.2g}" if p < 0.001 else f"{p:.3f}"
