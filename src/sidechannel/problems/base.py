"""The problem interface and registry (paper Section IV, Table I).

A problem is data, not a code path: its entry knows the grid shape, the side-channel
size, the task type, the output range, the paper's network and Table II numbers, and
how to generate labelled examples. The trainer and the reports only ask the problem.

Each concrete problem is a frozen dataclass whose fields are its generator parameters
(every choice the paper leaves open, with the documented default), and whose class
docstring is its spec table.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from sidechannel.errors import UserError
from sidechannel.plugins import DuplicateError, track, valid_name, what
from sidechannel.tasks import TASKS, Task
from sidechannel.values import parse_value


@dataclass(frozen=True)
class Batch:
    """Labelled examples.

    main:   (n, *grid_shape) uint8 occupancy, 1 = occupied.
    side:   (n, side_dim) float32 side-channel vector in the problem's natural units.
    target: (n,) int64 class labels (classification) or float32 values (regression).
    """

    main: np.ndarray
    side: np.ndarray
    target: np.ndarray

    def __len__(self) -> int:
        return len(self.target)


@dataclass(frozen=True)
class Problem:
    """Base class of every problem. Subclasses set the class variables below and
    implement `generate`; their dataclass fields are the generator parameters."""

    id: ClassVar[str]  # registry id with version, e.g. "2d-block-v1"
    name: ClassVar[str]  # the paper's name, e.g. "2D Block"
    grid_shape: ClassVar[tuple[int, ...]]  # main channel without the channel axis
    side_dim: ClassVar[int]
    task: ClassVar[Task]  # tasks.CLASSIFICATION or tasks.REGRESSION (a subclass may give the name)
    num_classes: ClassVar[int] = 0  # classification only
    target_range: ClassVar[tuple[float, float]]  # min and max possible target
    spec: ClassVar[str]  # the network of Table I in the paper's layer notation
    # Named networks beyond Table I, e.g. {"efficient": "C2/16s2n-..."}, which `--spec
    # NAME` selects (see `problem_spec`); names are lower case, so no layer string is one.
    specs: ClassVar[dict[str, str]] = {}
    # Table II of the paper: architecture -> error (fraction for classification,
    # RMSE for regression); None where the paper reports "T!" (did not converge).
    paper_errors: ClassVar[dict[str, float | None]] = {}
    # Pooling layer after which the paper stacked the side channel (its "*" cells of
    # Table II, where stacking onto the input ran out of GPU memory); 0 = the input.
    paper_stack_at: ClassVar[int] = 0
    # Exact symmetries of the label (beyond the paper; see `symmetry`): the names of the
    # group's elements, identity first, empty when the problem has none. A problem with
    # a group implements `_transform`.
    symmetries: ClassVar[tuple[str, ...]] = ()
    # A named variant (see `register_variant`): the id of the problem whose parameter
    # set it changes; None for a problem in its own right.
    variant_of: ClassVar[str | None] = None
    # Motion planning with a learned edge check (sidechannel.deploy.planner): a plannable
    # problem's example is an edge query, its side channel the edge's start then goal
    # point and its label whether the edge is valid; such a problem implements
    # `edges_valid` (the exact check) and `edge_motion` (what a valid edge does).
    plannable: ClassVar[bool] = False
    valid_class: ClassVar[int] = 0  # the label of a valid edge
    directed: ClassVar[bool] = False  # whether a -> b and b -> a are different edges

    @property
    def main_shape(self) -> tuple[int, ...]:
        """Model input shape of the main channel: (1, *grid_shape)."""
        return (1, *self.grid_shape)

    @property
    def out_dim(self) -> int:
        """Model output size: number of classes, or 1 for regression."""
        return self.task.out_dim(self.num_classes)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # A problem written before tasks were objects (a plugin's) names its task; an
        # unknown name is left for `check_problem` to report.
        if isinstance(cls.__dict__.get("task"), str) and cls.__dict__["task"] in TASKS:
            cls.task = TASKS[cls.__dict__["task"]]

    def side_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension (low, high) of the side channel, used to normalize it.

        Subclasses override this when the side channel is not grid coordinates."""
        raise NotImplementedError

    def generate(self, n: int, rng: np.random.Generator) -> Batch:
        """Return `n` labelled examples; every random draw comes from `rng`."""
        raise NotImplementedError

    def transform(self, batch: Batch, element: np.ndarray | int) -> Batch:
        """Apply symmetry `element` (an index into `symmetries`; one per example, or one
        for all) to grid, side channel and target together. The label of the result is
        the label of the transformed scene. Returns a new plain `Batch`."""
        self.require_symmetries()
        element = np.broadcast_to(np.asarray(element), (len(batch),))
        if element.dtype.kind not in "iu" or ((element < 0) | (element >= len(self.symmetries))).any():
            raise ValueError(f"symmetry elements of {self.id} are integers in [0, {len(self.symmetries)}), got {element}")
        return self._transform(batch, element.astype(np.int64))

    def augment(self, batch: Batch, rng: np.random.Generator) -> Batch:
        """`transform` by one uniformly random element per example (drawn from `rng`)."""
        self.require_symmetries()
        return self._transform(batch, rng.integers(0, len(self.symmetries), size=len(batch)))

    def _transform(self, batch: Batch, element: np.ndarray) -> Batch:
        """`transform` for a validated (n,) int64 element array."""
        raise NotImplementedError

    def edges_valid(self, grid: np.ndarray, obstacles, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(m,) bool: edge a[i] -> b[i] (a, b (m, D) in cells) is valid in the scene of
        `grid` (*grid_shape) and the generator's `obstacles` (None where the grid is all).
        Plannable problems only."""
        raise NotImplementedError

    def edge_motion(self, obstacles, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(P, D) points the motion of a valid edge a -> b passes; default the straight segment."""
        return np.stack([a, b])

    def require_symmetries(self) -> None:
        """Raise the one-line UserError of `augment` if the problem has no symmetry group
        (for checking a request up front, before any work)."""
        if not self.symmetries:
            with_group = [pid for pid, cls in _REGISTRY.items() if cls.symmetries]
            raise UserError(
                f"problem {self.id} has no symmetry group to augment with; problems with one: {', '.join(with_group) or '(none)'}"
            )

    def params(self) -> dict:
        """The generator parameters, as plain data (stored in dataset files)."""
        return dataclasses.asdict(self)

    def axes_kwargs(self) -> dict:
        """Keyword arguments for the matplotlib Axes that `draw` draws into, e.g.
        {"projection": "3d"}; `sidechannel show` creates the Axes with them."""
        return {}

    def draw(self, ax, batch: Batch, i: int) -> None:
        """Draw example `i` of `batch` on `ax`: the grid, the segment or path, the label
        in the title (the pictures of `sidechannel show`)."""
        raise NotImplementedError(f"problem {self.id} has no picture")


def draw_grid(ax, grid: np.ndarray, *, vmax: float = 1.0) -> None:
    """A 2D grid (w, h) on `ax` in cell coordinates, cell (i, j) covering [i, i+1) x
    [j, j+1), occupied cells dark (value / vmax); the workspace square, no ticks."""
    w, h = grid.shape
    ax.imshow(grid.T, origin="lower", cmap="gray_r", vmin=0, vmax=vmax, extent=(0, w, 0, h), interpolation="nearest")
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


SPEC_NAME = re.compile(r"[a-z][a-z0-9_]*")  # layer tokens start upper case: C, M, F


def problem_spec(problem: Problem, spec: str | None) -> str:
    """The layer string a run of `problem` builds for a `--spec` value: the Table I
    network for None (or empty), the problem's network of that name for a name such as
    `efficient`, else `spec` itself, a layer string (checked when the model is built)."""
    if not spec:
        return problem.spec
    if not SPEC_NAME.fullmatch(spec):
        return spec
    if spec not in problem.specs:
        raise UserError(
            f"problem {problem.id} has no network named {spec!r}; its named networks: {', '.join(problem.specs) or '(none)'}"
            " (or give a layer string such as C3/50-M2-F100)"
        )
    return problem.specs[spec]


_REGISTRY: dict[str, type[Problem]] = track({})


def register_problem(cls: type[Problem]) -> type[Problem]:
    """Class decorator adding a problem (a `Problem` subclass) to the registry under its
    `id`; an id taken already (in any letter case), a malformed one or another class is
    an error."""
    if not (isinstance(cls, type) and issubclass(cls, Problem)):
        raise TypeError(f"{what(cls)} is not a problem: register_problem takes subclasses of sidechannel.problems.Problem")
    pid = getattr(cls, "id", None)
    if not valid_name(pid):
        raise ValueError(f"{what(cls)} has id {pid!r}: a problem id is letters, digits, '.', '_' and '-', at most 64 characters")
    taken = next((k for k in _REGISTRY if k.lower() == pid.lower()), None)
    if taken is not None:
        raise DuplicateError(
            f"problem id {pid!r} is registered twice: the problem registry already holds {what(_REGISTRY[taken])} as {taken!r}"
        )
    _REGISTRY[pid] = cls
    return cls


def register_variant(parent: type[Problem], cls_name: str, id: str, *, name: str, note: str, **params) -> type[Problem]:
    """Register a named parameter set of `parent` under its own id: a subclass that only
    changes the defaults of some fields (same code, same symmetry group, same paper
    numbers). Its docstring is `note` followed by the parent's spec table. Assign the
    result to the module-level name `cls_name`, so that its instances pickle."""
    fields = {f.name: f for f in dataclasses.fields(parent)}
    unknown = sorted(set(params) - set(fields))
    if unknown:
        raise ValueError(f"{parent.__name__} has no parameter {', '.join(unknown)}")
    settings = ", ".join(f"`{k}` = {v!r}" for k, v in params.items())
    namespace = {
        "__module__": parent.__module__,
        "__qualname__": cls_name,
        "__doc__": f"{name}: {parent.id} with {settings}. {note}\n\n    {parent.__doc__}",
        "__annotations__": {k: fields[k].type for k in params},
        "id": id,
        "name": name,
        "variant_of": parent.id,
        **params,
    }
    return register_problem(dataclass(frozen=True)(type(cls_name, (parent,), namespace)))


def list_problems() -> list[str]:
    """Registered problem ids, in registration order."""
    return list(_REGISTRY)


def _resolve(problem_id: str) -> str:
    """Accept an exact id or an id without its version (latest version wins)."""
    if problem_id in _REGISTRY:
        return problem_id
    versions = sorted(k for k in _REGISTRY if k.rsplit("-v", 1)[0] == problem_id)
    if versions:
        return versions[-1]
    raise UserError(f"unknown problem {problem_id!r}{_did_you_mean(problem_id)}; known problems: {', '.join(_REGISTRY) or '(none)'}")


def _did_you_mean(problem_id: str) -> str:
    """` (did you mean 2d-block?)` for a mistyped id: difflib's closest registered id or
    family, letter case ignored; "" when none is close."""
    names = {}  # lower-case name -> as registered, families (`2d-block`) beside the ids
    for pid in _REGISTRY:
        names.setdefault(pid.lower(), pid)
        names.setdefault(pid.rsplit("-v", 1)[0].lower(), pid.rsplit("-v", 1)[0])
    close = difflib.get_close_matches(str(problem_id).lower(), names, n=1, cutoff=0.75)
    return f" (did you mean {names[close[0]]}?)" if close else ""


def problem_class(problem_id: str) -> type[Problem]:
    """The registered class of a problem id ("2d-block-v1", or "2d-block" for the latest)."""
    return _REGISTRY[_resolve(problem_id)]


def get_problem(problem_id: str, **params) -> Problem:
    """Build a problem by id ("2d-block-v1", or "2d-block" for the latest version),
    overriding generator parameters by keyword."""
    cls = _REGISTRY[_resolve(problem_id)]
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(params) - fields)
    if unknown:
        raise UserError(
            f"problem {cls.id} has no parameter {', '.join(unknown)}; its parameters are: {', '.join(sorted(fields)) or '(none)'}"
        )
    return cls(**params)


def parse_params(problem_id: str, items: list[str]) -> dict:
    """Turn command-line `key=value` strings into generator parameters of a problem.

    Each value is read as the type of the parameter's default: int, float, bool
    (true/false, 1/0, yes/no), str, or a tuple of those written as comma-separated
    values ("2,6")."""
    cls = problem_class(problem_id)
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    params = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(f"parameter {item!r} is not of the form key=value")
        if key not in defaults:
            raise UserError(f"problem {cls.id} has no parameter {key}; its parameters are: {', '.join(sorted(defaults)) or '(none)'}")
        params[key] = parse_value(f"parameter {key}", text, defaults[key])
    return params
