"""2D collision time prediction: Col 2D F (fixed path) and Col 2D V (variable path)
(paper Section IV-c, Table I, Fig. 8a).

A point robot moves among random disks in a 100 x 100 workspace; the target is how long
until it first collides. Times come from exact geometry against the disks (point in disk,
ray against circle); the main channel is the disks' rasterization, in which a cell is
occupied iff a disk meets its interior, so every collision point lies in an occupied
cell. Coordinates as in `geometry`: cell (i, j) is [i, i+1) x [j, j+1), axis 0 is x.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import ClassVar

import numba
import numpy as np

from sidechannel.errors import UserError
from sidechannel.problems.base import Batch, Problem, draw_grid, register_problem, register_variant
from sidechannel.problems.geometry import pick_free_cells, rasterize_disks
from sidechannel.problems.symmetry import SQUARE, square_transform_grid, square_transform_side
from sidechannel.tasks import REGRESSION, Task

_SPEC = "C7/50-M2-C6/50-M2-C4/50-M2-F1000-F100"  # Table I, shared by both problems
# Beyond the paper, `--spec efficient`: a 4x4 patch stem with batch norm, 'same' 3x3
# convolutions, one pool (where stack:at=1 joins) and a strided convolution; 6x6x64 features.
_EFFICIENT = "C4/16s4n-C3/32p-M2-C3/64p-C3/64s2p-F200-F100"
_SIZE = 100


MAX_DISKS = 1000  # a generator chunk holds (rows, disks) centres and radii: bounded memory


def _check_range(name: str, value: tuple, low: float, *, integer: bool = False, high: float = math.inf) -> None:
    kind = "integers" if integer else "numbers"
    if len(value) != 2 or not low <= value[0] <= value[1] <= high:
        bound = "" if high == math.inf else f" <= {high}"
        raise UserError(f"{name} must be (min, max) {kind} with {low} <= min <= max{bound}, got {value}")


def sample_disks(n: int, rng: np.random.Generator, count: tuple[int, int], radius: tuple[float, float]):
    """Random disks: centres (n, K, 2) uniform in the workspace (a disk may cross its
    edge), radii (n, K) uniform in `radius`; K = count[1], and each example keeps a
    uniform number in [count[0], count[1]] of them (the rest get radius 0, i.e. empty)."""
    k = count[1]
    centers = rng.random((n, k, 2)) * _SIZE
    radii = radius[0] + rng.random((n, k)) * (radius[1] - radius[0])
    keep = rng.integers(count[0], count[1] + 1, size=n)
    radii[np.arange(k)[None, :] >= keep[:, None]] = 0.0
    return centers, radii


def rasterize(centers: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(n, 100, 100) uint8: cell occupied iff some disk meets its interior."""
    occ = np.zeros((len(centers), _SIZE, _SIZE), dtype=np.uint8)
    rasterize_disks(occ, centers, radii)
    return occ


@numba.njit(cache=True)
def _path_collisions(path, centers, radii):
    # (n, L) bool: step position strictly inside some disk.
    n, k_disks, _ = centers.shape
    steps = path.shape[0]
    out = np.zeros((n, steps), dtype=np.bool_)
    for e in range(n):
        for s in range(steps):
            for k in range(k_disks):
                dx = path[s, 0] - centers[e, k, 0]
                dy = path[s, 1] - centers[e, k, 1]
                if dx * dx + dy * dy < radii[e, k] * radii[e, k]:
                    out[e, s] = True
                    break
    return out


@numba.njit(cache=True)
def _steps_ahead(coll, start):
    # Steps from `start` to the first colliding step at or after it, going round the
    # closed path; -1 if the path never collides.
    n, steps = coll.shape
    out = np.full(n, -1, dtype=np.int64)
    for e in range(n):
        for j in range(steps):
            if coll[e, (start[e] + j) % steps]:
                out[e] = j
                break
    return out


@functools.lru_cache(maxsize=8)
def closed_path(steps: int, radius: float, wobble: float, lobes: int) -> np.ndarray:
    """(steps, 2) positions, equally spaced in arc length (uniform speed) on the closed
    curve r(theta) = radius + wobble * sin(lobes * theta) around the workspace centre,
    starting at theta = 0 and going counter-clockwise."""
    theta = np.linspace(0.0, 2 * np.pi, 200_001)
    r = radius + wobble * np.sin(lobes * theta)
    xy = np.column_stack([r * np.cos(theta), r * np.sin(theta)]) + _SIZE / 2
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    at = np.arange(steps) * (arc[-1] / steps)
    path = np.column_stack([np.interp(at, arc, xy[:, 0]), np.interp(at, arc, xy[:, 1])])
    path.setflags(write=False)
    return path


class _Col2D(Problem):
    grid_shape: ClassVar[tuple[int, ...]] = (_SIZE, _SIZE)
    task: ClassVar[Task] = REGRESSION
    spec: ClassVar[str] = _SPEC
    specs: ClassVar[dict[str, str]] = {"efficient": _EFFICIENT}

    def generate(self, n: int, rng: np.random.Generator) -> Batch:
        return self.generate_with_disks(n, rng)[0]

    def generate_with_disks(self, n: int, rng: np.random.Generator):
        """`generate`, also returning the disks behind each grid: centres (n, K, 2) and
        radii (n, K) (radius 0 = no disk), for checks and pictures."""
        raise NotImplementedError


@register_problem
@dataclass(frozen=True)
class Col2DF(_Col2D):
    """Col 2D F: steps until a robot on a fixed closed path first hits a disk (Fig. 8a).

    | Item         | Value                                                            |
    |--------------|------------------------------------------------------------------|
    | Main channel | (100, 100) uint8; cell (i, j) = [i, i+1) x [j, j+1) is occupied  |
    |              | iff a disk meets its interior                                    |
    | Side channel | (x, y) float32: the robot's current position on the path         |
    | Path         | fixed, closed: r(theta) = `path_radius` + `path_wobble` *        |
    |              | sin(`path_lobes` theta), 30 + 8 sin(3 theta), around (50, 50),   |
    |              | 332 positions equally spaced in arc length (about 0.66 cells     |
    |              | apart; one step per time unit = uniform speed); the robot goes   |
    |              | round and round, counter-clockwise                               |
    | Obstacles    | `num_disks` ([1, 6]) disks, centres uniform in [0, 100]^2,       |
    |              | radii uniform in `radius` ([3, 12]); only obstacle sets where    |
    |              | at least one path position is inside a disk are kept             |
    | Start        | a path position drawn uniformly among those outside every disk   |
    |              | (`start_free`), else among all 332                               |
    | Target       | float32: steps j >= 0 until position (k + j) mod 332 is strictly |
    |              | inside a disk, k the current position. Always defined (kept sets |
    |              | collide somewhere on the loop), 0 only when starting in a disk;  |
    |              | range [0, 331] as in the paper                                   |
    | Distribution | measured (mean, std, the best grid-only and side-only RMSE):     |
    |              | docs/guides/problems.md                                          |
    | Symmetries   | none: the path's 332 stops are not mapped onto stops by its      |
    |              | 3-fold rotation (332 / 3 is no integer; nor are cells onto       |
    |              | cells), and its mirror reverses the direction of travel          |
    | Variants     | `col2d-f-paperbase-v1`: `num_disks` = (1, 10), calibrated to the |
    |              | paper's Base cell (72.2; docs/results/paperbase.md)              |
    | Network      | C7/50-M2-C6/50-M2-C4/50-M2-F1000-F100 (Table I)                  |
    | Efficient    | `efficient` (beyond the paper):                                  |
    |              | C4/16s4n-C3/32p-M2-C3/64p-C3/64s2p-F200-F100, batch norm after   |
    |              | the stem only (after every convolution it swamps mix-in's side   |
    |              | inputs); why, and its training FLOPs against the Table I         |
    |              | network: docs/guides/architectures.md                            |

    The path is closed so that "the first collision ahead" always exists; that is why
    the paper keeps only obstacle sets touching the path, and why its range ends at
    331 = 332 - 1. Version history: v1, first version.
    """

    id: ClassVar[str] = "col2d-f-v1"
    name: ClassVar[str] = "Col 2D F"
    side_dim: ClassVar[int] = 2
    target_range: ClassVar[tuple[float, float]] = (0.0, 331.0)
    paper_errors: ClassVar[dict[str, float | None]] = {
        "activation": 16.8,
        "mixin": 14.8,
        "stack": 19.5,
        "kernel": None,
        "baseline": 72.2,
    }
    path_steps: ClassVar[int] = 332  # fixed with the range, not a parameter

    num_disks: tuple[int, int] = (1, 6)
    """Inclusive range of the number of disks per workspace."""
    radius: tuple[float, float] = (3.0, 12.0)
    """Range of disk radii, in cells."""
    start_free: bool = True
    """Start only at path positions outside every disk (targets then >= 1)."""
    path_radius: float = 30.0
    """Mean distance of the path from the workspace centre."""
    path_wobble: float = 8.0
    """Amplitude of the path's lobes (0 gives a circle)."""
    path_lobes: int = 3
    """Number of lobes of the path."""

    def __post_init__(self):
        _check_range("num_disks", self.num_disks, 1, integer=True, high=MAX_DISKS)
        _check_range("radius", self.radius, 0.0)
        if not 0 <= self.path_wobble < self.path_radius or self.path_radius + self.path_wobble > _SIZE / 2:
            raise UserError(
                f"the path must stay in the workspace: need 0 <= path_wobble < path_radius and path_radius + path_wobble <= {_SIZE // 2}"
            )

    @property
    def path(self) -> np.ndarray:
        """(332, 2) float64 positions of the path, in order of travel."""
        return closed_path(self.path_steps, self.path_radius, self.path_wobble, self.path_lobes)

    def side_range(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(2, dtype=np.float32), np.full(2, _SIZE, dtype=np.float32)

    def generate_with_disks(self, n, rng):
        centers = np.empty((n, self.num_disks[1], 2))
        radii = np.empty((n, self.num_disks[1]))
        todo = np.arange(n)
        while len(todo):  # redraw obstacle sets that miss the path (or leave no free start)
            c, r = sample_disks(len(todo), rng, self.num_disks, self.radius)
            coll = _path_collisions(self.path, c, r)
            ok = coll.any(axis=1) & (~coll.all(axis=1) if self.start_free else True)
            centers[todo[ok]], radii[todo[ok]] = c[ok], r[ok]
            todo = todo[~ok]
        side, target = self.queries(centers, radii, rng)
        return Batch(main=rasterize(centers, radii), side=side, target=target), centers, radii

    def queries(self, centers: np.ndarray, radii: np.ndarray, rng: np.random.Generator):
        """Draw a start on the path for each obstacle set (which must touch the path) and
        return side (n, 2) float32 and target (n,) float32."""
        coll = _path_collisions(self.path, centers, radii)
        allowed = ~coll if self.start_free else np.ones_like(coll)
        start = pick_free_cells(allowed, rng.random(len(coll)))
        target = _steps_ahead(coll, start)
        if (start < 0).any() or (target < 0).any():
            raise ValueError("queries needs obstacle sets that touch the path and leave a free start")
        return self.path[start].astype(np.float32), target.astype(np.float32)

    def step_of(self, side: np.ndarray) -> np.ndarray:
        """Path position index of each (n, 2) side-channel row (nearest path position)."""
        d = ((side[:, None, :].astype(np.float64) - self.path[None]) ** 2).sum(-1)
        return d.argmin(axis=1)

    def draw(self, ax, batch: Batch, i: int) -> None:
        draw_grid(ax, batch.main[i])
        path = self.path
        loop = np.vstack([path, path[:1]])
        ax.plot(loop[:, 0], loop[:, 1], color="tab:red", lw=1, alpha=0.6)
        k = int(self.step_of(batch.side[i : i + 1])[0])
        t = int(batch.target[i])
        ahead = path[(k + np.arange(t + 1)) % len(path)]
        ax.plot(ahead[:, 0], ahead[:, 1], color="tab:red", lw=3)
        ax.plot(*path[k], "o", mfc="none", mec="tab:red", mew=2, ms=10)
        ax.plot(*ahead[-1], "x", color="tab:blue", mew=2, ms=9)
        ax.set_title(f"{t} steps to collision")
        ax.set_xlabel("\u25cb robot   thick: path ahead   \u00d7 first collision", fontsize=8, color="0.4")


Col2DFPaperBase = register_variant(
    Col2DF,
    "Col2DFPaperBase",
    "col2d-f-paperbase-v1",
    name="Col 2D F (paper Base)",
    note=(
        "Calibrated (benchmarks/problem_stats.py) so that the best grid-only predictor's RMSE is about "
        "the paper's Base cell, 72.2: more disks bring the first collision nearer, so a scene's "
        "collision times spread less and the grid alone tells more."
    ),
    num_disks=(1, 10),
)


@numba.njit(cache=True)
def _first_hit_times(pos, vel, centers, radii, size, walls, t_max):
    # Earliest t >= 0 at which pos + t vel enters an open disk (the smaller root of
    # |o + t v|^2 = r^2, o = pos - centre) or, with `walls`, reaches the workspace
    # boundary; t_max if neither happens sooner. A tangent ray only grazes: no hit.
    n, k_disks, _ = centers.shape
    out = np.empty(n)
    for e in range(n):
        px = pos[e, 0]
        py = pos[e, 1]
        vx = vel[e, 0]
        vy = vel[e, 1]
        best = t_max
        if walls:
            for p, v in ((px, vx), (py, vy)):
                if v > 0:
                    best = min(best, (size - p) / v)
                elif v < 0:
                    best = min(best, -p / v)
        a = vx * vx + vy * vy
        for k in range(k_disks):
            r = radii[e, k]
            if r <= 0.0:
                continue
            ox = px - centers[e, k, 0]
            oy = py - centers[e, k, 1]
            c = ox * ox + oy * oy - r * r
            if c < 0.0:
                best = 0.0  # starts inside the disk
                break
            b = ox * vx + oy * vy
            disc = b * b - a * c
            if disc <= 0.0:
                continue
            t = (-b - np.sqrt(disc)) / a
            if 0.0 <= t < best:
                best = t
        out[e] = best
    return out


@register_problem
@dataclass(frozen=True)
class Col2DV(_Col2D):
    """Col 2D V: time until a robot moving in a straight line first hits a disk or the
    workspace edge.

    | Item         | Value                                                              |
    |--------------|--------------------------------------------------------------------|
    | Main channel | (100, 100) uint8; cell (i, j) = [i, i+1) x [j, j+1) is occupied    |
    |              | iff a disk meets its interior                                      |
    | Side channel | (x, y, vx, vy) float32: position in cells, velocity in cells per   |
    |              | time unit                                                          |
    | Obstacles    | `num_disks` ([4, 12]) disks, centres uniform in [0, 100]^2,        |
    |              | radii uniform in `radius` ([3, 10]); with `walls` (on) the         |
    |              | workspace edge is an obstacle too                                  |
    | Start        | (x, y) uniform in the workspace outside every disk                 |
    |              | (`start_free`; else anywhere, and a start inside a disk has        |
    |              | target 0); vx, vy independent, each a uniform magnitude in         |
    |              | `speed` ([1, 5]) with a random sign                                |
    | Target       | float32: the first t >= 0 at which (x, y) + t (vx, vy) enters an   |
    |              | open disk (analytic ray-circle root; a tangent ray only grazes)    |
    |              | or reaches the edge, capped at 100. With walls and speeds >= 1     |
    |              | per axis the edge is always reached by t = 100, which is the       |
    |              | paper's range [0, 100]; without walls, 100 means "no collision"    |
    | Distribution | measured (mean, std, the best grid-only and side-only RMSE):       |
    |              | docs/guides/problems.md                                            |
    | Symmetries   | the 8 of the square (`symmetries`): cells, position and            |
    |              | velocity move together (100 - x rounds to float32); target         |
    |              | unchanged                                                          |
    | Variants     | `col2d-v-paperbase-v1`: `num_disks` = (15, 25), calibrated to the  |
    |              | paper's Base cell (5.72; docs/results/paperbase.md)                |
    | Network      | C7/50-M2-C6/50-M2-C4/50-M2-F1000-F100 (Table I)                    |
    | Efficient    | `efficient` (beyond the paper):                                    |
    |              | C4/16s4n-C3/32p-M2-C3/64p-C3/64s2p-F200-F100, batch norm after the |
    |              | stem only (after every convolution it swamps mix-in's side         |
    |              | inputs); why, and its training FLOPs against the Table I network:  |
    |              | docs/guides/architectures.md                                       |

    Version history: v1, first version.
    """

    id: ClassVar[str] = "col2d-v-v1"
    name: ClassVar[str] = "Col 2D V"
    side_dim: ClassVar[int] = 4
    target_range: ClassVar[tuple[float, float]] = (0.0, 100.0)
    paper_errors: ClassVar[dict[str, float | None]] = {
        "activation": 2.20,
        "mixin": 2.82,
        "stack": 2.25,
        "kernel": None,
        "baseline": 5.72,
    }
    paper_stack_at: ClassVar[int] = 1  # Table II "*": stacked after the first pooling
    max_time: ClassVar[float] = 100.0  # fixed with the range, not a parameter
    symmetries: ClassVar[tuple[str, ...]] = SQUARE

    num_disks: tuple[int, int] = (4, 12)
    """Inclusive range of the number of disks per workspace."""
    radius: tuple[float, float] = (3.0, 10.0)
    """Range of disk radii, in cells."""
    speed: tuple[float, float] = (1.0, 5.0)
    """Range of |vx| and of |vy|, in cells per time unit."""
    walls: bool = True
    """The workspace edge is an obstacle too (else only disks, and the cap applies)."""
    start_free: bool = True
    """Start outside every disk (targets then > 0)."""

    def __post_init__(self):
        _check_range("num_disks", self.num_disks, 0, integer=True, high=MAX_DISKS)
        _check_range("radius", self.radius, 0.0)
        _check_range("speed", self.speed, 0.0)
        if self.speed[1] <= 0:
            raise UserError(f"speed must allow motion, got {self.speed}")

    def side_range(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.speed[1]
        return (
            np.array([0, 0, -v, -v], dtype=np.float32),
            np.array([_SIZE, _SIZE, v, v], dtype=np.float32),
        )

    def _transform(self, batch: Batch, element: np.ndarray) -> Batch:
        # Disks, walls (the square's edge) and straight motion are all mapped onto
        # themselves, so the time to the first hit is unchanged; position and velocity
        # turn together. 100 - x rounds to float32 (within 2**-18 cell), as any stored
        # float32 side channel does.
        side = square_transform_side(batch.side, element, size=float(_SIZE), points=(0,), vectors=(2,))
        return Batch(main=square_transform_grid(batch.main, element), side=side, target=batch.target.copy())

    def generate_with_disks(self, n, rng):
        centers, radii = sample_disks(n, rng, self.num_disks, self.radius)
        side, target = self.queries(centers, radii, rng)
        return Batch(main=rasterize(centers, radii), side=side, target=target), centers, radii

    def queries(self, centers: np.ndarray, radii: np.ndarray, rng: np.random.Generator):
        """Draw a start and a velocity for each obstacle set; return side (n, 4) float32
        and target (n,) float32."""
        n = len(centers)
        pos = (rng.random((n, 2)) * _SIZE).astype(np.float32)
        if self.start_free:
            while True:  # redraw starts that fell inside a disk
                d2 = ((pos[:, None, :].astype(np.float64) - centers) ** 2).sum(-1)
                bad = np.flatnonzero((d2 < radii**2).any(axis=1))
                if not len(bad):
                    break
                pos[bad] = (rng.random((len(bad), 2)) * _SIZE).astype(np.float32)
        magnitude = self.speed[0] + rng.random((n, 2)) * (self.speed[1] - self.speed[0])
        sign = np.where(rng.random((n, 2)) < 0.5, -1.0, 1.0)
        vel = (magnitude * sign).astype(np.float32)
        # Times from the stored float32 side channel, so a file's rows are exactly consistent.
        t = _first_hit_times(pos.astype(np.float64), vel.astype(np.float64), centers, radii, float(_SIZE), self.walls, self.max_time)
        return np.concatenate([pos, vel], axis=1), t.astype(np.float32)

    def draw(self, ax, batch: Batch, i: int) -> None:
        draw_grid(ax, batch.main[i])
        x, y, vx, vy = batch.side[i].astype(np.float64)
        t = float(batch.target[i])
        ax.plot([x, x + t * vx], [y, y + t * vy], color="tab:red", lw=2)
        ax.annotate("", xy=(x + 3 * vx, y + 3 * vy), xytext=(x, y), arrowprops=dict(arrowstyle="->", color="tab:red", lw=2))
        ax.plot(x, y, "o", mfc="none", mec="tab:red", mew=2, ms=10)
        ax.plot(x + t * vx, y + t * vy, "x", color="tab:blue", mew=2, ms=9)
        ax.set_title(f"t = {t:.1f} to collision")
        ax.set_xlabel("\u25cb start   arrow: 3 time units of motion   \u00d7 first collision", fontsize=8, color="0.4")


Col2DVPaperBase = register_variant(
    Col2DV,
    "Col2DVPaperBase",
    "col2d-v-paperbase-v1",
    name="Col 2D V (paper Base)",
    note=(
        "Calibrated (benchmarks/problem_stats.py) so that the best grid-only predictor's RMSE is about "
        "the paper's Base cell, 5.72: the grid alone hardly predicts a time that depends on a random "
        "start and direction (its RMSE is close to the constant guess's), so the calibration shortens "
        "the times themselves, with more disks."
    ),
    num_disks=(15, 25),
)
