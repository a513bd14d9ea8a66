"""What "classification" and "regression" mean, defined once: the loss (paper Section
III-A: softmax cross-entropy, mean squared error), the error measure of Table II (error
rate, RMSE in problem units) with its interval and paired test, the target dtype, the
network's output size, and how an error and a target are written.

A problem's `task` is one of these objects; on disk (summary.json, an imported problem's
description) it is its name. A Task equals its name, so `problem.task == "regression"`
in code written before it was an object still holds."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sidechannel.errors import UserError

# Every problem imports this module, and so do the processes that generate datasets,
# which need neither torch nor scipy: those two are imported where they are used.


@dataclass(frozen=True, eq=False)
class Task:
    name: str
    error_name: str  # what Table II reports
    target_dtype: np.dtype
    interval_name: str  # the 95% interval of `interval`
    paired_name: str  # the test of `paired`
    worse: str  # what makes one model worse than another on an example, in the paired test

    def __eq__(self, other) -> bool:
        if isinstance(other, Task):
            return self.name == other.name
        return isinstance(other, str) and self.name == other

    def __hash__(self) -> int:
        return hash(self.name)

    def __str__(self) -> str:
        return self.name

    @property
    def classification(self) -> bool:
        return self.name == "classification"

    def out_dim(self, num_classes: int) -> int:
        """The network's output size: one score per class, or one value."""
        return num_classes if self.classification else 1

    def loss(self, regression: str = "mse", delta: float = 0.05):
        """The training loss as a torch module: softmax cross-entropy; for regression, mean
        squared error (`mse`, the paper's) or the Huber loss of `delta` (`huber`)."""
        import torch

        if self.classification:
            return torch.nn.CrossEntropyLoss()
        return torch.nn.HuberLoss(delta=delta) if regression == "huber" else torch.nn.MSELoss()

    def error(self, pred: np.ndarray, target: np.ndarray) -> float:
        """Error rate, or RMSE in the units of the targets."""
        if self.classification:
            return float(np.mean(pred != target))
        return float(np.sqrt(np.mean((np.asarray(pred, np.float64) - target) ** 2)))

    def interval(self, pred: np.ndarray, target: np.ndarray) -> tuple[float, float, float]:
        """(error, low, high) with its 95% interval (`stats.error_interval`)."""
        from sidechannel import stats

        return stats.error_interval(self.classification, pred, target)

    def paired(self, pred_a: np.ndarray, pred_b: np.ndarray, target: np.ndarray):
        """The paired test of two models on the same examples (`stats.paired_test`, a `stats.Paired`)."""
        from sidechannel import stats

        return stats.paired_test(self.classification, pred_a, pred_b, target)

    def format(self, value: float | None, none: str = "-") -> str:
        """An error as Table II writes it: 12.3% or 0.0123 (problem units); `none` for a missing one."""
        if value is None:
            return none
        return f"{100 * value:.1f}%" if self.classification else f"{value:.3g}"

    def format_spread(self, spread: float, value: float) -> str:
        """A spread (a standard deviation) beside `value`, to the decimals `format` gives `value`:
        12.3% ± 0.4%, 0.94 ± 0.078, 176 ± 12 (not 0.94 ± 0.0784, whose last digit is noise)."""
        if self.classification or value == 0 or not math.isfinite(value):
            return self.format(spread)
        return f"{spread:.{max(2 - math.floor(math.log10(abs(value))), 0)}f}"

    def format_level(self, level: float) -> str:
        """An error level as a label: 10% or 0.5 (problem units)."""
        return f"{100 * level:g}%" if self.classification else f"{level:g}"

    def unit(self, target_range: tuple[float, float]) -> str:
        """What the error is measured in, for a report's sentence."""
        lo, hi = target_range
        return "error rate" if self.classification else f"RMSE (targets in [{lo:g}, {hi:g}])"

    def error_range(self, target_range: tuple[float, float]) -> str:
        """The range an error can take: [0, 100%], or the targets' range."""
        lo, hi = target_range
        return "[0, 100%]" if self.classification else f"[{lo:g}, {hi:g}]"

    def targets(self, num_classes: int, target_range: tuple[float, float]) -> str:
        """The targets in words: "2 classes" or "targets in [0, 4725]"."""
        lo, hi = target_range
        return f"{num_classes} classes" if self.classification else f"targets in [{lo:g}, {hi:g}]"

    def format_target(self, value) -> str:
        return f"class {int(value)}" if self.classification else f"{float(value):.3g}"

    def default_levels(self, target_range: tuple[float, float]) -> tuple[float, ...]:
        """Error levels for time-to-reach: error rates, or fractions of the target range."""
        if self.classification:
            return (0.3, 0.2, 0.1, 0.05)
        lo, hi = target_range
        return tuple((hi - lo) * f for f in (0.2, 0.1, 0.05))


CLASSIFICATION = Task("classification", "error rate", np.dtype(np.int64), "Wilson", "exact McNemar", "wrong")
REGRESSION = Task(
    "regression",
    "RMSE",
    np.dtype(np.float32),
    "MSE interval through the square root",
    "Wilcoxon signed-rank on squared errors",
    "larger squared error",
)
TASKS = {t.name: t for t in (CLASSIFICATION, REGRESSION)}


def get_task(task: str | Task) -> Task:
    """The Task of a name (or the Task itself); an unknown name is a UserError listing the two."""
    if isinstance(task, Task):
        return task
    if task not in TASKS:
        raise UserError(f"task {task!r} must be one of {', '.join(TASKS)}")
    return TASKS[task]
