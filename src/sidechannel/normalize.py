"""Problem units <-> network units, and batched inference (paper Section III-A: the
network's inputs are the occupancy grid and the side-channel vector; its output a class
score or a value): the one conversion that training, evaluation and prediction share.

    grid      (B, *grid) 0/1         -> (B, 1, *grid) float 0/1 (the channel axis added)
    side      (B, d) problem units   -> (B, d) float, [-1, 1] over the problem's side range
    target    regression values      -> [0, 1] over the problem's target range, then the
                                        run's `target_transform` (sqrt, log); labels as they are
    output    (B, C) logits          -> class index (argmax); (B, 1) -> value in problem units

Your own training loop (docs/guides/own-loop.md) uses the same `Normalizer`, or
`scale_side` for the side channel alone."""

from __future__ import annotations

import math

import numpy as np
import torch

from sidechannel.batches import Examples
from sidechannel.precision import autocast
from sidechannel.problems import Batch, Problem


def side_scaling(low, high) -> tuple[np.ndarray, np.ndarray]:
    """(low, scale), float32 arrays of (d,): `(side - low) * scale - 1` maps the side range
    [low, high] onto [-1, 1], entry by entry (a range of zero width maps its one value to -1)."""
    low, high = (np.asarray(v, dtype=np.float32) for v in (low, high))
    return low, (2.0 / np.maximum(high - low, 1e-12)).astype(np.float32)


def scale_side(side: np.ndarray, problem: Problem) -> np.ndarray:
    """Side-channel vectors (n, d) in the problem's units -> what the network sees: (n, d)
    float32, [-1, 1] over `problem.side_range()` (a value outside the range lands outside
    [-1, 1]), exactly as the trainer, its evaluation and the Predictor scale them."""
    low, scale = side_scaling(*problem.side_range())
    return ((np.asarray(side, dtype=np.float32) - low) * scale - 1).astype(np.float32)


# target_transform `log`: u in [0, 1] -> log(1 + LOG_SPAN u) / log(1 + LOG_SPAN), which resolves
# values down to about 1/LOG_SPAN of the target range.
LOG_SPAN = 1000.0
_LOG_NORM = math.log1p(LOG_SPAN)


def target_to_network(t: torch.Tensor, low: float, scale: float, transform: str = "linear") -> torch.Tensor:
    """Regression targets in problem units -> what the network is trained to output:
    u = (t - low) / scale in [0, 1] over the problem's target range, then `transform`:
    `linear` u, `sqrt` sqrt(u), `log` log(1 + LOG_SPAN u) / log(1 + LOG_SPAN)."""
    u = (t.float() - low) / scale
    if transform == "sqrt":
        return u.clamp(min=0).sqrt()
    if transform == "log":
        return torch.log1p(u.clamp(min=0) * LOG_SPAN) / _LOG_NORM
    return u


def network_to_target(z: torch.Tensor, low: float, scale: float, transform: str = "linear") -> torch.Tensor:
    """The inverse of `target_to_network` (an output below the transform's 0 maps to the
    range's low end for sqrt and log); plain tensor arithmetic, so that it traces and exports."""
    if transform == "sqrt":
        z = z.clamp(min=0) ** 2
    elif transform == "log":
        z = (torch.exp(z.clamp(min=0) * _LOG_NORM) - 1) / LOG_SPAN
    return z * scale + low


class Normalizer:
    """Problem units <-> network units: occupancy as 0/1 floats, side channel to
    [-1, 1] by the problem's side range, regression targets to [0, 1] by its range and then
    through `transform` (TrainConfig.target_transform: `target_to_network`).

    On CUDA the host arrays go through pinned memory with non-blocking copies, so the
    copy of step t+1 overlaps the compute of step t."""

    def __init__(
        self, problem: Problem, device: torch.device, layout: torch.memory_format = torch.contiguous_format, transform: str = "linear"
    ):
        low, scale = side_scaling(*problem.side_range())
        self.side_low = torch.as_tensor(low, device=device)
        self.side_scale = torch.as_tensor(scale, device=device)
        self.regression = not problem.task.classification
        self.t_low, t_high = problem.target_range
        self.t_scale = t_high - self.t_low
        self.transform = transform
        self.device = device
        self.layout = layout
        self._pin = device.type == "cuda"

    def _move(self, array: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(np.ascontiguousarray(array))
        if self._pin:
            return t.pin_memory().to(self.device, non_blocking=True)
        return t.to(self.device)

    def inputs(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        main = self._move(batch.main).unsqueeze(1).float()  # (B, 1, *grid)
        if self.layout is not torch.contiguous_format:
            main = main.contiguous(memory_format=self.layout)
        side = self._move(batch.side)
        return main, (side - self.side_low) * self.side_scale - 1

    def target(self, batch: Batch) -> torch.Tensor:
        t = self._move(batch.target)
        return target_to_network(t, self.t_low, self.t_scale, self.transform).unsqueeze(1) if self.regression else t.long()

    def prediction(self, out: torch.Tensor) -> torch.Tensor:
        """Network output -> prediction in problem units (class index or value)."""
        out = out.float()
        return network_to_target(out[:, 0], self.t_low, self.t_scale, self.transform) if self.regression else out.argmax(1)


# Cells of main-channel input per inference batch: the first conv stage's output is about
# channels x cells floats, so this bounds it near 50 x 2^21 x 4 B = 400 MB (Col Arm: 22
# examples a batch, 20x20 grids: the cap of 500).
_EVAL_CELLS = 2**21


def predict(
    model, examples: Examples, idx: np.ndarray, norm: Normalizer, precision: str = "fp32", batch_size: int | None = None
) -> np.ndarray:
    """Predictions in problem units for examples[idx], in inference mode under `precision`."""
    if batch_size is None:
        batch_size = int(max(1, min(500, _EVAL_CELLS // math.prod(model.main_shape))))
    was_training = model.training
    model.eval()
    preds = []
    with torch.inference_mode(), autocast(precision, norm.device):
        for start in range(0, len(idx), batch_size):
            main, side = norm.inputs(examples.get(idx[start : start + batch_size]))
            preds.append(norm.prediction(model(main, side)).cpu().numpy())
    model.train(was_training)
    return np.concatenate(preds) if preds else np.zeros(0)
