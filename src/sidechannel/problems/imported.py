"""A problem that is the user's own data: grids, side vectors and targets imported from
NumPy arrays (beyond the paper, which only studied its own generated problems).

An imported problem is data, like every other problem, but it has no generator: its
description (grid shape, side size, task, number of classes or target range, side-channel
range, network) is written into the dataset file by `sidechannel import` and read back
from there, so the file alone says what it holds and nothing needs registering.

| field        | meaning                                                                      |
|--------------|------------------------------------------------------------------------------|
| id           | the user's name for it (`--name`); letters, digits, `.`, `_`, `-`            |
| grid_shape   | (h, w) or (l, w, h): one example's occupancy grid, 0 = free, 1 = occupied    |
| side_dim     | entries of the side-channel vector                                           |
| task         | classification (labels 0..num_classes-1) or regression                      |
| num_classes  | classification: given (`--classes`) or measured (largest label + 1, >= 2)   |
| target_range | regression: given (`--target-range`) or measured (min and max of the data)  |
| side_low/high| per entry, given (`--side-range`) or measured; the trainer maps it to [-1, 1] |
| spec         | the network when `--spec` is not given: `default_spec(grid_shape)`          |
| measured     | which of num_classes, target_range, side_range were measured, not declared   |
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from sidechannel.errors import UserError
from sidechannel.problems.base import Batch, Problem
from sidechannel.tasks import TASKS, Task

KIND = "imported"  # the `kind` of a problem description in a dataset file
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def default_spec(grid_shape: tuple[int, ...]) -> str:
    """The network for a grid when none is given: the paper's 2D Block network
    (Table I, `C3/50-M2-C4/30-M2-F100-F100`) grown or shrunk to the grid.

    Rule: conv-pool stages `C3/k-M2` (50 kernels in the first, 30 after, as in that
    network) are added while the largest side of the feature map is above 8 cells and
    the smallest is at least 6 (so the next 3-wide kernel and 2x pool fit), at most four
    stages; then `F100-F100`. Why: every Table I network pools its grid down to a map of
    3 to 9 cells a side before the fully connected layers (20x20 to 3x3 in two stages,
    100x100 to 9x9 in three), which keeps the flattened features, and so the parameter
    count, small whatever the grid size. 20x20 gets `C3/50-M2-C3/30-M2-F100-F100` (a 3x3
    map, as the paper's), 100x100 four stages down to 4x4, 52x52x34 three down to 4x4x2;
    a grid whose smallest side is 3 to 5 gets one unpooled `C3/50`, a smaller one none."""
    sides = list(grid_shape)
    tokens = []
    while len(tokens) < 4 and min(sides) >= 6 and (not tokens or max(sides) > 8):
        tokens.append(f"C3/{50 if not tokens else 30}-M2")
        sides = [(s - 2) // 2 for s in sides]
    if not tokens and min(sides) >= 3:
        tokens.append("C3/50")
    return "-".join([*tokens, "F100-F100"])


# Keyword-only: the fields keep the base class's order of its class variables, where
# num_classes has a default before target_range has none.
@dataclass(frozen=True, kw_only=True)
class ImportedProblem(Problem):
    """The user's own data; see the module docstring for the fields."""

    id: str
    grid_shape: tuple[int, ...]
    side_dim: int
    task: Task  # its name (the description's) is turned into the Task
    target_range: tuple[float, float]
    side_low: tuple[float, ...]
    side_high: tuple[float, ...]
    spec: str
    num_classes: int = 0
    measured: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return "imported data"

    def __post_init__(self):
        if isinstance(self.task, str) and self.task in TASKS:  # the description's name -> the Task
            object.__setattr__(self, "task", TASKS[self.task])
        _check_description(self)

    def side_range(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.side_low, dtype=np.float32), np.asarray(self.side_high, dtype=np.float32)

    def generate(self, n: int, rng: np.random.Generator) -> Batch:
        raise UserError(f"problem {self.id} is imported data and has no generator; train on its dataset file (--data FILE)")

    def draw(self, ax, batch: Batch, i: int) -> None:
        """The grid (3D: occupied cells along the last axis, counted), the target in the
        title; nothing is known of what the side channel means, so it is printed."""
        grid = batch.main[i].sum(-1) if len(self.grid_shape) == 3 else batch.main[i]
        ax.imshow(grid.T, origin="lower", cmap="Greys", extent=(0, grid.shape[0], 0, grid.shape[1]))
        target = self.task.format_target(batch.target[i])
        side = ", ".join(f"{v:.3g}" for v in batch.side[i][:6]) + (", ..." if self.side_dim > 6 else "")
        ax.set_title(f"{target}\nside ({side})", fontsize=9)

    def params(self) -> dict:
        """No generator parameters: the description lives in `describe()`."""
        return {}

    def describe(self) -> dict[str, Any]:
        """The description as plain data (the `problem` attribute of its dataset file)."""
        return {
            "kind": KIND,
            "id": self.id,
            "grid_shape": list(self.grid_shape),
            "side_dim": self.side_dim,
            "task": self.task.name,
            "num_classes": self.num_classes,
            "target_range": list(self.target_range),
            "side_range": [list(self.side_low), list(self.side_high)],
            "spec": self.spec,
            "measured": list(self.measured),
        }

    @classmethod
    def from_description(cls, desc: Any) -> ImportedProblem:
        """Rebuild from `describe()`'s output; a malformed one is a UserError."""
        keys = ("id", "grid_shape", "side_dim", "task", "num_classes", "target_range", "side_range", "spec")
        if not isinstance(desc, dict) or desc.get("kind") != KIND or any(k not in desc for k in keys):
            raise UserError(f"the problem description must be a JSON object with kind={KIND!r} and keys {', '.join(keys)}")
        try:
            low, high = desc["side_range"]
            return cls(
                id=desc["id"],
                grid_shape=tuple(desc["grid_shape"]),
                side_dim=desc["side_dim"],
                task=desc["task"],
                num_classes=desc["num_classes"],
                target_range=tuple(desc["target_range"]),
                side_low=tuple(low),
                side_high=tuple(high),
                spec=desc["spec"],
                measured=tuple(desc.get("measured", ())),
            )
        except (TypeError, ValueError) as err:
            if isinstance(err, UserError):
                raise
            raise UserError(f"malformed problem description ({err})") from None


def _check_description(p: ImportedProblem) -> None:
    def bad(what: str) -> UserError:
        return UserError(f"problem description of {p.id!r}: {what}")

    if not isinstance(p.id, str) or not _NAME.fullmatch(p.id):
        raise bad("the name must start with a letter or digit and hold only letters, digits, '.', '_' and '-'")
    if len(p.grid_shape) not in (2, 3) or not all(isinstance(s, int) and s >= 1 for s in p.grid_shape):
        raise bad(f"grid_shape {p.grid_shape} must be 2 or 3 positive integers")
    if not isinstance(p.side_dim, int) or p.side_dim < 1:
        raise bad(f"side_dim {p.side_dim!r} must be a positive integer")
    if not isinstance(p.task, Task):
        raise bad(f"task {p.task!r} must be classification or regression")
    if p.task.classification and (not isinstance(p.num_classes, int) or p.num_classes < 2):
        raise bad(f"num_classes {p.num_classes!r} must be an integer >= 2")
    lo, hi = _floats(p.target_range, 2, "target_range", bad)
    if not lo < hi:
        raise bad(f"target_range [{lo:g}, {hi:g}] must have low < high")
    low = _floats(p.side_low, p.side_dim, "side_range low", bad)
    high = _floats(p.side_high, p.side_dim, "side_range high", bad)
    if any(a > b for a, b in zip(low, high)):
        raise bad("side_range has an entry with low > high")
    if not isinstance(p.spec, str) or not p.spec:
        raise bad("spec must be a layer string such as C3/50-M2-F100")


def _floats(values, n: int, what: str, bad) -> tuple[float, ...]:
    if len(values) != n or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
        raise bad(f"{what} must be {n} finite numbers, got {list(values)}")
    return tuple(float(v) for v in values)


# --- from arrays -----------------------------------------------------------------------


def _first(mask: np.ndarray) -> int:
    """Row of the first True in a boolean array of shape (n, ...)."""
    return int(np.argmax(mask.reshape(len(mask), -1).any(axis=1)))


def _range_arg(text: str, what: str) -> tuple[float, float]:
    parts = text.replace(":", ",").split(",")
    try:
        lo, hi = (float(v) for v in parts)
    except ValueError:
        raise UserError(f"{what} {text!r} must be two numbers LOW,HIGH, e.g. 0,20") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise UserError(f"{what} {text!r} must be finite with LOW < HIGH")
    return lo, hi


def from_arrays(
    main: np.ndarray,
    side: np.ndarray,
    target: np.ndarray,
    *,
    task: str,
    name: str,
    classes: int | None = None,
    target_range: str | None = None,
    side_range: list[str] | None = None,
    spec: str | None = None,
) -> tuple[ImportedProblem, Batch]:
    """Check the user's arrays and describe them: (problem, batch in the dataset dtypes).

    main: (n, h, w) or (n, l, w, h), 0/1 of an integer or bool dtype; side: (n, d) or
    (n,) numbers; target: (n,) (or (n, 1)) labels or values. Ranges are strings
    "LOW,HIGH"; `side_range` holds one for every entry or one per entry. Every problem
    with the arrays is a one-line UserError naming the array, and a row where it shows."""
    if task not in TASKS:
        raise UserError(f"task {task!r} must be classification or regression")
    task = TASKS[task]
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise UserError(f"name {name!r} must start with a letter or digit and hold only letters, digits, '.', '_' and '-'")
    arrays = {"main": np.asarray(main), "side": np.asarray(side), "target": np.asarray(target)}
    for key, a in arrays.items():
        if a.ndim == 0 or a.shape[0] == 0:
            raise UserError(f"{key} is empty (shape {a.shape}); every array needs one row per example")
        if a.dtype.kind not in "biuf":
            raise UserError(f"{key} has dtype {a.dtype}; expected numbers")
    n = {key: a.shape[0] for key, a in arrays.items()}
    if len(set(n.values())) > 1:
        raise UserError(f"main has {n['main']} rows, side {n['side']}, target {n['target']}; every array needs one row per example")
    main, side, target = arrays["main"], arrays["side"], arrays["target"]

    if main.ndim not in (3, 4):
        raise UserError(f"main has shape {main.shape}; expected (n, h, w) or (n, l, w, h) occupancy grids")
    if main.dtype.kind == "f":
        raise UserError(f"main is {main.dtype}; grids are 0/1 of an integer or bool dtype (e.g. (grid > 0.5).astype(np.uint8))")
    if main.dtype.kind != "b":
        off = (main != 0) & (main != 1)
        if off.any():
            row = _first(off)
            raise UserError(f"main is not 0/1: row {row} holds {main[row][off[row]].flat[0]}; grids are 0 = free, 1 = occupied")
    grid = main.astype(np.uint8, copy=False)

    if side.ndim == 1:
        side = side[:, None]
    if side.ndim != 2 or side.shape[1] == 0:
        raise UserError(f"side has shape {arrays['side'].shape}; expected (n, d) with d >= 1")
    side = side.astype(np.float32)
    bad = ~np.isfinite(side)
    if bad.any():
        row = _first(bad)
        raise UserError(f"side holds {side[row][bad[row]][0]} at row {row}; side values must be finite")

    if target.ndim == 2 and target.shape[1] == 1:
        target = target[:, 0]
    if target.ndim != 1:
        raise UserError(f"target has shape {arrays['target'].shape}; expected (n,), one label or value per example")
    if target.dtype.kind == "f":
        bad = ~np.isfinite(target)
        if bad.any():
            row = int(np.argmax(bad))
            raise UserError(f"target holds {target[row]} at row {row}; targets must be finite")

    measured = []
    if side_range:
        if len(side_range) not in (1, side.shape[1]):
            raise UserError(
                f"--side-range is given {len(side_range)} times; give it once (every entry) or {side.shape[1]} times (one per entry)"
            )
        ranges = [_range_arg(t, "--side-range") for t in side_range] * (side.shape[1] if len(side_range) == 1 else 1)
        low, high = (np.array(r, dtype=np.float32) for r in zip(*ranges))
        out = (side < low) | (side > high)
        if out.any():
            row = _first(out)
            col = int(np.argmax(out[row]))
            raise UserError(f"side[{row}, {col}] = {side[row, col]:g} is outside the declared --side-range [{low[col]:g}, {high[col]:g}]")
    else:
        low, high = side.min(axis=0), side.max(axis=0)
        measured.append("side_range")

    if task.classification:
        if target.dtype.kind == "f":
            frac = target != np.round(target)
            if frac.any():
                row = int(np.argmax(frac))
                raise UserError(f"target[{row}] = {target[row]:g} is not an integer; classification labels are 0, 1, 2, ...")
        labels = target.astype(np.int64)
        if labels.min() < 0:
            row = int(np.argmax(labels < 0))
            raise UserError(f"target[{row}] = {labels[row]} is negative; classification labels are 0, 1, 2, ...")
        if target_range is not None:
            raise UserError("--target-range is for regression; for classification give --classes")
        if classes is None:
            classes = max(2, int(labels.max()) + 1)
            measured.append("num_classes")
        elif classes < 2:
            raise UserError(f"--classes {classes} must be at least 2")
        elif labels.max() >= classes:
            row = int(np.argmax(labels >= classes))
            raise UserError(f"target[{row}] = {labels[row]} is out of range for --classes {classes} (labels 0 to {classes - 1})")
        t_range, target = (0.0, float(classes - 1)), labels
    else:
        if classes is not None:
            raise UserError("--classes is for classification; for regression give --target-range")
        values = target.astype(np.float32)
        if target_range is not None:
            t_range = _range_arg(target_range, "--target-range")
            out = (values < t_range[0]) | (values > t_range[1])
            if out.any():
                row = int(np.argmax(out))
                raise UserError(f"target[{row}] = {values[row]:g} is outside the declared --target-range [{t_range[0]:g}, {t_range[1]:g}]")
        else:
            t_range = (float(values.min()), float(values.max()))
            if t_range[0] == t_range[1]:
                raise UserError(f"target is {t_range[0]:g} in every row; a regression target must vary (or give --target-range)")
            measured.append("target_range")
        classes, target = 0, values

    problem = ImportedProblem(
        id=name,
        grid_shape=tuple(int(s) for s in grid.shape[1:]),
        side_dim=int(side.shape[1]),
        task=task,
        num_classes=int(classes),
        target_range=tuple(float(v) for v in t_range),
        side_low=tuple(float(v) for v in low),
        side_high=tuple(float(v) for v in high),
        spec=spec or default_spec(tuple(grid.shape[1:])),
        measured=tuple(measured),
    )
    return problem, Batch(grid, side, target)
