"""Every command-line option's allowed values, in one table: `OPTIONS` (beyond the paper).

One row per option, keyed by the option's parameter name (`batch_size` for `--batch-size`,
which is also TrainConfig's field of that name), or by (command, name) where a command
gives a name its own meaning: `generate --n` counts the examples of a file, `show --n` the
pictures of a figure; `models --side` is a size, `import --side` a file. `rule(command,
name)` takes the command's own row first, then the name's.

Who reads it:

- the command line (`sidechannel.cli`) checks every value typer parsed, of every option and
  argument of every command (the defaults too), against its row before the command runs: a
  value outside it is one line on stderr and exit status 2, before any work is done or any
  folder is made. A new option needs one row here and nothing else; an option without a
  row is a programming error that tests/cli/test_option_table.py finds.
- `TrainConfig.validate` checks each field against the row of its name, so that a
  config.json given with `--config`, a preset's budget and a Python caller meet the rules
  the command line does.

The kinds of row:

| row              | accepts                                                               |
|------------------|-----------------------------------------------------------------------|
| Count(low, high) | a whole number from low to high (not a bool)                          |
| Real(low, high)  | a finite number above low (from low with `closed=True`), up to high   |
| Text(max_chars)  | a text that is neither empty nor blank, of at most max_chars characters |
| Choice(values)   | one of the values                                                     |
| Flag()           | true or false                                                         |

A repeatable option's list (and a field's tuple) is checked item by item, a mapping
(`problem_params`) by its keys. The bounds are `sidechannel.limits`' (its docstring says
why each is where it is). What a row cannot know is checked where it is known, still
before any work: an error level of a classification problem is an error rate, at most 1
(`check_error_levels`, once the problem is known); a mini-batch is no larger than the
training set (`TrainConfig.validate` for a generated set, the trainer for a file's rows);
what a text names (a problem, a preset, a file, a list of seeds) is checked by the code
that reads it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sidechannel.errors import UserError
from sidechannel.limits import (
    MAX_BATCH,
    MAX_CHUNK,
    MAX_CLASSES,
    MAX_EPOCHS,
    MAX_EXAMPLES,
    MAX_JOBS,
    MAX_LR,
    MAX_NEIGHBORS,
    MAX_NODES,
    MAX_PICTURES,
    MAX_ROUNDS,
    MAX_SCENES,
    MAX_SECONDS,
    MAX_SIDE_DIM,
    MAX_SPEC_CHARS,
    MAX_STEPS,
    MAX_TEXT,
    MAX_THREADS,
    MAX_TOTAL_STEPS,
    MAX_TRIALS,
    MAX_VALUE,
    MAX_WEIGHT_DECAY,
    MAX_WORKERS,
    SEED_MAX,
    short,
)

PRECISIONS = ("auto", "fp32", "bf16", "fp16")  # sidechannel.precision says what each means
MEMORY_FORMATS = ("auto", "channels_last", "contiguous")
# The precisions a trained model predicts in (sidechannel.deploy.predict; export and plan go through it).
INFERENCE_PRECISIONS = ("fp32", "bf16")
SCHEDULES = ("constant", "cosine", "cosine-time")
TARGET_TRANSFORMS = ("linear", "sqrt", "log")
LOSSES = ("mse", "huber")
CLOCKS = ("wall", "cpu")


class Rule:
    """A row of the table: `refusal(value)` says what is wrong with one value (None if nothing)."""

    def refusal(self, value: Any) -> str | None:
        raise NotImplementedError

    def check(self, label: str, value: Any) -> None:
        """A UserError naming `label` (`--batch-size`, `batch_size`) if `value` is refused."""
        why = self.refusal(value)
        if why is not None:
            raise UserError(f"{label} {why}, got {_shown(value)}")


@dataclass(frozen=True)
class Count(Rule):
    low: int
    high: int
    shown: str = ""  # how the upper bound is written where its digits say less (2**63 - 1)

    def refusal(self, value: Any) -> str | None:
        if isinstance(value, int) and not isinstance(value, bool) and self.low <= value <= self.high:
            return None
        return f"must be a whole number >= {self.low:,} and <= {self.shown or f'{self.high:,}'}"


@dataclass(frozen=True)
class Real(Rule):
    low: float
    high: float
    closed: bool = False  # low itself is allowed

    def refusal(self, value: Any) -> str | None:
        # An int is finite, and math.isfinite of one past float's range raises: only a float is asked.
        number = (isinstance(value, int) and not isinstance(value, bool)) or (isinstance(value, float) and math.isfinite(value))
        if number and (self.low <= value if self.closed else self.low < value) and value <= self.high:
            return None
        return f"must be a finite number {'>=' if self.closed else '>'} {_number(self.low)} and <= {_number(self.high)}"


@dataclass(frozen=True)
class Text(Rule):
    max_chars: int = MAX_TEXT

    def refusal(self, value: Any) -> str | None:
        if not isinstance(value, str):
            return "must be text"
        if not value.strip():
            return "must not be empty"
        if len(value) > self.max_chars:
            return f"must be at most {self.max_chars:,} characters"
        return None


@dataclass(frozen=True)
class Choice(Rule):
    values: tuple[str, ...]

    def refusal(self, value: Any) -> str | None:
        return None if isinstance(value, str) and value in self.values else f"must be one of {', '.join(self.values)}"


@dataclass(frozen=True)
class Flag(Rule):
    def refusal(self, value: Any) -> str | None:
        return None if isinstance(value, bool) else "must be true or false"


_SEED = Count(0, SEED_MAX, "2**63 - 1")

OPTIONS: dict[str | tuple[str, str], Rule] = {
    # TrainConfig's fields, in its order (TrainConfig.validate reads these rows).
    "problem": Text(),
    "arch": Text(),
    "spec": Text(MAX_SPEC_CHARS),
    "data": Text(),
    "test_data": Text(),
    "train_size": Count(1, MAX_EXAMPLES),
    "val_size": Count(1, MAX_EXAMPLES),
    "test_size": Count(1, MAX_EXAMPLES),
    "problem_params": Text(),  # each key=value of --param; a config's keys
    "batch_size": Count(1, MAX_BATCH),
    "lr": Real(0, MAX_LR),
    "steps": Count(1, MAX_STEPS),
    "epochs": Real(0, MAX_EPOCHS),
    "time_limit": Real(0, MAX_SECONDS),
    "clock": Choice(CLOCKS),
    "eval_every": Count(1, MAX_STEPS),
    "eval_subset": Count(1, MAX_EXAMPLES),
    "smooth": Count(1, MAX_STEPS),
    "checkpoint_every": Count(1, MAX_STEPS),
    "seed": _SEED,
    "device": Text(),
    "precision": Choice(PRECISIONS),
    "memory_format": Choice(MEMORY_FORMATS),
    "online": Flag(),
    "augment": Flag(),
    "schedule": Choice(SCHEDULES),
    "warmup": Count(0, MAX_STEPS),
    "weight_decay": Real(0, MAX_WEIGHT_DECAY, closed=True),
    "target_transform": Choice(TARGET_TRANSFORMS),
    "loss": Choice(LOSSES),
    "huber_delta": Real(0, 1),
    # In the target's units for regression; a classification level is at most 1 (check_error_levels).
    "error_levels": Real(0, MAX_VALUE),
    "tensorboard": Flag(),
    # Names several commands share, each with one meaning.
    "out": Text(),
    "progress": Flag(),
    "run": Text(),
    "folder": Text(),
    "preset": Text(),
    "seeds": Text(),  # a list, parsed by experiments.launch.parse_seeds
    "jobs": Count(1, MAX_JOBS),
    "threads": Count(1, MAX_THREADS),
    "executor": Text(),
    "param": Text(),  # generate's and show's key=value
    # train
    "config": Text(),
    "resume": Flag(),
    # compare, reproduce and scaling take --jobs as text (experiments.launch.parse_jobs reads it)
    ("compare", "jobs"): Text(),
    ("reproduce", "jobs"): Text(),
    ("scaling", "jobs"): Text(),
    "problems": Text(),
    "add": Flag(),  # compare, reproduce, recipes: add runs to the comparison in --out
    ("reproduce", "table_only"): Flag(),  # reproduce: Table II over the comparisons in --out, no training
    # recipes and scaling
    "seconds": Real(0, MAX_SECONDS),
    "budgets": Text(),
    "reuse": Text(),  # scaling: a comparison folder whose runs stand for one budget
    # tune
    "trials": Count(1, MAX_TRIALS),
    "total_steps": Count(1, MAX_TOTAL_STEPS),
    "start_from": Text(),
    "timeout": Real(0, MAX_SECONDS),
    "storage": Text(),
    "study": Text(),
    "space": Text(),
    "pruner": Text(),
    # generate, show, import
    ("generate", "n"): Count(1, MAX_EXAMPLES),
    "workers": Count(1, MAX_WORKERS),
    "chunk": Count(1, MAX_CHUNK),
    ("show", "n"): Count(1, MAX_PICTURES),
    "name": Text(),
    "task": Text(),
    ("import", "main"): Text(),
    ("import", "side"): Text(),
    "target": Text(),
    "npz": Text(),
    "classes": Count(2, MAX_CLASSES),
    "target_range": Text(),
    "side_range": Text(),
    # models
    ("models", "main"): Text(),
    ("models", "side"): Count(1, MAX_SIDE_DIM),
    "out_dim": Count(1, MAX_CLASSES),
    "json_out": Text(),
    # predict, evaluate, export, plan: a trained model predicts in fp32 or bf16
    ("predict", "precision"): Choice(INFERENCE_PRECISIONS),
    ("evaluate", "precision"): Choice(INFERENCE_PRECISIONS),
    ("plan", "precision"): Choice(INFERENCE_PRECISIONS),
    "all_rows": Flag(),
    "fmt": Text(),
    "scenes": Count(1, MAX_SCENES),
    "nodes": Count(1, MAX_NODES),
    "neighbors": Count(1, MAX_NEIGHBORS),
    "rounds": Count(1, MAX_ROUNDS),
    "picture": Text(),
    # plot
    ("plot maps", "n"): Count(1, MAX_PICTURES),
}


def rule(command: str | None, name: str) -> Rule:
    """The row of option `name` of `command` (`"plot maps"`; None for TrainConfig's fields):
    the command's own row, else the name's. A missing row is a programming error."""
    if (command, name) in OPTIONS:
        return OPTIONS[(command, name)]
    if name in OPTIONS:
        return OPTIONS[name]
    raise LookupError(f"option {name!r} of {command or 'TrainConfig'!r} has no row in sidechannel.options.OPTIONS; add one")


def check_option(command: str | None, name: str, label: str, value: Any) -> None:
    """Check `value` of option `name` (None: not given) against its row; a UserError naming
    `label` for the first item refused (a list's items, a mapping's keys)."""
    if value is None:
        return
    found = rule(command, name)
    items = value.keys() if isinstance(value, Mapping) else value if isinstance(value, (list, tuple)) else (value,)
    for item in items:
        found.check(label, item)


def check_error_levels(levels: tuple[float, ...] | list[float], classification: bool, label: str = "error_levels") -> None:
    """A classification problem's error level is an error rate, at most 1 (the table's row
    has checked that each is a finite number > 0)."""
    above = [v for v in levels if classification and v > 1]
    if above:
        raise UserError(
            f"{label} {_number(above[0])} is above 1: a classification problem's error level is an error rate from 0 to 1 (0.1 is 10%)"
        )


def _number(x: float) -> str:
    """A bound or level for a message: 10, 1,000,000,000 or 1.7e+38."""
    return f"{int(x):,}" if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _shown(value: Any) -> str:
    """A refused value for a one-line message, never a megabyte of it."""
    if isinstance(value, bool) or isinstance(value, float):
        return repr(value)
    if isinstance(value, int):  # str() of an int past 4,300 digits raises: say its size instead
        return str(value) if abs(value) < 10**20 else f"a number of about {value.bit_length() * 0.30103:,.0f} digits"
    if isinstance(value, str):
        return short(value)
    text = repr(value)
    return text if len(text) <= 60 else f"{type(value).__name__} {text[:40]}..."
