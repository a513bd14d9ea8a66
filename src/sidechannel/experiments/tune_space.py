"""The search space of a tuning study (`sidechannel.experiments.tune`): the fusion
families with their options, and the training settings, each a fixed value, a list of
choices or a range. A space file is TOML, in the form `default_space_dict` returns:

    [arch.activation]            a family the study may pick, with its options' dimensions
    hidden = {low = 10, high = 2000, log = true}
    depth = [1, 2, 3]
    [arch.kernel]                a family whose options keep their defaults
    [train]                      TrainConfig fields (TRAIN_FIELDS)
    lr = {low = 1e-4, high = 3e-3, log = true}
    batch_size = [50, 100, 200]

Every family, option and value is checked by `parse_space` before any trial. The
architectures a study queues before it samples (`--start-from`) are `start_archs`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sidechannel.config import TrainConfig
from sidechannel.errors import UserError
from sidechannel.experiments.compare import default_archs
from sidechannel.experiments.presets import Preset
from sidechannel.models import list_models, model_options, parse_arch

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

TRAIN_FIELDS = ("lr", "batch_size", "weight_decay", "online", "augment", "schedule", "warmup", "precision", "epochs")


@dataclass(frozen=True)
class Param:
    """One dimension: a fixed value, a list of choices, or a range (int or float, log or not)."""

    name: str
    choices: tuple | None = None
    low: float | None = None
    high: float | None = None
    log: bool = False
    integer: bool = False

    def suggest(self, trial) -> Any:
        if self.choices is not None:
            return self.choices[0] if len(self.choices) == 1 else trial.suggest_categorical(self.name, list(self.choices))
        if self.integer:
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)

    def extremes(self) -> list:
        return list(self.choices) if self.choices is not None else [self.low, self.high]

    def accepts(self, value: Any) -> bool:
        """Whether the dimension can hold `value` (Optuna refuses a fixed value outside a
        categorical's choices)."""
        if self.choices is not None:
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        return self.low <= value <= self.high and (not self.integer or float(value).is_integer())


@dataclass(frozen=True)
class Space:
    """The families with their option dimensions, and the training dimensions."""

    families: dict[str, tuple[Param, ...]]
    train: tuple[Param, ...]

    def sample(self, trial) -> tuple[str, dict]:
        """(architecture string, TrainConfig fields) of a trial."""
        family = trial.suggest_categorical("arch", list(self.families)) if len(self.families) > 1 else next(iter(self.families))
        options = {p.name.split(".", 1)[1]: p.suggest(trial) for p in self.families[family]}
        arch = family + (":" + ",".join(f"{k}={v}" for k, v in options.items()) if options else "")
        return arch, {p.name: p.suggest(trial) for p in self.train}


def _param(name: str, value: Any, where: str) -> Param:
    """A Param from its TOML form: a scalar (fixed), a list (choices), {low, high, log}."""
    if isinstance(value, list):
        if not value:
            raise UserError(f"{where}: {name} is an empty list; give at least one value")
        return Param(name, choices=tuple(value))
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"low", "high", "log"})
        if unknown or "low" not in value or "high" not in value:
            raise UserError(f"{where}: {name} must be a list of values or {{low = ..., high = ..., log = true|false}}, got {value}")
        low, high, log = value["low"], value["high"], value.get("log", False)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (low, high)):
            raise UserError(f"{where}: {name} low and high must be finite numbers, got {low!r} and {high!r}")
        if not isinstance(log, bool):
            raise UserError(f"{where}: {name} log must be true or false, got {log!r}")
        if low >= high:
            raise UserError(f"{where}: {name} needs low < high, got {low} and {high}")
        if log and low <= 0:
            raise UserError(f"{where}: {name} on a log scale needs low > 0, got {low}")
        return Param(name, low=low, high=high, log=log, integer=isinstance(low, int) and isinstance(high, int))
    return Param(name, choices=(value,))


# The default ranges of the registered families' options; an option not named here (a
# plugin's, say) stays at its declared default unless a space file gives it a range.
_DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "activation": {"hidden": {"low": 10, "high": 2000, "log": True}, "depth": [1, 2, 3]},
    "activation-deconv": {"hidden": {"low": 16, "high": 256, "log": True}, "depth": [1, 2], "width": [8, 16, 32, 64]},
    "hybrid": {"hidden": {"low": 10, "high": 2000, "log": True}, "depth": [1, 2]},
    "stack": {"at": [0, 1]},
    "kernel": {"hidden": [8, 16, 32, 64]},
    "compact-stack": {"channels": [1, 2, 4, 8], "hidden": [16, 32, 64]},
    "film": {"hidden": [0, 16, 64, 128]},
}
_NOT_BY_DEFAULT = ("baseline",)  # sees the grid only: the reference of compare, never the answer of a search


def default_space_dict(problem, data: str | None) -> dict:
    """The default space for a problem, in the space file's form."""
    families = {f: _DEFAULT_OPTIONS.get(f, {}) for f in list_models() if f not in _NOT_BY_DEFAULT}
    train = {
        "lr": {"low": 1e-4, "high": 3e-3, "log": True},
        "batch_size": [50, 100, 200],
        "weight_decay": [0.0, 1e-5, 1e-4, 1e-3],
        "schedule": ["constant", "cosine"],
    }
    if data is None:
        train["online"] = [False, True]  # fresh examples need the problem's generator
    if problem.symmetries:
        train["augment"] = [False, True]
    return {"arch": families, "train": train}


def read_space(path: str | Path | dict | None, problem, data: str | None) -> dict:
    """The raw space of a TOML file (or a dict of its form), or the default one (checked
    by `parse_space`)."""
    if path is None:
        return default_space_dict(problem, data)
    if isinstance(path, dict):
        return path
    path = Path(path)
    if not path.is_file():
        raise UserError(f"--space {path}: no such file")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise UserError(f"--space {path}: not a TOML file ({' '.join(str(err).split())})") from None


def parse_space(raw: dict, problem, data: str | None, where: str = "the space") -> Space:
    """The Space of a raw space (a TOML file's tables): every family, option and training
    field is checked here, before any trial."""
    unknown = sorted(set(raw) - {"arch", "train"})
    if unknown:
        raise UserError(f"{where}: unknown section {', '.join(unknown)}; a space has [arch.FAMILY] tables and a [train] table")
    arch, train_raw = raw.get("arch", {}), raw.get("train", {})
    if not isinstance(arch, dict) or not arch:
        raise UserError(f"{where}: no architecture; give at least one [arch.FAMILY] table (families: {', '.join(list_models())})")
    families = {}
    for family, options in arch.items():
        if family not in list_models():
            raise UserError(f"{where}: unknown architecture {family!r}; known: {', '.join(list_models())}")
        if not isinstance(options, dict):
            raise UserError(f"{where}: [arch.{family}] must be a table of options")
        declared = model_options(family)
        bad = sorted(set(options) - set(declared))
        if bad:
            raise UserError(f"{where}: {family} has no option {', '.join(bad)}; its options: {', '.join(declared) or '(none)'}")
        params = tuple(_param(f"{family}.{k}", v, where) for k, v in options.items())
        for p in params:
            for value in p.extremes():
                parse_arch(f"{family}:{p.name.split('.', 1)[1]}={value}")  # each value parses as the option's type
        families[family] = params
    if not isinstance(train_raw, dict):
        raise UserError(f"{where}: [train] must be a table of TrainConfig fields")
    bad = sorted(set(train_raw) - set(TRAIN_FIELDS))
    if bad:
        raise UserError(f"{where}: [train] cannot search {', '.join(bad)}; it searches {', '.join(TRAIN_FIELDS)}")
    train_params = tuple(_param(k, v, where) for k, v in train_raw.items())
    for p in train_params:
        for value in p.extremes():
            try:
                TrainConfig(**{p.name: value}).validate()
            except (UserError, TypeError) as err:
                raise UserError(f"{where}: [train] {p.name} = {value!r}: {err}") from None
        if p.name == "online" and data is not None and True in p.extremes():
            raise UserError(f"{where}: [train] online draws from a problem's generator; a --data file has none")
        if p.name == "augment" and True in p.extremes() and not problem.symmetries:
            raise UserError(f"{where}: [train] augment needs a problem with symmetries; {problem.id} has none")
    return Space(families, train_params)


# The known-good set of each task in the order a study runs it, most often best first in the
# committed comparisons, so that a study of fewer trials than the set runs the likely winners:
# the project's own architecture that led them, then the paper's families by their rank.
# classification: activation-deconv first on 2D Block and 2D Indep (the quick budget,
#   results/2d-block and results/2d-indep) and on 3D Block (1,800 CPU seconds,
#   results/table2-long); then kernel, activation, stack, mix-in: the kernel and the activation
#   map lead stacking and mix-in on most classification problems of Table II
#   (results/table2-cpu, results/table2-fast).
# regression: FiLM first on Col 2D V (results/col2d-v); then activation (first on all three
#   regression problems at the fast preset), kernel, stack, mix-in.
KNOWN_GOOD = {
    "classification": ("activation-deconv", "kernel", "activation", "stack", "mixin"),
    "regression": ("film", "activation", "kernel", "stack", "mixin"),
}


def start_archs(problem, preset: Preset, start_from: str) -> list[str]:
    """The architectures a study queues before it samples, in the order it runs them.

    paper:      compare's set at the preset (`default_archs`: the paper's families on
                Table I's network, the activation map at the preset's widths), in compare's
                order, so that a study holds compare's runs exactly.
    known-good: (the default) the same set and the project's best for the problem's task, in
                the order of `KNOWN_GOOD`, the activation maps narrower than the preset's
                widest last: compare runs those to show that the width matters (the paper's
                Fig. 13), and in 12 of the 18 committed comparisons that ran one it erred the
                most of the side-channel architectures. A family `KNOWN_GOOD` does not rank
                (a preset's own, beside the best) comes after the ranked ones.
    none:       nothing; every trial is sampled.

    `tune.paper_start` turns each into a trial's parameters, leaving out what the space lacks."""
    if start_from == "none":
        return []
    paper = default_archs(problem, preset)
    if start_from == "paper":
        return paper
    order = KNOWN_GOOD[problem.task.name]

    def rank(arch: str) -> tuple[bool, int]:
        family, options = parse_arch(arch)
        narrow = family == "activation" and options.get("hidden", math.inf) < max(preset.activation_widths)
        return narrow, order.index(family) if family in order else len(order)

    ordered = [order[0], *sorted(paper, key=rank)]  # sorted is stable: compare's order among equals
    return list(dict.fromkeys(ordered))  # a preset whose own architectures hold the best lists it once
