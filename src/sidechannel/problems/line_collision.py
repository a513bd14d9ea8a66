"""Straight-line collision prediction: 2D Block, 2D Indep, 3D Block (paper Section IV-a,
Table I, Fig. 6).

Is the straight segment from start to goal collision-free in an occupancy grid? The
label is defined against the grid itself, exactly: the closed segment collides iff it
meets the interior of an occupied cell (see `geometry.segments_hit`). Neither the grid
(where are the obstacles?) nor the side channel (where is the segment?) predicts the
label alone; that coupling is what the paper's architectures are compared on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from sidechannel.errors import UserError
from sidechannel.problems.base import Batch, Problem, draw_grid, register_problem, register_variant
from sidechannel.problems.geometry import LATTICE, paint_boxes, pick_free_cells, segments_hit, segments_hit_grid
from sidechannel.problems.symmetry import SQUARE, square_transform_grid, square_transform_side
from sidechannel.tasks import CLASSIFICATION, Task

_SPEC = "C3/50-M2-C4/30-M2-F100-F100"  # Table I, shared by the three problems


def _box_corners(
    n: int, rng: np.random.Generator, shape: tuple[int, ...], count: int, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """`count` axis-aligned boxes per grid, as cell index ranges lo <= index < hi per axis
    ((n, count, D) int64 each): side lengths (in cells, per axis) uniform in [size[0],
    size[1]], position uniform among those that fit in the grid."""
    dims = len(shape)
    sides = rng.integers(size[0], size[1] + 1, size=(n, count, dims))
    lo = np.floor(rng.random((n, count, dims)) * (np.asarray(shape) - sides + 1)).astype(np.int64)
    return lo, lo + sides


def _paint(shape: tuple[int, ...], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(n, *shape) uint8 grids, each the union of its boxes."""
    occ = np.zeros((len(lo), *shape), dtype=np.uint8)
    paint_boxes(occ, lo, hi)
    return occ


def _points_in_cells(cells: np.ndarray, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Uniform points strictly inside the given flat cells, on the 1/LATTICE lattice: (n, D)."""
    index = np.stack(np.unravel_index(cells, shape), axis=-1)
    offset = rng.integers(1, LATTICE, size=index.shape)
    return (index * LATTICE + offset) / LATTICE


class _LineCollision(Problem):
    """Shared machinery; each subclass supplies its obstacles and its end points."""

    task: ClassVar[Task] = CLASSIFICATION
    num_classes: ClassVar[int] = 2
    target_range: ClassVar[tuple[float, float]] = (0.0, 1.0)
    spec: ClassVar[str] = _SPEC

    plannable: ClassVar[bool] = True  # an edge is valid iff the segment misses every occupied cell (label 0)

    def edges_valid(self, grid, obstacles, a, b):
        return ~segments_hit_grid(grid, a, b)

    def side_range(self) -> tuple[np.ndarray, np.ndarray]:
        dims = len(self.grid_shape)
        high = np.tile(np.asarray(self.grid_shape, dtype=np.float32), 2)
        return np.zeros(2 * dims, dtype=np.float32), high

    symmetries: ClassVar[tuple[str, ...]] = SQUARE  # of the (x, y) square; z is kept

    def scene(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """The obstacles as drawn, before rasterization: a tuple of arrays whose first
        axis is the example (boxes: cell ranges lo, hi; independent cells: the grid)."""
        raise NotImplementedError

    def paint(self, scene: tuple[np.ndarray, ...]) -> np.ndarray:
        """(n, *grid_shape) uint8 occupancy grids of a scene."""
        raise NotImplementedError

    def obstacles(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, *grid_shape) uint8 occupancy grids."""
        return self.paint(self.scene(n, rng))

    def endpoints(self, occ: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start and goal (n, D) float64 on the lattice for each grid, and a mask of the
        grids that have no room for them (to be redrawn)."""
        raise NotImplementedError

    def generate(self, n: int, rng: np.random.Generator) -> Batch:
        return self.generate_with_scene(n, rng)[0]

    def generate_with_scene(self, n: int, rng: np.random.Generator) -> tuple[Batch, tuple[np.ndarray, ...]]:
        """`generate`, also returning the scene behind each grid (see `scene`)."""
        scene = self.scene(n, rng)
        occ = self.paint(scene)
        start, goal, bad = self.endpoints(occ, rng)
        while bad.any():  # a grid with no free cell for an end point: draw it again
            rows = np.flatnonzero(bad)
            redo = self.scene(len(rows), rng)
            for part, new in zip(scene, redo):
                part[rows] = new
            occ[rows] = self.paint(redo)
            start[rows], goal[rows], bad[rows] = self.endpoints(occ[rows], rng)
        label = segments_hit(occ, start, goal)
        side = np.concatenate([start, goal], axis=1).astype(np.float32)  # exact: lattice values
        return Batch(main=occ, side=side, target=label.astype(np.int64)), scene

    def _transform(self, batch: Batch, element: np.ndarray) -> Batch:
        # The exact label is a property of the segment and the occupied cells' interiors,
        # both of which the square's symmetries map onto themselves; 20 - x keeps the
        # 2**-16 lattice, and the end points stay off every cell face.
        dims = len(self.grid_shape)
        side = square_transform_side(batch.side, element, size=float(self.grid_shape[0]), points=(0, dims))
        return Batch(main=square_transform_grid(batch.main, element), side=side, target=batch.target.copy())

    def axes_kwargs(self) -> dict:
        return {"projection": "3d"} if len(self.grid_shape) == 3 else {}

    def draw(self, ax, batch: Batch, i: int) -> None:
        dims = len(self.grid_shape)
        start, goal = batch.side[i, :dims], batch.side[i, dims:]
        hit = bool(batch.target[i])
        color = "tab:red" if hit else "tab:green"
        if dims == 2:
            draw_grid(ax, batch.main[i])
            ax.plot(*zip(start, goal), color=color, lw=2)
            ax.plot(*start, "o", color=color, ms=7)
            ax.plot(*goal, "s", color=color, ms=7)
            ax.set_xlabel("\u25cf start   \u25a0 goal", fontsize=8, color="0.4")
        else:
            ax.voxels(batch.main[i].astype(bool), facecolors=(0.3, 0.3, 0.3, 0.25), edgecolor=(0, 0, 0, 0.15), linewidth=0.3)
            ax.plot(*zip(start, goal), color=color, lw=2.5, zorder=10)
            ax.scatter(*([v] for v in start), color=color, marker="o", s=30)
            ax.scatter(*([v] for v in goal), color=color, marker="s", s=30)
            for axis, size in zip("xyz", self.grid_shape):
                getattr(ax, f"set_{axis}lim")(0, size)
            ax.set_box_aspect((1, 1, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_zticks([])
            ax.text2D(0.5, 0.0, "\u25cf start (top)   \u25a0 goal (bottom)", transform=ax.transAxes, ha="center", fontsize=8, color="0.4")
        ax.set_title("collides" if hit else "free", color=color)


class _LineCollision2D(_LineCollision):
    grid_shape: ClassVar[tuple[int, ...]] = (20, 20)
    side_dim: ClassVar[int] = 4

    def endpoints(self, occ, rng):
        n = len(occ)
        if self.endpoints_free:
            free = occ.reshape(n, -1) == 0
            start_cell = pick_free_cells(free, rng.random(n))
            goal_cell = pick_free_cells(free, rng.random(n))
        else:
            start_cell = rng.integers(0, occ[0].size, size=n)
            goal_cell = rng.integers(0, occ[0].size, size=n)
        bad = (start_cell < 0) | (goal_cell < 0)
        start_cell[bad] = goal_cell[bad] = 0
        start = _points_in_cells(start_cell, self.grid_shape, rng)
        goal = _points_in_cells(goal_cell, self.grid_shape, rng)
        return start, goal, bad


MAX_BOXES = 1000  # a generator chunk holds (rows, boxes, 2 * dims) corners: bounded memory


def _check_boxes(count: int, size: tuple[int, int], shape: tuple[int, ...]) -> None:
    if not 0 <= count <= MAX_BOXES:
        raise UserError(f"num_boxes must be in [0, {MAX_BOXES}], got {count}")
    if not 1 <= size[0] <= size[1] <= min(shape):
        raise UserError(f"box_size must be (min, max) with 1 <= min <= max <= {min(shape)}, got {size}")


@register_problem
@dataclass(frozen=True)
class Block2D(_LineCollision2D):
    """2D Block: is the segment start -> goal free among random rectangles? (Fig. 6 left)

    | Item         | Value                                                            |
    |--------------|------------------------------------------------------------------|
    | Main channel | (20, 20) uint8, 1 = occupied; cell (i, j) is [i, i+1) x [j, j+1) |
    | Side channel | (x0, y0, x1, y1) float32 in cells, start then goal, in [0, 20]   |
    | Obstacles    | union of `num_boxes` (6) grid-aligned rectangles; each side      |
    |              | length uniform in `box_size` ([2, 6]) cells, position uniform    |
    |              | among those inside the grid; rectangles may overlap              |
    | Start, goal  | independent, uniform over the free area (`endpoints_free`) or    |
    |              | the whole workspace; multiples of 2**-16 cell, never on a face   |
    | Target       | int64: 1 iff the closed segment meets the interior of an         |
    |              | occupied cell (exact traversal); touching only a corner or a     |
    |              | face is free, and so is running exactly along a grid line        |
    | Balance      | about half collide (defaults, so that neither channel alone      |
    |              | predicts the label); measured, with the best grid-only and       |
    |              | side-only errors: docs/guides/problems.md                        |
    | Symmetries   | the 8 of the square (`symmetries`, symmetry.py): cells and       |
    |              | both end points move together (20 - x keeps the lattice);        |
    |              | label unchanged                                                  |
    | Variants     | `2d-block-paperbase-v1`: `num_boxes` = 16, calibrated to the     |
    |              | paper's Base cell (27.2%; docs/results/paperbase.md)             |
    | Network      | C3/50-M2-C4/30-M2-F100-F100 (Table I)                            |

    Version history: v1, first version.
    """

    id: ClassVar[str] = "2d-block-v1"
    name: ClassVar[str] = "2D Block"
    paper_errors: ClassVar[dict[str, float | None]] = {
        "activation": 0.017,
        "mixin": 0.058,
        "stack": 0.038,
        "kernel": 0.046,
        "baseline": 0.272,
    }

    num_boxes: int = 6
    """Rectangles per grid (they may overlap)."""
    box_size: tuple[int, int] = (2, 6)
    """Inclusive range of each rectangle side, in cells."""
    endpoints_free: bool = True
    """Draw start and goal in free cells only (else anywhere in the workspace)."""

    def __post_init__(self):
        _check_boxes(self.num_boxes, self.box_size, self.grid_shape)

    def scene(self, n, rng):
        return _box_corners(n, rng, self.grid_shape, self.num_boxes, self.box_size)

    def paint(self, scene):
        return _paint(self.grid_shape, *scene)


Block2DPaperBase = register_variant(
    Block2D,
    "Block2DPaperBase",
    "2d-block-paperbase-v1",
    name="2D Block (paper Base)",
    note=(
        "Calibrated (benchmarks/problem_stats.py) so that the best grid-only predictor errs about as "
        "much as the paper's Base cell, 27.2%: more rectangles make a collision likelier, so the grid "
        "alone tells more."
    ),
    num_boxes=16,
)


@register_problem
@dataclass(frozen=True)
class Indep2D(_LineCollision2D):
    """2D Indep: is the segment start -> goal free among independently occupied cells?
    (Fig. 6 right)

    | Item         | Value                                                            |
    |--------------|------------------------------------------------------------------|
    | Main channel | (20, 20) uint8, 1 = occupied; cell (i, j) is [i, i+1) x [j, j+1) |
    | Side channel | (x0, y0, x1, y1) float32 in cells, start then goal, in [0, 20]   |
    | Obstacles    | each cell occupied independently with probability `density`      |
    |              | (0.06)                                                           |
    | Start, goal  | independent, uniform over the free area (`endpoints_free`) or    |
    |              | the whole workspace; multiples of 2**-16 cell, never on a face   |
    | Target       | int64: 1 iff the closed segment meets the interior of an         |
    |              | occupied cell (exact traversal); touching only a corner or a     |
    |              | face is free, and so is running exactly along a grid line        |
    | Balance      | about half collide (defaults, so that neither channel alone      |
    |              | predicts the label); measured, with the best grid-only and       |
    |              | side-only errors: docs/guides/problems.md                        |
    | Symmetries   | the 8 of the square (`symmetries`, symmetry.py): cells and       |
    |              | both end points move together (20 - x keeps the lattice);        |
    |              | label unchanged                                                  |
    | Variants     | `2d-indep-paperbase-v1`: `density` = 0.1, calibrated to the      |
    |              | paper's Base cell (33.8%; docs/results/paperbase.md)             |
    | Network      | C3/50-M2-C4/30-M2-F100-F100 (Table I)                            |

    Version history: v1, first version.
    """

    id: ClassVar[str] = "2d-indep-v1"
    name: ClassVar[str] = "2D Indep"
    paper_errors: ClassVar[dict[str, float | None]] = {
        "activation": 0.068,
        "mixin": 0.226,
        "stack": 0.183,
        "kernel": None,
        "baseline": 0.338,
    }

    density: float = 0.06
    """Probability that a cell is occupied."""
    endpoints_free: bool = True
    """Draw start and goal in free cells only (else anywhere in the workspace)."""

    def __post_init__(self):
        if not 0.0 <= self.density < 1.0:
            raise UserError(f"density must be in [0, 1), got {self.density}")

    def scene(self, n, rng):
        # float32 draws: twice as fast as float64, and 2**-24 resolution is plenty here.
        return ((rng.random((n, *self.grid_shape), dtype=np.float32) < self.density).astype(np.uint8),)

    def paint(self, scene):
        return scene[0].copy()


Indep2DPaperBase = register_variant(
    Indep2D,
    "Indep2DPaperBase",
    "2d-indep-paperbase-v1",
    name="2D Indep (paper Base)",
    note=(
        "Calibrated (benchmarks/problem_stats.py) so that the best grid-only predictor errs about as "
        "much as the paper's Base cell, 33.8%: denser cells make a collision likelier, so the grid "
        "alone tells more."
    ),
    density=0.1,
)


@register_problem
@dataclass(frozen=True)
class Block3D(_LineCollision):
    """3D Block: is the segment from the top face to the bottom face free among random
    cuboids?

    | Item         | Value                                                            |
    |--------------|------------------------------------------------------------------|
    | Main channel | (20, 20, 20) uint8, 1 = occupied; cell (i, j, k) is              |
    |              | [i, i+1) x [j, j+1) x [k, k+1); axis 2 is height z               |
    | Side channel | (x0, y0, z0, x1, y1, z1) float32 in cells, start then goal;      |
    |              | z0 = 20 (top face), z1 = 0 (bottom face)                         |
    | Obstacles    | union of `num_boxes` (12) grid-aligned cuboids; each side length |
    |              | uniform in `box_size` ([2, 5]) cells, position uniform among     |
    |              | those inside the grid; cuboids may overlap                       |
    | Start, goal  | (x, y) independent, uniform over the face; with `endpoints_free` |
    |              | only above (below) a free cell of the top (bottom) layer;        |
    |              | multiples of 2**-16 cell, never on a cell edge                   |
    | Target       | int64: 1 iff the closed segment meets the interior of an         |
    |              | occupied cell (exact traversal); touching only an edge, corner   |
    |              | or face is free                                                  |
    | Balance      | about half collide (defaults, so that neither channel alone      |
    |              | predicts the label); measured, with the best grid-only and       |
    |              | side-only errors: docs/guides/problems.md                        |
    | Symmetries   | the 8 of the (x, y) square, z kept (top stays top): cells        |
    |              | and both end points move together; label unchanged               |
    | Variants     | `3d-block-paperbase-v1`: `num_boxes` = 25, calibrated to the     |
    |              | paper's Base cell (25.2%; docs/results/paperbase.md)             |
    | Network      | C3/50-M2-C4/30-M2-F100-F100 (Table I, 3D kernels)                |
    | Efficient    | `efficient` (beyond the paper):                                  |
    |              | C2/16s2n-C3/16-M2-C3/32-F100-F100, batch norm after the stem     |
    |              | only (after every convolution it swamps mix-in's side inputs);   |
    |              | why, and its training FLOPs against the Table I network:         |
    |              | docs/guides/architectures.md                                     |

    Version history: v1, first version.
    """

    id: ClassVar[str] = "3d-block-v1"
    name: ClassVar[str] = "3D Block"
    grid_shape: ClassVar[tuple[int, ...]] = (20, 20, 20)
    side_dim: ClassVar[int] = 6
    paper_errors: ClassVar[dict[str, float | None]] = {
        "activation": 0.044,
        "mixin": 0.054,
        "stack": 0.047,
        "kernel": None,
        "baseline": 0.252,
    }
    paper_stack_at: ClassVar[int] = 1  # Table II "*": stacked after the first pooling
    # Beyond the paper: a 2x2x2 patch stem with batch norm (its 16 channels can carry all 8
    # cells), then Table I's shape at 16 and 32 channels; its pool is where stack:at=1 joins.
    specs: ClassVar[dict[str, str]] = {"efficient": "C2/16s2n-C3/16-M2-C3/32-F100-F100"}

    num_boxes: int = 12
    """Cuboids per grid (they may overlap)."""
    box_size: tuple[int, int] = (2, 5)
    """Inclusive range of each cuboid side, in cells."""
    endpoints_free: bool = True
    """Start (goal) only above (below) a free cell of the top (bottom) layer."""

    def __post_init__(self):
        _check_boxes(self.num_boxes, self.box_size, self.grid_shape)

    def scene(self, n, rng):
        return _box_corners(n, rng, self.grid_shape, self.num_boxes, self.box_size)

    def paint(self, scene):
        return _paint(self.grid_shape, *scene)

    def endpoints(self, occ, rng):
        n = len(occ)
        w, h, depth = self.grid_shape
        face = (w, h)
        if self.endpoints_free:
            top = np.ascontiguousarray(occ[:, :, :, depth - 1]).reshape(n, -1) == 0
            bottom = np.ascontiguousarray(occ[:, :, :, 0]).reshape(n, -1) == 0
            start_cell = pick_free_cells(top, rng.random(n))
            goal_cell = pick_free_cells(bottom, rng.random(n))
        else:
            start_cell = rng.integers(0, w * h, size=n)
            goal_cell = rng.integers(0, w * h, size=n)
        bad = (start_cell < 0) | (goal_cell < 0)
        start_cell[bad] = goal_cell[bad] = 0
        start = np.column_stack([_points_in_cells(start_cell, face, rng), np.full(n, float(depth))])
        goal = np.column_stack([_points_in_cells(goal_cell, face, rng), np.zeros(n)])
        return start, goal, bad


Block3DPaperBase = register_variant(
    Block3D,
    "Block3DPaperBase",
    "3d-block-paperbase-v1",
    name="3D Block (paper Base)",
    note=(
        "Calibrated (benchmarks/problem_stats.py) so that the best grid-only predictor errs about as "
        "much as the paper's Base cell, 25.2%: more cuboids make a collision likelier, so the grid "
        "alone tells more."
    ),
    num_boxes=25,
)
