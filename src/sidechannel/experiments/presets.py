"""The budgets of the comparison (paper Section V): what one run of each problem gets
under each preset (`quick`, `cpu`, `fast`, `long`, `paper`), the training recipes a preset
may take (`paper`, `fast`), the project's own architectures a preset runs beside the
paper's (`Budget.beyond`), and Table II's problems in its order.

The budget rule: a step or epoch budget the user gives (`--steps`, `--epochs`) without a
`--time-limit` is the whole budget of every run, so the time a preset adds lifts: its
safety net in seconds (`quick`'s 150 s would otherwise stop a `--steps 500` run early on a
busy machine, and the ranking would depend on the load) or its budget in CPU seconds
(`long`). A `--time-limit` given replaces the preset's and keeps the steps: a run stops at
whichever comes first (`Budget.under`).

Plain data, imported by the command line to write its help without loading torch."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from sidechannel.config import TrainConfig
from sidechannel.errors import UserError

EVALUATIONS = 60  # validation evaluations per run, about, where a budget in seconds becomes steps (or its steps are the user's)


@dataclass(frozen=True)
class Budget:
    """What one run of a comparison gets: the TrainConfig fields a preset sets."""

    steps: int
    batch_size: int
    train_size: int
    test_size: int  # the validation set is as large (val_size)
    eval_every: int
    eval_subset: int
    smooth: int
    time_limit: float | None  # seconds of training per run, a safety net on slow machines
    spec: str | None = None  # the network: a named network of the problem (`efficient`) or a layer string; None: Table I's
    # The budget in CPU seconds of the run's process (`clock` cpu, the cosine over that
    # clock): every architecture of a problem gets the same; `steps` is then only a cap and
    # the warm-up and evaluation interval come from a probe of each architecture's step
    # (sidechannel.experiments.probe.clock_fields). None: the budget is `steps`.
    cpu_seconds: float | None = None
    # The project's own architectures (with options sized for the problem) run after the
    # paper's set: Table II's "ours, any architecture" column chooses among all of them.
    beyond: tuple[str, ...] = ()

    def config_fields(self) -> dict:
        """The TrainConfig fields of this budget (checkpoints about ten per run; a validation
        set as large as the test set; a CPU-second budget as time_limit on the cpu clock)."""
        fields = {k: v for k, v in asdict(self).items() if k not in ("cpu_seconds", "beyond")}
        fields.update(val_size=self.test_size, checkpoint_every=max(self.eval_every, self.steps // 10))
        if self.cpu_seconds is not None:
            fields.update(time_limit=self.cpu_seconds, clock="cpu")
        return fields

    def under(self, overrides: Mapping[str, Any]) -> Budget:
        """This budget under the user's TrainConfig `overrides`, by the budget rule: `steps` or
        `epochs` given without `time_limit` are the whole budget, so `time_limit` and
        `cpu_seconds` lift (where the budget was in CPU seconds, the evaluations then follow
        the steps, about EVALUATIONS a run, not a probe); otherwise the budget as it is,
        whose steps and time the overrides replace field by field. A time_limit of None
        beside the steps is the lifted one, so that `compare(overrides={"steps": 20,
        "time_limit": None})` from Python plans the runs `--steps 20` plans (checkpoint_every
        following the steps, not the preset's)."""
        if overrides.get("time_limit") is not None or not {"steps", "epochs"} & set(overrides):
            return self
        lifted = replace(self, time_limit=None, cpu_seconds=None)
        steps = overrides.get("steps")
        if isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1:  # else the plan refuses it, in words
            every = max(1, steps // EVALUATIONS) if self.cpu_seconds is not None else self.eval_every
            lifted = replace(lifted, steps=steps, eval_every=every)
        return lifted


@dataclass(frozen=True)
class Preset:
    """A budget per problem: `default`, with the fields of `per_problem[id]` replaced for a
    problem (looked up by its full id, then by the id without its `-vN` version, then
    without its variant's `-paperbase`: a calibrated variant costs what its problem does)."""

    name: str
    description: str
    default: Budget
    activation_widths: tuple[int, ...]
    per_problem: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    recipe: str | None = None  # the training recipe of every run (`recipe_overrides`); None: the trainer's defaults
    fixed: Mapping[str, Any] = field(default_factory=dict)  # TrainConfig fields every run takes, after the recipe's

    def budget(self, problem_id: str, overrides: Mapping[str, Any] | None = None) -> Budget:
        """The budget of a run of `problem_id`; with the user's `overrides`, by the budget rule (`Budget.under`)."""
        bare = re.sub(r"-v\d+$", "", problem_id)
        changes = (
            self.per_problem.get(problem_id) or self.per_problem.get(bare) or self.per_problem.get(bare.removesuffix("-paperbase")) or {}
        )
        return replace(self.default, **changes).under(overrides or {})

    def run_fields(self, problem, overrides: Mapping[str, Any] | None = None) -> dict:
        """The TrainConfig fields of a run of `problem` under this preset: its budget (by the
        budget rule), its recipe's, `fixed`, then the user's `overrides` over all of them."""
        overrides = dict(overrides or {})
        unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(TrainConfig)})
        if unknown:
            raise UserError(f"unknown training options {', '.join(unknown)}")
        budget = self.budget(problem.id, overrides)
        fields = budget.config_fields()
        if self.recipe is not None:
            fields.update(recipe_overrides(self.recipe, problem, overrides.get("steps", budget.steps)))
        fields.update(self.fixed)
        if fields.get("schedule") == "cosine-time" and fields["time_limit"] is None:
            fields["schedule"] = "cosine"  # the user's steps lifted the clock it decayed over: it decays over them
        return {**fields, **overrides}


RECIPES = ("paper", "fast")


def recipe_overrides(name: str, problem, steps: int) -> dict:
    """The TrainConfig fields of a recipe for `problem` (its symmetry group decides the
    augmentation) and a step budget (the warm-up is 2% of it).

    paper: a fixed training set, constant-rate Adam, fp32 (Section III-F).
    fast:  fresh examples every step, a random symmetry per example where the problem has
           a group, linear warm-up then cosine decay, `auto` precision (bf16 only where the
           hardware computes it natively)."""
    if name == "paper":
        return {"precision": "fp32", "online": False, "augment": False, "schedule": "constant", "warmup": 0}
    if name == "fast":
        return {
            "precision": "auto",
            "online": True,
            "augment": bool(problem.symmetries),
            "schedule": "cosine",
            "warmup": max(1, steps // 50),
        }
    raise UserError(f"unknown recipe {name!r}; known: {', '.join(RECIPES)}")


_QUICK = Budget(
    steps=1500, batch_size=100, train_size=100_000, test_size=5_000, eval_every=50, eval_subset=500, smooth=10, time_limit=150.0
)

# The `cpu` preset: `reproduce --preset cpu --jobs 2` (7 problems x 7 runs, two at a time,
# one thread each) in about an hour on the reference 2-core Xeon (AMX) when it is otherwise
# idle. Budgets are in steps, so a cell does not depend on the machine's load; the
# 20-minute time_limit is only a safety net. Measured ms per training step at these
# batches, bf16 autocast and channels-last, one thread (benchmarks/train_speed.py, CPU
# time): 20x20 networks 17-47, 3D Block 58-220, 100x100 networks about 145-500, Col Arm
# 0.6-2.5 s (activation:hidden=2000 has 212M parameters there). fp32 costs 1.2-3.5x
# more (benchmarks/preset_steps.py has fp32 times measured on a loaded machine).
_CPU_SAFETY = 1200.0
_CPU_BUDGETS = {
    "2d-block": dict(
        steps=3000, batch_size=100, train_size=200_000, test_size=5000, eval_every=100, eval_subset=500, smooth=10, time_limit=_CPU_SAFETY
    ),
    "2d-indep": dict(
        steps=3000, batch_size=100, train_size=200_000, test_size=5000, eval_every=100, eval_subset=500, smooth=10, time_limit=_CPU_SAFETY
    ),
    "3d-block": dict(
        steps=600, batch_size=20, train_size=50_000, test_size=2000, eval_every=50, eval_subset=300, smooth=10, time_limit=_CPU_SAFETY
    ),
    "simulation": dict(
        steps=600, batch_size=20, train_size=20_000, test_size=2000, eval_every=50, eval_subset=300, smooth=10, time_limit=_CPU_SAFETY
    ),
    "col2d-f": dict(
        steps=400, batch_size=20, train_size=20_000, test_size=2000, eval_every=50, eval_subset=300, smooth=10, time_limit=_CPU_SAFETY
    ),
    "col2d-v": dict(
        steps=400, batch_size=20, train_size=20_000, test_size=2000, eval_every=50, eval_subset=300, smooth=10, time_limit=_CPU_SAFETY
    ),
    "col-arm": dict(
        steps=100, batch_size=8, train_size=5_000, test_size=500, eval_every=25, eval_subset=200, smooth=4, time_limit=_CPU_SAFETY
    ),
}

# The `fast` preset (beyond the paper): the fast recipe (online examples, a random symmetry
# per example where the problem has a group, 2% warm-up then cosine, `auto` precision) on
# every problem, the five large grids on their `efficient` networks (problem.specs), one
# activation width. Sized so that `reproduce --preset fast --jobs 2` on the seven problems
# (their paperbase variants) takes about 4 hours on a 2-core CPU without bf16 units, in
# fp32 (benchmarks/preset_steps.py --preset fast: ms per step and per generated batch);
# the equal-time Table I runs come on top. Budgets in steps; time_limit is a safety net.
_FAST_SAFETY = 3600.0


def _fast(steps: int, batch: int, test: int = 5000, spec: str | None = None) -> dict:
    every = max(10, steps // 60)
    return dict(
        steps=steps,
        batch_size=batch,
        train_size=steps * batch,  # online: every example fresh; the number a fixed set would need
        test_size=test,
        eval_every=every,
        eval_subset=500,
        smooth=10,
        time_limit=_FAST_SAFETY,
        spec=spec,
    )


_FAST_BUDGETS = {
    "2d-block": _fast(4000, 100),
    "2d-indep": _fast(4000, 100),
    "3d-block": _fast(6000, 32, 2000, "efficient"),
    "simulation": _fast(6000, 32, 2000, "efficient"),
    "col2d-f": _fast(6000, 32, 2000, "efficient"),
    "col2d-v": _fast(6000, 32, 2000, "efficient"),
    "col-arm": _fast(1500, 16, 1000, "efficient"),
}

# The `long` preset (beyond the paper; issue "Table II's large grids at the paper's cells"):
# the same CPU seconds for every architecture of a problem, the fast recipe with its cosine
# over that clock, fp32 on every machine (so that a table continued on another CPU is of the
# same arithmetic; bf16 is the user's `--precision` to add), the large grids on their
# `efficient` networks, and the project's own architectures beside the paper's. `steps` is
# only the cap before a probe sets it (STEP_CAP times the probed budget).
#
# The beyond architectures and their sizes: the transposed-convolution map
# (`activation-deconv`, the paper's Section VI proposal) and FiLM at their defaults on every
# problem but one: on Simulation the map's default sigmoid keeps the network at chance (its
# constant 0.5 passes the bare grid through, and there the grid alone says next to nothing;
# docs/results/plateaus.md), so its map ends in a ReLU there; the hybrid (activation map +
# mix-in) with the FC map's hidden width sized so that its last layer (hidden x grid cells)
# holds at most about ten million weights: 1000 on 20x20 (0.4M), 300 on 20^3 and 100x100
# (2.4M, 3M), 100 on Col Arm's 52x52x34 (9.2M). The point map (`activation-points`) on the
# four problems whose side channel is a start and a goal in the grid, its 32 positions
# started along the segment between them (`init=segment`); from a random start the
# positions do not find the path (docs/results/plateaus.md). On Col 2D V, whose side
# channel is a position and a velocity, the point map started along the ray ahead
# (`init=ray`) with the side channel in the FC stage too (`mix=1`; `heights=1` chosen on
# validation, by a hair): docs/results/ray-map.md. Col 2D F (a position on a fixed curve)
# and Col Arm (a step of a fixed motion) have neither to start from.
_POINTS = "activation-points:points=32,init=segment"
_RAY = "activation-points:init=ray,heights=1,mix=1"
_LONG_BEYOND_20 = ("activation-deconv", "hybrid:hidden=1000", "film", _POINTS)
_LONG_BEYOND_LARGE = ("activation-deconv", "hybrid:hidden=300", "film")


def _long(seconds: float, batch: int, test: int, spec: str | None, beyond: tuple[str, ...]) -> dict:
    return dict(
        steps=1_000_000,  # a cap until the probe sets one
        batch_size=batch,
        train_size=1_000_000,  # online: unused; the number a fixed set would hold
        test_size=test,
        eval_every=100,  # until the probe sets about EVALUATIONS evaluations per run
        eval_subset=500,
        smooth=10,
        time_limit=None,
        spec=spec,
        cpu_seconds=seconds,
        beyond=beyond,
    )


_LONG_BUDGETS = {
    "2d-block": _long(600.0, 100, 5000, None, _LONG_BEYOND_20),
    "2d-indep": _long(600.0, 100, 5000, None, _LONG_BEYOND_20),
    "3d-block": _long(1800.0, 32, 2000, "efficient", (*_LONG_BEYOND_LARGE, _POINTS)),
    "simulation": _long(1800.0, 32, 2000, "efficient", ("activation-deconv:out_act=relu", *_LONG_BEYOND_LARGE[1:], _POINTS)),
    "col2d-f": _long(1800.0, 32, 2000, "efficient", _LONG_BEYOND_LARGE),
    "col2d-v": _long(1800.0, 32, 2000, "efficient", (*_LONG_BEYOND_LARGE, _RAY)),
    "col-arm": _long(3600.0, 16, 1000, "efficient", ("activation-deconv", "hybrid:hidden=100", "film")),
}

PRESETS = {
    "quick": Preset(
        "quick",
        "minutes on a laptop CPU; enough to rank the architectures on the 20x20 problems",
        _QUICK,
        activation_widths=(10, 1000),
    ),
    "cpu": Preset(
        "cpu",
        "the paper's set on all seven problems in about an hour on 2 CPU cores (--jobs 2)",
        _QUICK,
        activation_widths=(10, 1000, 2000),
        per_problem=_CPU_BUDGETS,
    ),
    "fast": Preset(
        "fast",
        "the fast recipe on all seven problems, the large grids on their efficient networks, about 4 hours on 2 CPU cores (--jobs 2)",
        _QUICK,
        activation_widths=(1000,),
        per_problem=_FAST_BUDGETS,
        recipe="fast",
    ),
    "long": Preset(
        "long",
        "the same CPU seconds for every architecture (1,800 a run on the large grids, 3,600 on Col Arm, 600 on 20x20), "
        "the paper's set and ours, fp32; under a day on 2 CPU cores (--jobs 2)",
        Budget(**_long(600.0, 100, 5000, None, _LONG_BEYOND_20)),
        activation_widths=(1000,),
        per_problem=_LONG_BUDGETS,
        recipe="fast",
        fixed={"precision": "fp32", "schedule": "cosine-time"},
    ),
    "paper": Preset(
        "paper",
        "long budgets for a GPU, as in the paper's Table II",
        Budget(
            steps=100_000,
            batch_size=100,
            train_size=1_000_000,
            test_size=20_000,
            eval_every=500,
            eval_subset=1000,
            smooth=20,
            time_limit=None,
        ),
        activation_widths=(10, 1000, 2000),
    ),
}

# Table II's rows, in the paper's order: `reproduce`'s default problems.
PAPER_PROBLEMS = ("2d-block", "2d-indep", "3d-block", "simulation", "col2d-f", "col2d-v", "col-arm")
