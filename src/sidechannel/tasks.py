"""What "classification" and "regression" mean, defined once: the loss (paper Section
III-A: softmax cross-entropy, mean squared error), the error measure of Table II (error
rate, RMSE in problem units), the target dtype, and how an error is written."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Task:
    name: str
    error_name: str  # what Table II reports
    target_dtype: np.dtype

    @property
    def classification(self) -> bool:
        return self.name == "classification"

    def loss(self) -> torch.nn.Module:
        return torch.nn.CrossEntropyLoss() if self.classification else torch.nn.MSELoss()

    def error(self, pred: np.ndarray, target: np.ndarray) -> float:
        """Error rate, or RMSE in the units of the targets."""
        if self.classification:
            return float(np.mean(pred != target))
        return float(np.sqrt(np.mean((np.asarray(pred, np.float64) - target) ** 2)))

    def format(self, value: float | None) -> str:
        if value is None:
            return "-"
        return f"{100 * value:.1f}%" if self.classification else f"{value:.3g}"

    def default_levels(self, target_range: tuple[float, float]) -> tuple[float, ...]:
        """Error levels for time-to-reach: error rates, or fractions of the target range."""
        if self.classification:
            return (0.3, 0.2, 0.1, 0.05)
        lo, hi = target_range
        return tuple((hi - lo) * f for f in (0.2, 0.1, 0.05))


CLASSIFICATION = Task("classification", "error rate", np.dtype(np.int64))
REGRESSION = Task("regression", "RMSE", np.dtype(np.float32))
TASKS = {t.name: t for t in (CLASSIFICATION, REGRESSION)}


def get_task(name: str) -> Task:
    return TASKS[name]
