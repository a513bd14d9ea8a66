"""Using a trained model: predictions on new grids in problem units (the use the paper
motivates in Section I, a learned check called from a planner or a robot stack).

`Predictor.from_run(run)` rebuilds a finished run and wraps its model in `InferenceNet`,
the one module that maps problem units to problem units: occupancy grids (n, *grid) and
side vectors (n, d) in, class probabilities (n, C) or values (n,) out, with the
trainer's normalization inside. The exported ONNX and TorchScript files
(`sidechannel.deploy.export`) are this same module, so they and the Predictor agree by
construction and the tests check that the runtimes do.

Input checks run on the numpy arrays, before any compute, with messages in the problem's
terms (its id, grid shape, side size); the network's own tensor checks are then redundant
and switched off.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sidechannel.config import TrainConfig
from sidechannel.errors import UserError
from sidechannel.normalize import Normalizer
from sidechannel.precision import autocast, check_inference_precision, pick_device
from sidechannel.problems import Problem
from sidechannel.runs import finished_run, load_run


class InferenceNet(nn.Module):
    """model(main, side) in problem units: main (B, *grid) 0/1 float, side (B, d) as the
    problem states it -> probabilities (B, C) for classification, values (B,) for
    regression. The side channel is normalized exactly as the trainer's `Normalizer`."""

    def __init__(self, model: nn.Module, problem: Problem, norm: Normalizer):
        super().__init__()
        self.model = model
        self.regression = not problem.task.classification
        self.register_buffer("side_low", norm.side_low.detach().clone())
        self.register_buffer("side_scale", norm.side_scale.detach().clone())
        self.t_low, self.t_scale = float(norm.t_low), float(norm.t_scale)

    def forward(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        x = main.float().unsqueeze(1)  # (B, 1, *grid)
        s = (side.float() - self.side_low) * self.side_scale - 1  # (B, d) in [-1, 1]
        out = self.model(x, s).float()
        if self.regression:
            return out[:, 0] * self.t_scale + self.t_low  # (B,)
        return out.softmax(dim=1)  # (B, C)


@dataclass(frozen=True)
class Prediction:
    """value: (n,) class indices (int64) or values (float32) in problem units;
    probabilities: (n, C) float32 for classification, None for regression."""

    value: np.ndarray
    probabilities: np.ndarray | None


class Predictor:
    """A trained model as a function of numpy arrays in problem units.

    pred = Predictor.from_run("runs/my_run")
    out = pred(main, side)      # main (n, *grid) 0/1, side (n, d)
    out.value                   # (n,) classes or values; out.probabilities (n, C)
    """

    def __init__(
        self, model: nn.Module, problem: Problem, cfg: TrainConfig, norm: Normalizer, *, precision: str = "fp32", batch_size: int = 1024
    ):
        check_inference_precision(precision)
        if batch_size < 1:
            raise UserError(f"batch_size must be >= 1, got {batch_size}")
        model.check_inputs = False  # checked here, in problem terms, before any compute
        self.problem, self.cfg, self.norm = problem, cfg, norm
        self.device = norm.device
        self.precision, self.batch_size = precision, batch_size
        self.net = InferenceNet(model, problem, norm).to(self.device).eval()

    @classmethod
    def from_run(cls, run: str | Path, *, device: str = "auto", precision: str = "fp32", batch_size: int = 1024) -> Predictor:
        """Load a finished run folder of `sidechannel train` (device: auto, cpu, cuda:0, ...)."""
        check_inference_precision(precision)
        run = finished_run(run)
        model, problem, cfg, norm = load_run(run, str(pick_device(device)))
        return cls(model, problem, cfg, norm, precision=precision, batch_size=batch_size)

    @property
    def arch(self) -> str:
        return self.cfg.arch

    def check(self, main, side) -> tuple[np.ndarray, np.ndarray]:
        """Validate inputs against the problem; returns them as numpy arrays."""
        p = self.problem
        main, side = np.asarray(main), np.asarray(side)
        grid = ", ".join(map(str, p.grid_shape))
        if main.ndim != len(p.grid_shape) + 1 or main.shape[1:] != tuple(p.grid_shape):
            raise UserError(f"{p.id}: main must be occupancy grids of shape (n, {grid}), got shape {main.shape}")
        if side.ndim != 2 or side.shape[1] != p.side_dim:
            raise UserError(f"{p.id}: side must be side-channel vectors of shape (n, {p.side_dim}), got shape {side.shape}")
        if len(main) != len(side):
            raise UserError(f"{p.id}: {len(main)} grids but {len(side)} side vectors")
        for name, a in (("main", main), ("side", side)):
            if not (a.dtype == bool or np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
                raise UserError(f"{p.id}: {name} must hold numbers, got dtype {a.dtype}")
        if not np.isfinite(side).all():
            raise UserError(f"{p.id}: side holds NaN or inf")
        if main.dtype != bool and not ((main == 0) | (main == 1)).all():
            raise UserError(f"{p.id}: main must hold occupancy 0 (free) or 1 (occupied); it holds other values (or NaN)")
        return main, side

    def _autocast(self):
        return autocast(self.precision, self.device)

    @torch.no_grad()
    def outputs(self, main, side) -> np.ndarray:
        """The InferenceNet's outputs as float32: (n, C) probabilities or (n,) values."""
        main, side = self.check(main, side)
        n = len(main)
        shape = (n, self.problem.out_dim) if self.problem.task.classification else (n,)
        out = np.empty(shape, dtype=np.float32)
        with self._autocast():
            for start in range(0, n, self.batch_size):
                stop = min(start + self.batch_size, n)
                # np.require: a writable C-ordered block (a broadcast grid is copied here, per batch).
                m = torch.as_tensor(np.require(main[start:stop], requirements="CW"), device=self.device).float()
                s = torch.as_tensor(np.require(side[start:stop], requirements="CW"), device=self.device).float()
                out[start:stop] = self.net(m, s).float().cpu().numpy()
        return out

    def __call__(self, main, side) -> Prediction:
        """Predictions for main (n, *grid) and side (n, d) in problem units."""
        out = self.outputs(main, side)
        if not self.problem.task.classification:
            return Prediction(out, None)
        return Prediction(out.argmax(axis=1).astype(np.int64), out)
