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
and switched off. Grids have no channel axis here, as in arrays, dataset files and the
exported files: (n, h, w) or (n, l, w, h); only the torch module inside takes
(B, 1, *grid) (docs/guides/using-a-model.md, "Shapes").

A run knows its data: `rows_to_use` tells whether a dataset file is the one the run
trained on (by the SHA-256 that source.json records) and which of its rows the run held
out, so that `evaluate` and `predict` on that file use the held-out rows unless asked
for all of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sidechannel.config import TrainConfig
from sidechannel.data import fingerprint
from sidechannel.errors import UserError
from sidechannel.normalize import Normalizer, network_to_target
from sidechannel.precision import autocast, check_inference_precision, pick_device
from sidechannel.problems import Problem
from sidechannel.runs import finished_run, load_run, read_source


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
        self.t_low, self.t_scale, self.transform = float(norm.t_low), float(norm.t_scale), norm.transform

    def forward(self, main: torch.Tensor, side: torch.Tensor) -> torch.Tensor:
        x = main.float().unsqueeze(1)  # (B, 1, *grid)
        s = (side.float() - self.side_low) * self.side_scale - 1  # (B, d) in [-1, 1]
        out = self.model(x, s).float()
        if self.regression:
            return network_to_target(out[:, 0], self.t_low, self.t_scale, self.transform)  # (B,)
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
    out = pred(main, side)      # main (n, *grid) 0/1 (no channel axis), side (n, d)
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
            # The torch module's layout, (n, 1, *grid), or channel last: say which index drops it.
            fix = {(1, *p.grid_shape): "main[:, 0]", (*p.grid_shape, 1): "main[..., 0]"}.get(main.shape[1:])
            hint = f" with a channel axis; grids have none here (only the torch module takes (B, 1, *grid)): give {fix}" if fix else ""
            raise UserError(f"{p.id}: main must be occupancy grids of shape (n, {grid}), got shape {main.shape}{hint}")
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


@dataclass(frozen=True)
class RowChoice:
    """The rows of a dataset file that `evaluate` and `predict` use (`rows_to_use`).

    rows: the rows used, a contiguous range of the file's; parts: for the run's training
    file, its rows by their use in training ("training", "validation", "test"), else
    empty; note: one line saying what the file is to the run, or None for any other file."""

    rows: range
    parts: dict[str, range]
    note: str | None


def run_file(run: str | Path, path: str | Path) -> str | None:
    """Which of the run's dataset files `path` is, by content: "data" (the file it trained
    on), "test_data" (its test file) or None. Compared with what the run's source.json
    records, the size first, so that only a file of the recorded size is hashed; None
    for a run on generated data (or one trained before runs kept a source)."""
    source = read_source(Path(run)) or {}
    size = Path(path).stat().st_size
    digest = None
    for key in ("data", "test_data"):
        recorded = source.get(key)
        if recorded and recorded.get("bytes") == size:
            digest = digest or fingerprint(path)["sha256"]
            if digest == recorded.get("sha256"):
                return key
    return None


def rows_to_use(run: str | Path, cfg: TrainConfig, path: str | Path, n: int, *, all_rows: bool = False) -> RowChoice:
    """The rows of the dataset file `path` (n rows) to evaluate or predict for the run.

    On the file the run trained on (the same SHA-256 as its source.json records, under
    any name): its held-out rows, validation and test, the rows it did not train on,
    unless `all_rows`; the note says so. On its test file, or any other file: every row."""
    role = run_file(run, path)
    if role != "data":
        note = (
            f"{path} is the test file of the run in {run} (its sha256 is the one the run records): every row is held out" if role else None
        )
        return RowChoice(range(n), {}, note)
    parts = cfg.file_parts(n)
    held = range(parts["training"].stop, n)
    sizes = ", ".join(f"{name} {len(r):,}" for name, r in parts.items() if name != "training")
    same = f"{path} is the file the run in {run} trained on (its sha256 is the one the run records)"
    if all_rows:
        note = f"{same}: all {n:,} rows as asked (--all-rows), the {len(parts['training']):,} it trained on included"
        return RowChoice(range(n), parts, note)
    note = (
        f"{same}: its {len(held):,} held-out rows {held.start:,} to {held.stop - 1:,} ({sizes}), "
        f"not the {len(parts['training']):,} it trained on; --all-rows for every row"
    )
    return RowChoice(held, parts, note)
