"""The problem contract as one public checker, in the spirit of Gymnasium's env checker
(the interface of paper Section IV / Table I that every problem keeps).

`check_problem(problem)` generates a few small batches and raises `ProblemCheckError`
naming the first rule that the problem breaks. A user's own problem can call it; one
test runs it over the whole registry.
"""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np

from sidechannel.errors import UserError
from sidechannel.problems.base import _REGISTRY, SPEC_NAME, Batch, Problem
from sidechannel.tasks import Task


class ProblemCheckError(Exception):
    """A problem breaks a rule of the contract; `rule` names it."""

    def __init__(self, problem: Problem, rule: str, detail: str):
        self.rule = rule
        super().__init__(f"problem {getattr(problem, 'id', type(problem).__name__)} breaks rule '{rule}': {detail}")


def check_problem(problem: Problem, *, n: int = 64, seed: int = 0) -> None:
    """Check `problem` against the contract; raise ProblemCheckError on the first broken rule.

    Rules: class attributes (id with a version, shapes, task, ranges); the spec table in
    the class docstring naming every parameter; parameters that round-trip through
    `params()` (and JSON, as dataset files store them); batches of `n` examples with the
    declared shapes and dtypes, a {0, 1} grid, side channel and target finite and inside
    the declared ranges; the same seed giving the same batch whatever numpy's global
    random state, different seeds different batches; and the symmetry declaration: names
    unique with the identity first, the identity element changing nothing, every element
    keeping shapes and ranges and leaving its input alone, `augment` repeatable for a
    seed (or, without a group,
    `augment` refused with a UserError)."""

    def fail(rule: str, detail: str) -> None:
        raise ProblemCheckError(problem, rule, detail)

    _check_attributes(problem, fail)
    _check_doc(problem, fail)
    _check_params(problem, fail)
    low, high = _check_side_range(problem, fail)

    state = np.random.get_state()
    try:
        np.random.seed(1)  # a generator that draws from numpy's global state is caught here
        a = _generate(problem, n, seed, fail)
        np.random.seed(2)
        b = _generate(problem, n, seed, fail)
    finally:
        np.random.set_state(state)
    _check_batch(problem, a, n, low, high, fail, "generate")
    for name in ("main", "side", "target"):
        if not np.array_equal(getattr(a, name), getattr(b, name)):
            fail("determinism", f"two batches from seed {seed} differ in {name} (draw every random number from the rng argument)")
    c = _generate(problem, n, seed + 1, fail)
    if np.array_equal(a.main, c.main) and np.array_equal(a.side, c.side):
        fail("seeds-differ", f"seeds {seed} and {seed + 1} give the same grids and side channels")

    _check_symmetries(problem, a, low, high, fail)


def _check_attributes(problem, fail) -> None:
    if not isinstance(problem, Problem) or not dataclasses.is_dataclass(problem):
        fail("attributes", "a problem is a dataclass instance of a Problem subclass")
    if not isinstance(problem.id, str) or not re.fullmatch(r"[a-z0-9][a-z0-9-]*-v\d+", problem.id):
        fail("attributes", f"id must be lower-case words with a version, e.g. 'my-problem-v1', got {problem.id!r}")
    if not isinstance(problem.name, str) or not problem.name:
        fail("attributes", "name must be a non-empty string")
    shape = problem.grid_shape
    if not isinstance(shape, tuple) or not shape or not all(isinstance(s, int) and s > 0 for s in shape):
        fail("attributes", f"grid_shape must be a tuple of positive ints, got {shape!r}")
    if not isinstance(problem.side_dim, int) or problem.side_dim < 1:
        fail("attributes", f"side_dim must be a positive int, got {problem.side_dim!r}")
    if not isinstance(problem.task, Task):
        fail("attributes", f"task must be 'classification' or 'regression', got {problem.task!r}")
    lo, hi = problem.target_range
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        fail("attributes", f"target_range must be finite (min, max), got {problem.target_range}")
    if problem.task.classification:
        if not isinstance(problem.num_classes, int) or problem.num_classes < 2:
            fail("attributes", f"a classification problem needs num_classes >= 2, got {problem.num_classes!r}")
        if (lo, hi) != (0, problem.num_classes - 1):
            fail("attributes", f"a classification target_range is (0, num_classes - 1), got {problem.target_range}")
    if not isinstance(problem.spec, str) or not problem.spec:
        fail("attributes", "spec (the network in the paper's layer notation) must be a non-empty string")
    specs = problem.specs
    if not isinstance(specs, dict) or not all(
        isinstance(k, str) and SPEC_NAME.fullmatch(k) and isinstance(v, str) and v for k, v in specs.items()
    ):
        fail("attributes", f"specs must map lower-case names (e.g. 'efficient') to layer strings, got {specs!r}")


_TABLE_ROWS = ("Main channel", "Side channel", "Target")


def _check_doc(problem, fail) -> None:
    doc = type(problem).__doc__ or ""
    lines = [line.strip() for line in doc.splitlines()]
    if not any(re.fullmatch(r"\|\s*Item\s*\|.*\|", line) for line in lines) or not any(
        re.fullmatch(r"\|[-| :]+\|", line) for line in lines
    ):
        fail("spec-table", "the class docstring needs a Markdown table with a '| Item | Value |' header")
    for row in _TABLE_ROWS:
        if not any(line.startswith(f"| {row}") for line in lines):
            fail("spec-table", f"the spec table has no '{row}' row")
    if "Version history" not in doc:
        fail("spec-table", "the class docstring has no 'Version history'")
    for field in dataclasses.fields(problem):
        if f"`{field.name}`" not in doc:
            fail("spec-table", f"the class docstring never names parameter `{field.name}`")


def _check_params(problem, fail) -> None:
    cls = type(problem)
    params = problem.params()
    names = [f.name for f in dataclasses.fields(cls)]
    if not isinstance(params, dict) or sorted(params) != sorted(names):
        fail("params-round-trip", f"params() must give every dataclass field, {names}, got {params!r}")
    if cls(**params) != problem:
        fail("params-round-trip", f"{cls.__name__}(**params()) is not the same problem")
    try:
        text = json.dumps(params, sort_keys=True)
    except TypeError as err:
        fail("params-round-trip", f"params() must be plain JSON data (dataset files store them): {err}")
    # As a dataset file reads them back: JSON lists become tuples where the default is one.
    tuples = {f.name for f in dataclasses.fields(cls) if isinstance(f.default, tuple)}
    loaded = {k: tuple(v) if k in tuples and isinstance(v, list) else v for k, v in json.loads(text).items()}
    if cls(**loaded) != problem:
        fail("params-round-trip", "params() does not survive a JSON round trip")
    if problem.id in _REGISTRY and _REGISTRY[problem.id] is not cls:
        fail("attributes", f"id {problem.id} is registered to another class, {_REGISTRY[problem.id].__name__}")


def _check_side_range(problem, fail) -> tuple[np.ndarray, np.ndarray]:
    low, high = (np.asarray(v) for v in problem.side_range())
    if low.shape != (problem.side_dim,) or high.shape != (problem.side_dim,):
        fail("side-range", f"side_range() must give two arrays of shape ({problem.side_dim},), got {low.shape}, {high.shape}")
    if not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
        fail("side-range", f"side_range() must be finite with low < high, got {low}, {high}")
    return low, high


def _generate(problem, n: int, seed: int, fail) -> Batch:
    batch = problem.generate(n, np.random.default_rng(seed))
    if not isinstance(batch, Batch):
        fail("batch", f"generate must return a Batch, got {type(batch).__name__}")
    return batch


def _check_batch(problem, batch: Batch, n: int, low, high, fail, what: str) -> None:
    main, side, target = batch.main, batch.side, batch.target
    expect = {
        "main": ((n, *problem.grid_shape), np.uint8),
        "side": ((n, problem.side_dim), np.float32),
        "target": ((n,), problem.task.target_dtype),
    }
    for name, (shape, dtype) in expect.items():
        array = getattr(batch, name)
        if not isinstance(array, np.ndarray) or array.shape != shape or array.dtype != dtype:
            got = f"{getattr(array, 'shape', None)} {getattr(array, 'dtype', type(array).__name__)}"
            fail("batch", f"{what}: {name} must be {shape} {np.dtype(dtype)}, got {got}")
    if main.size and main.max() > 1:
        fail("grid-values", f"{what}: the grid must hold only 0 and 1, found {int(main.max())}")
    if not np.isfinite(side).all():
        fail("side-in-range", f"{what}: the side channel has non-finite values")
    outside = (side < low) | (side > high)
    if outside.any():
        row, col = np.argwhere(outside)[0]
        fail("side-in-range", f"{what}: side[{row}, {col}] = {side[row, col]} is outside [{low[col]}, {high[col]}]")
    lo, hi = problem.target_range
    if not np.isfinite(target).all() or ((target < lo) | (target > hi)).any():
        bad = target[~np.isfinite(target) | (target < lo) | (target > hi)][0]
        fail("target-in-range", f"{what}: target {bad} is outside target_range [{lo}, {hi}]")


def _check_symmetries(problem, batch: Batch, low, high, fail) -> None:
    names = problem.symmetries
    if not isinstance(names, tuple) or not all(isinstance(s, str) for s in names) or len(set(names)) != len(names):
        fail("symmetries", f"symmetries must be a tuple of unique names, got {names!r}")
    if not names:
        try:
            problem.augment(batch, np.random.default_rng(0))
        except UserError:
            return
        fail("symmetries", "a problem without symmetries must refuse augment with a UserError")
    if names[0] != "identity":
        fail("symmetries", f"the first element must be 'identity', got {names[0]!r}")
    before = Batch(main=batch.main.copy(), side=batch.side.copy(), target=batch.target.copy())
    same = problem.transform(batch, 0)
    for name in ("main", "side", "target"):
        if not np.array_equal(getattr(same, name), getattr(batch, name)):
            fail("symmetries", f"transform by the identity changes {name}")
    n = len(batch)
    for g, element in enumerate(names):
        _check_batch(problem, problem.transform(batch, g), n, low, high, fail, f"transform by {element}")
    mixed = np.arange(n) % len(names)
    a = problem.augment(batch, np.random.default_rng(1))
    b = problem.augment(batch, np.random.default_rng(1))
    _check_batch(problem, problem.transform(batch, mixed), n, low, high, fail, "transform by per-example elements")
    if not (np.array_equal(a.main, b.main) and np.array_equal(a.side, b.side) and np.array_equal(a.target, b.target)):
        fail("symmetries", "augment with the same seed gives different batches")
    for name in ("main", "side", "target"):
        if not np.array_equal(getattr(batch, name), getattr(before, name)):
            fail("symmetries", f"transform changed its input batch's {name} in place")
