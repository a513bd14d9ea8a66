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
| spec         | the network when `--spec` is not given: `sidechannel.models.default_spec`   |
| measured     | which of num_classes, target_range, side_range were measured, not declared   |

Every field is checked, in type and range, when a description is built or read back
from a file, before anything is trained: the name at most 64 characters; a grid side
at most 65,536 cells and a grid at most 2^24 cells; side_dim at most 65,536; classes 2
to 65,536; every number finite and within ±1.7e38 (so it fits a float32 and a range's
width does too); the spec a string of at most 1,000 characters whose numbers are at
most 1,000,000 (the bounds of `sidechannel.limits`). A value outside them is a one-line
`UserError` naming the field.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from sidechannel import limits
from sidechannel.errors import UserError
from sidechannel.limits import digits, short
from sidechannel.problems.base import Batch, Problem, list_problems
from sidechannel.tasks import TASKS, Task

KIND = "imported"  # the `kind` of a problem description in a dataset file
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
_MEASURABLE = ("num_classes", "target_range", "side_range")
_SPEC_NUMBER = re.compile(r"\d+")


def check_name(name: object, what: str = "name") -> str:
    """`name` if it may name an imported problem: letters, digits, `.`, `_`, `-`, a letter
    or digit first, at most MAX_NAME (64) characters; else a one-line UserError."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        shown = short(name) if isinstance(name, str) else repr(name)[:40]
        raise UserError(f"{what} {shown} must start with a letter or digit and hold only letters, digits, '.', '_' and '-'")
    if len(name) > limits.MAX_NAME:
        raise UserError(f"{what} {short(name)} is longer than {limits.MAX_NAME} characters (sidechannel.limits.MAX_NAME)")
    return name


def registered_like(name: str) -> str | None:
    """The registered problem id that `name` would be mistaken for, ignoring letter case:
    the id itself, or its family without the version (`2d-block` for `2d-block-v1`, also
    matching `2D-Block-v7`); None if there is none."""
    low = name.lower()
    family = low.rsplit("-v", 1)[0]
    for pid in list_problems():
        if low == pid.lower() or family == pid.lower().rsplit("-v", 1)[0]:
            return pid
    return None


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
        """Rebuild from `describe()`'s output (parsed JSON); a malformed one, in any field's
        type or range, is a one-line UserError."""
        keys = ("id", "grid_shape", "side_dim", "task", "num_classes", "target_range", "side_range", "spec")
        if not isinstance(desc, dict) or desc.get("kind") != KIND or any(k not in desc for k in keys):
            raise UserError(f"the problem description must be a JSON object with kind={KIND!r} and keys {', '.join(keys)}")
        name = check_name(desc["id"], "the name of the problem description")
        taken = registered_like(name)
        if taken is not None:  # its runs would be read as the registered problem's (paper cells and all)
            raise UserError(f"the problem description's name {name!r} is the registered problem {taken}'s (ignoring case)")
        for key in ("grid_shape", "target_range", "side_range", "measured"):
            if not isinstance(desc.get(key, []), list):
                raise UserError(f"problem description of {name!r}: {key} must be a JSON list, got {_shown(desc[key])}")
        side_range = desc["side_range"]
        if len(side_range) != 2 or not all(isinstance(r, list) for r in side_range):
            raise UserError(f"problem description of {name!r}: side_range must be two lists [[low, ...], [high, ...]]")
        task = desc["task"]
        if not isinstance(task, str) or task not in TASKS:
            raise UserError(f"problem description of {name!r}: task {_shown(task)} must be classification or regression")
        return cls(
            id=name,
            grid_shape=tuple(desc["grid_shape"]),
            side_dim=desc["side_dim"],
            task=task,
            num_classes=desc["num_classes"],
            target_range=tuple(desc["target_range"]),
            side_low=tuple(side_range[0]),
            side_high=tuple(side_range[1]),
            spec=desc["spec"],
            measured=tuple(desc.get("measured", [])),
        )


def _check_description(p: ImportedProblem) -> None:
    """Every field in type and range (module docstring); one UserError naming the first bad one."""
    check_name(p.id, "the name of the problem description")

    def bad(what: str) -> UserError:
        return UserError(f"problem description of {p.id!r}: {what}")

    if not isinstance(p.grid_shape, tuple) or len(p.grid_shape) not in (2, 3) or not all(_is_int(s) and s >= 1 for s in p.grid_shape):
        raise bad(f"grid_shape {_shown(p.grid_shape)} must be 2 or 3 positive integers")
    if max(p.grid_shape) > limits.MAX_GRID_SIDE or math.prod(p.grid_shape) > limits.MAX_GRID_CELLS:
        raise bad(
            f"grid_shape {_shown(p.grid_shape)} is larger than sidechannel allows: at most {limits.MAX_GRID_SIDE:,} cells a side "
            f"and {limits.MAX_GRID_CELLS:,} cells in all (sidechannel.limits.MAX_GRID_SIDE, MAX_GRID_CELLS)"
        )
    if not _is_int(p.side_dim) or not 1 <= p.side_dim <= limits.MAX_SIDE_DIM:
        raise bad(f"side_dim {_shown(p.side_dim)} must be an integer from 1 to {limits.MAX_SIDE_DIM:,} (sidechannel.limits.MAX_SIDE_DIM)")
    if not isinstance(p.task, Task):
        raise bad(f"task {_shown(p.task)} must be classification or regression")
    if not _is_int(p.num_classes):
        raise bad(f"num_classes {_shown(p.num_classes)} must be an integer")
    if p.task.classification and not 2 <= p.num_classes <= limits.MAX_CLASSES:
        raise bad(f"num_classes {p.num_classes:,} must be from 2 to {limits.MAX_CLASSES:,} (sidechannel.limits.MAX_CLASSES)")
    lo, hi = _floats(p.target_range, 2, "target_range", bad)
    if not lo < hi:
        raise bad(f"target_range [{lo:g}, {hi:g}] must have low < high")
    low = _floats(p.side_low, p.side_dim, "side_range low", bad)
    high = _floats(p.side_high, p.side_dim, "side_range high", bad)
    if any(a > b for a, b in zip(low, high)):
        raise bad("side_range has an entry with low > high")
    if not isinstance(p.spec, str) or not p.spec.strip():
        raise bad("spec must be a layer string such as C3/50-M2-F100")
    if len(p.spec) > limits.MAX_SPEC_CHARS:
        raise bad(f"spec {short(p.spec)} is longer than {limits.MAX_SPEC_CHARS:,} characters (sidechannel.limits.MAX_SPEC_CHARS)")
    big = next((m for m in _SPEC_NUMBER.findall(p.spec) if len(m.lstrip("0")) > 7 or int(m) > limits.MAX_LAYER_SIZE), None)
    if big is not None:
        raise bad(f"spec {short(p.spec)} has a size {digits(big)} above {limits.MAX_LAYER_SIZE:,} (sidechannel.limits.MAX_LAYER_SIZE)")
    if not isinstance(p.measured, tuple) or not all(isinstance(m, str) and m in _MEASURABLE for m in p.measured):
        raise bad(f"measured {_shown(p.measured)} must list some of {', '.join(_MEASURABLE)}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _shown(value) -> str:
    """A value of a description for a message: its repr, cut to 60 characters."""
    text = repr(value) if not isinstance(value, int) or abs(value) < 10**30 else f"an integer of {len(str(abs(value))):,} digits"
    return text if len(text) <= 60 else text[:60] + "..."


def _floats(values, n: int, what: str, bad) -> tuple[float, ...]:
    if not isinstance(values, (tuple, list)) or len(values) != n or not all(_is_number(v) for v in values):
        raise bad(f"{what} must be {n:,} numbers, got {_shown(values)}")
    try:
        out = tuple(float(v) for v in values)
    except OverflowError:  # an integer beyond any float
        out = (math.inf,)
    if not all(math.isfinite(v) and abs(v) <= limits.MAX_VALUE for v in out):
        raise bad(f"{what} must be {n:,} finite numbers within ±{limits.MAX_VALUE:g} (sidechannel.limits.MAX_VALUE), got {_shown(values)}")
    return out


# --- from arrays -----------------------------------------------------------------------


def _first(mask: np.ndarray) -> int:
    """Row of the first True in a boolean array of shape (n, ...)."""
    return int(np.argmax(mask.reshape(len(mask), -1).any(axis=1)))


def _range_arg(text: str, what: str) -> tuple[float, float]:
    parts = text.replace(":", ",").split(",")
    try:
        lo, hi = (float(v) for v in parts)
    except ValueError:
        raise UserError(f"{what} {short(text)} must be two numbers LOW,HIGH, e.g. 0,20") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise UserError(f"{what} {short(text)} must be finite with LOW < HIGH")
    if max(abs(lo), abs(hi)) > limits.MAX_VALUE:
        raise UserError(
            f"{what} {short(text)} must lie within ±{limits.MAX_VALUE:g} (sidechannel.limits.MAX_VALUE: a float32, and its width too)"
        )
    return lo, hi


def _value(v) -> str:
    """One array entry for a message: 12, 0.5, 1e+300."""
    return f"{v:g}" if isinstance(v, (float, np.floating)) else str(v)


def _too_big(values: np.ndarray, what: str) -> None:
    """Refuse float values beyond ±MAX_VALUE (they become inf as float32)."""
    if values.dtype.kind == "f" and values.dtype.itemsize > 4:
        big = np.abs(values) > limits.MAX_VALUE
        if big.any():
            index = np.unravel_index(int(np.argmax(big)), values.shape)
            where = f"[{', '.join(map(str, index))}]"
            raise UserError(
                f"{what}{where} = {_value(values[index])} is beyond ±{limits.MAX_VALUE:g} (sidechannel.limits.MAX_VALUE); "
                "values must fit a float32"
            )


def refuse_channel_axis(shape: tuple[int, ...], what: str = "main") -> None:
    """Refuse an array of grids with a channel axis of size 1: (n, 1, h, w) or
    (n, 1, l, w, h) as torch lays out the module's input, or (n, h, w, 1) channel last.

    Grids have no channel axis anywhere but inside the torch module (the one shape
    convention, docs/guides/using-a-model.md). Read as a grid axis, the 1 would make a 3D
    grid of one layer, on which no convolution fits: (n, 1, 16, 16) would train a fully
    connected network on 1x16x16 "3D" grids. Refused with the fix, never reshaped
    silently: a 3D grid with a side of 1 is a 2D grid, and saying so costs one index."""
    if len(shape) in (4, 5) and shape[1] == 1:
        fix, grid = f"{what}[:, 0]", shape[2:]
    elif len(shape) == 4 and shape[-1] == 1:
        fix, grid = f"{what}[..., 0]", shape[1:-1]
    else:
        return
    raise UserError(
        f"{what} has shape {tuple(shape)}, with an axis of size 1 where a channel axis would be; grids have none "
        f"(only the torch module's input is (B, 1, *grid)): give {fix}, grids of shape (n, {', '.join(map(str, grid))})"
    )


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

    main: (n, h, w) or (n, l, w, h), 0/1 of an integer or bool dtype, with no channel
    axis (`refuse_channel_axis` refuses one of size 1); side: (n, d) or (n,) numbers;
    target: (n,) (or (n, 1)) labels or values. Ranges are strings "LOW,HIGH";
    `side_range` holds one for every entry or one per entry. Without `spec` the network
    is `sidechannel.models.default_spec` of the grid (imported here on use: the models
    package loads torch, which `generate` and `show` never need). Every problem with the
    arrays is a one-line UserError naming the array, and a row where it shows;
    the sizes are bounded by `sidechannel.limits` (module docstring)."""
    if task not in TASKS:
        raise UserError(f"task {short(str(task))} must be classification or regression")
    task = TASKS[task]
    check_name(name)
    if classes is not None and (not _is_int(classes) or not 2 <= classes <= limits.MAX_CLASSES):
        raise UserError(f"--classes {_shown(classes)} must be from 2 to {limits.MAX_CLASSES:,} (sidechannel.limits.MAX_CLASSES)")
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

    refuse_channel_axis(main.shape)
    if main.ndim not in (3, 4):
        raise UserError(f"main has shape {main.shape}; expected (n, h, w) or (n, l, w, h) occupancy grids")
    if max(main.shape[1:]) > limits.MAX_GRID_SIDE or math.prod(main.shape[1:]) > limits.MAX_GRID_CELLS:
        raise UserError(
            f"main has grids of {'x'.join(map(str, main.shape[1:]))} cells; sidechannel takes at most {limits.MAX_GRID_SIDE:,} "
            f"a side and {limits.MAX_GRID_CELLS:,} in all (sidechannel.limits.MAX_GRID_SIDE, MAX_GRID_CELLS)"
        )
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
    if side.shape[1] > limits.MAX_SIDE_DIM:
        raise UserError(
            f"side has {side.shape[1]:,} entries a row; sidechannel takes at most {limits.MAX_SIDE_DIM:,} (sidechannel.limits.MAX_SIDE_DIM)"
        )
    if side.dtype.kind == "f":
        bad = ~np.isfinite(side)
        if bad.any():
            row = _first(bad)
            raise UserError(f"side holds {side[row][bad[row]][0]} at row {row}; side values must be finite")
        _too_big(side, "side")
    side = side.astype(np.float32)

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
        if target.min() < 0:
            row = int(np.argmax(target < 0))
            raise UserError(f"target[{row}] = {_value(target[row])} is negative; classification labels are 0, 1, 2, ...")
        if target_range is not None:
            raise UserError("--target-range is for regression; for classification give --classes")
        # Compared in the array's own dtype, before the cast to int64 that a label of 1e300
        # (or above 2^63 in a uint64) would overflow.
        if classes is not None and target.max() >= classes:
            row = int(np.argmax(target >= classes))
            raise UserError(f"target[{row}] = {_value(target[row])} is out of range for --classes {classes} (labels 0 to {classes - 1})")
        if target.max() >= limits.MAX_CLASSES:
            row = int(np.argmax(target >= limits.MAX_CLASSES))
            raise UserError(
                f"target[{row}] = {_value(target[row])} is above the largest label sidechannel takes, {limits.MAX_CLASSES - 1:,} "
                f"(sidechannel.limits.MAX_CLASSES, {limits.MAX_CLASSES:,} classes)"
            )
        labels = target.astype(np.int64)
        if classes is None:
            classes = max(2, int(labels.max()) + 1)
            measured.append("num_classes")
        t_range, target = (0.0, float(classes - 1)), labels
    else:
        if classes is not None:
            raise UserError("--classes is for classification; for regression give --target-range")
        _too_big(target, "target")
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

    if not spec:
        from sidechannel.models.spec import default_spec

        spec = default_spec(tuple(grid.shape[1:]))  # a grid with a side below 3 is refused there
    problem = ImportedProblem(
        id=name,
        grid_shape=tuple(int(s) for s in grid.shape[1:]),
        side_dim=int(side.shape[1]),
        task=task,
        num_classes=int(classes),
        target_range=tuple(float(v) for v in t_range),
        side_low=tuple(float(v) for v in low),
        side_high=tuple(float(v) for v in high),
        spec=spec,
        measured=tuple(measured),
    )
    return problem, Batch(grid, side, target)


def __getattr__(name: str):
    # `default_spec` lived here until 0.3; it is the models' now (build_model's default
    # too). Looked up on use: the models package imports torch, which `generate` and
    # `show`, reaching this module through the data files, never need.
    if name == "default_spec":
        from sidechannel.models.spec import default_spec

        return default_spec
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
