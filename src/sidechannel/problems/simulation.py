"""Simulation connectivity prediction (paper Section IV-b, Table I, Fig. 7).

Can a point mass, pulled toward the goal and sliding without friction along fixed
triangular obstacles, reach the goal from the start, or does it settle in a local
minimum? The simulation is exact and event-driven: the motion is piecewise straight
(toward the goal, or along one obstacle edge), so instead of time steps it jumps from
one contact event to the next, and the label does not depend on a step size.

Dynamics (the overdamped "generalised damper" of compliant motion; the paper gives
none): the velocity is the unit vector toward the goal projected onto the directions
that do not enter an obstacle, i.e. the admissible direction closest to it. In free
space the point moves straight toward the goal. Against an edge it slides along the
edge; because the pull's normal component is constant along a straight edge, it stays
in contact until the edge ends (a convex corner: it leaves the obstacle or turns onto
the next edge), another obstacle's edge cuts across its way (a concave corner where
triangles overlap, or a wall), or it reaches the point of the edge nearest to the goal,
where the projected pull vanishes: it has settled. The same projection decides every
corner, so overlapping triangles and the workspace walls need no special case.

The kernels are serial numba loops over examples: the dataset writer runs generators
in forked worker processes, and numba's OpenMP thread pool does not survive a fork.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numba
import numpy as np

from sidechannel.errors import UserError
from sidechannel.problems.base import Batch, Problem, draw_grid, register_problem, register_variant
from sidechannel.problems.geometry import pick_free_cells
from sidechannel.problems.symmetry import SQUARE, square_transform_grid, square_transform_side
from sidechannel.tasks import CLASSIFICATION, Task

REACHED, SETTLED, BUDGET = 1, 0, 2  # outcomes of one simulation; only REACHED is label 1

_TOL = 1e-9  # cells: contact distance, and the least length of an event step
_EPS = 1e-12  # direction cosines below this are zero (tangent, or no pull left)
_WALL = 1000.0  # the walls are huge triangles outside the square
MAX_TRIANGLES = 1000  # a generator chunk holds (rows, triangles, 3, 2) vertices: bounded memory
MAX_EVENTS = 1_000_000  # contact events per simulation: bounded time


def _walls(size: float) -> np.ndarray:
    """(4, 3, 2) triangles whose inner edges are the four sides of [0, size]^2."""
    s, w, m = size, _WALL, size / 2
    return np.array(
        [
            [[-w, 0.0], [s + w, 0.0], [m, -w]],
            [[s + w, s], [-w, s], [m, s + w]],
            [[0.0, s + w], [0.0, -w], [-w, m]],
            [[s, -w], [s, s + w], [s + w, m]],
        ]
    )


@numba.njit(cache=True)
def _ccw(tri):
    """Copy of a (3, 2) triangle with counter-clockwise vertices."""
    out = tri.copy()
    cross = (tri[1, 0] - tri[0, 0]) * (tri[2, 1] - tri[0, 1]) - (tri[1, 1] - tri[0, 1]) * (tri[2, 0] - tri[0, 0])
    if cross < 0.0:
        out[1, :] = tri[2, :]
        out[2, :] = tri[1, :]
    return out


@numba.njit(cache=True)
def _edge_tables(tris):
    """Per edge e of triangle t (from vertex e to e+1, CCW): start a, unit direction u,
    length L and inward unit normal nrm. tris (m, 3, 2) -> arrays (m, 3, 2), (m, 3)."""
    m = tris.shape[0]
    a = np.empty((m, 3, 2))
    u = np.empty((m, 3, 2))
    nrm = np.empty((m, 3, 2))
    length = np.empty((m, 3))
    for t in range(m):
        tri = _ccw(tris[t])
        for e in range(3):
            x0, y0 = tri[e, 0], tri[e, 1]
            x1, y1 = tri[(e + 1) % 3, 0], tri[(e + 1) % 3, 1]
            L = math.hypot(x1 - x0, y1 - y0)
            a[t, e, 0], a[t, e, 1] = x0, y0
            u[t, e, 0], u[t, e, 1] = (x1 - x0) / L, (y1 - y0) / L
            nrm[t, e, 0], nrm[t, e, 1] = -(y1 - y0) / L, (x1 - x0) / L  # left of a CCW edge
            length[t, e] = L
    return a, u, nrm, length


@numba.njit(cache=True)
def _blocked(vx, vy, px, py, a, nrm, contact):
    """True iff moving from p along v enters a triangle that p touches: v points
    strictly inside every edge of that triangle that p lies on."""
    for t in range(a.shape[0]):
        if not contact[t]:
            continue
        inside = True
        for e in range(3):
            s = nrm[t, e, 0] * (px - a[t, e, 0]) + nrm[t, e, 1] * (py - a[t, e, 1])
            if s <= _TOL and nrm[t, e, 0] * vx + nrm[t, e, 1] * vy <= _EPS:
                inside = False
                break
        if inside:
            return True
    return False


@numba.njit(cache=True)
def _first_crossing(px, py, vx, vy, smax, a, u, length, skip_t, skip_e):
    """Least s in (_TOL, smax) at which p + s v meets an edge (other than the one being
    slid along, skip_t/skip_e), or smax if none."""
    best = smax
    for t in range(a.shape[0]):
        for e in range(3):
            if t == skip_t and e == skip_e:
                continue
            ux, uy = u[t, e, 0], u[t, e, 1]
            den = vx * uy - vy * ux  # cross(v, u)
            if abs(den) < 1e-15:
                continue  # parallel: a collinear touch is no crossing
            wx, wy = a[t, e, 0] - px, a[t, e, 1] - py
            s = (wx * uy - wy * ux) / den  # along v
            w = (wx * vy - wy * vx) / den  # along the edge
            if _TOL < s < best and -_TOL <= w <= length[t, e] + _TOL:
                best = s
    return best


@numba.njit(cache=True)
def simulate_one(tris, start, goal, max_events, path):
    """Run one simulation. tris (m, 3, 2) obstacles (walls included), start/goal (2,).

    Writes the visited points (the corners of the piecewise-straight trajectory) into
    path (max_events + 1, 2) and returns (outcome, number of points)."""
    a, u, nrm, length = _edge_tables(tris)
    m = tris.shape[0]
    contact = np.zeros(m, dtype=np.bool_)
    px, py = start[0], start[1]
    gx, gy = goal[0], goal[1]
    path[0, 0], path[0, 1] = px, py
    npts = 1
    for _ in range(max_events):
        dx, dy = gx - px, gy - py
        dist = math.hypot(dx, dy)
        if dist <= _TOL:
            return REACHED, npts
        dx, dy = dx / dist, dy / dist
        # Which triangles does p touch (lie on the boundary of, within _TOL)?
        for t in range(m):
            lo = 1e300
            for e in range(3):
                s = nrm[t, e, 0] * (px - a[t, e, 0]) + nrm[t, e, 1] * (py - a[t, e, 1])
                lo = min(lo, s)
            contact[t] = -_TOL <= lo <= _TOL
        if not _blocked(dx, dy, px, py, a, nrm, contact):
            s = _first_crossing(px, py, dx, dy, dist, a, u, length, -1, -1)
            if s >= dist:
                path[npts, 0], path[npts, 1] = gx, gy
                return REACHED, npts + 1
            px, py = px + s * dx, py + s * dy
        else:
            # Admissible direction closest to the pull: the best edge direction at p that
            # runs along its edge (not off its end) and enters no touched triangle.
            best, bt, be, bsign, bahead = _EPS, -1, -1, 0.0, 0.0
            for t in range(m):
                if not contact[t]:
                    continue
                for e in range(3):
                    s = nrm[t, e, 0] * (px - a[t, e, 0]) + nrm[t, e, 1] * (py - a[t, e, 1])
                    if s > _TOL:
                        continue
                    along = u[t, e, 0] * (px - a[t, e, 0]) + u[t, e, 1] * (py - a[t, e, 1])
                    for sign in (1.0, -1.0):
                        ahead = length[t, e] - along if sign > 0 else along
                        if ahead <= _TOL:
                            continue
                        rx, ry = sign * u[t, e, 0], sign * u[t, e, 1]
                        pull = dx * rx + dy * ry
                        if pull > best and not _blocked(rx, ry, px, py, a, nrm, contact):
                            best, bt, be, bsign, bahead = pull, t, e, sign, ahead
            if bt < 0:
                return SETTLED, npts  # no admissible direction makes progress
            rx, ry = bsign * u[bt, be, 0], bsign * u[bt, be, 1]
            foot = dist * best  # distance along the edge to the point nearest the goal
            smax = min(foot, bahead)
            s = _first_crossing(px, py, rx, ry, smax, a, u, length, bt, be)
            px, py = px + s * rx, py + s * ry
            if s == foot:
                path[npts, 0], path[npts, 1] = px, py
                return SETTLED, npts + 1
        path[npts, 0], path[npts, 1] = px, py
        npts += 1
    return BUDGET, npts


@numba.njit(cache=True)
def _simulate_batch(tris, count, walls, start, goal, max_events):
    n = tris.shape[0]
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        k = count[i]
        obst = np.empty((k + walls.shape[0], 3, 2))
        obst[:k] = tris[i, :k]
        obst[k:] = walls
        path = np.empty((max_events + 1, 2))
        out[i], _ = simulate_one(obst, start[i], goal[i], max_events, path)
    return out


def simulate(
    tris: np.ndarray, count: np.ndarray, start: np.ndarray, goal: np.ndarray, *, size: float = 100.0, max_events: int = 1000
) -> np.ndarray:
    """Outcomes (REACHED / SETTLED / BUDGET) for a batch: tris (n, K, 3, 2) of which the
    first count[i] are used, start/goal (n, 2). The square [0, size]^2 is walled."""
    return _simulate_batch(
        np.ascontiguousarray(tris, dtype=np.float64),
        np.ascontiguousarray(count, dtype=np.int64),
        _walls(size),
        np.ascontiguousarray(start, dtype=np.float64),
        np.ascontiguousarray(goal, dtype=np.float64),
        max_events,
    )


def trajectory(
    tris: np.ndarray, start: np.ndarray, goal: np.ndarray, *, size: float = 100.0, max_events: int = 1000
) -> tuple[int, np.ndarray]:
    """One simulation with its trajectory: tris (k, 3, 2) -> (outcome, (points, 2))."""
    obst = np.concatenate([np.asarray(tris, dtype=np.float64).reshape(-1, 3, 2), _walls(size)])
    path = np.empty((max_events + 1, 2))
    outcome, npts = simulate_one(obst, np.asarray(start, np.float64), np.asarray(goal, np.float64), max_events, path)
    return int(outcome), path[:npts].copy()


@numba.njit(cache=True)
def rasterize_triangles(occ, tris, count):
    """Mark every cell whose interior meets the interior of a triangle (conservative).

    occ (n, W0, W1) uint8 in place; tris (n, K, 3, 2), first count[i] used. Separating
    axes: the two grid axes and the three edge normals; open sets are disjoint iff their
    projections on one of these axes are (touching counts as disjoint)."""
    n = occ.shape[0]
    w0, w1 = occ.shape[1], occ.shape[2]
    for i in range(n):
        for k in range(count[i]):
            tri = tris[i, k]
            xmin = min(tri[0, 0], tri[1, 0], tri[2, 0])
            xmax = max(tri[0, 0], tri[1, 0], tri[2, 0])
            ymin = min(tri[0, 1], tri[1, 1], tri[2, 1])
            ymax = max(tri[0, 1], tri[1, 1], tri[2, 1])
            i0, i1 = max(int(math.floor(xmin)), 0), min(int(math.ceil(xmax)), w0)
            j0, j1 = max(int(math.floor(ymin)), 0), min(int(math.ceil(ymax)), w1)
            for cx in range(i0, i1):
                if not (xmin < cx + 1 and cx < xmax):
                    continue
                for cy in range(j0, j1):
                    if not (ymin < cy + 1 and cy < ymax):
                        continue
                    overlap = True
                    for e in range(3):
                        nx = tri[(e + 1) % 3, 1] - tri[e, 1]
                        ny = tri[e, 0] - tri[(e + 1) % 3, 0]
                        # Triangle's projection on the normal: the edge's own value and
                        # the opposite vertex's.
                        t_edge = nx * tri[e, 0] + ny * tri[e, 1]
                        t_opp = nx * tri[(e + 2) % 3, 0] + ny * tri[(e + 2) % 3, 1]
                        tlo, thi = min(t_edge, t_opp), max(t_edge, t_opp)
                        c00 = nx * cx + ny * cy
                        blo = c00 + min(nx, 0.0) + min(ny, 0.0)
                        bhi = c00 + max(nx, 0.0) + max(ny, 0.0)
                        if thi <= blo or bhi <= tlo:
                            overlap = False
                            break
                    if overlap:
                        occ[i, cx, cy] = 1


@dataclass(frozen=True)
class SimulationBatch(Batch):
    """A `Batch` that also keeps the exact triangles (n, K, 3, 2), for pictures and
    checks; dataset files store only main, side and target."""

    triangles: np.ndarray | None = None


def _triangles(n: int, k: int, rng: np.random.Generator, size: float, radius: tuple[float, float], jitter: float) -> np.ndarray:
    """(n, k, 3, 2) triangles inscribed in circles: centre uniform in the square, radius
    uniform in `radius`, vertices at 120 degrees apart plus a uniform angle jitter."""
    centre = rng.random((n, k, 1, 2)) * size
    r = rng.uniform(radius[0], radius[1], size=(n, k, 1))
    base = rng.random((n, k, 1)) * (2 * np.pi)
    ang = base + np.arange(3) * (2 * np.pi / 3) + rng.uniform(-jitter, jitter, size=(n, k, 3))
    return centre + r[..., None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


@register_problem
@dataclass(frozen=True)
class Simulation(Problem):
    """Simulation: does a point mass sliding along obstacles reach the goal? (Fig. 7)

    | Item         | Value                                                                  |
    |--------------|------------------------------------------------------------------------|
    | Main channel | (100, 100) uint8, 1 = occupied; cell (i, j) is [i, i+1) x [j, j+1); a  |
    |              | cell is occupied iff its interior meets a triangle's interior          |
    |              | (conservative)                                                         |
    | Side channel | (x0, y0, x1, y1) float32 in cells, start then goal, in [0, 100]        |
    | Workspace    | the square [0, 100]^2, bounded by frictionless walls                   |
    | Obstacles    | `num_triangles` (22) triangles; they may overlap and cross the walls.  |
    |              | Each is inscribed in a circle: centre uniform in the square, radius    |
    |              | uniform in `radius` ([6, 16]) cells, vertices 120 deg apart from a     |
    |              | uniform angle, each jittered uniformly by +-`jitter` (30 deg), so      |
    |              | every angle is 30..90 deg                                              |
    | Start, goal  | independent, uniform over the free cells (hence outside every          |
    |              | triangle), rounded to float32 before simulating                        |
    | Dynamics     | overdamped compliant motion at unit speed: the velocity is the unit    |
    |              | pull toward the goal projected onto the admissible directions (those   |
    |              | entering no obstacle), i.e. frictionless sliding along edges; no       |
    |              | inertia                                                                |
    | Integration  | exact and event-driven, no time step: straight moves from one event    |
    |              | (hit an edge, reach an edge's end, meet a crossing edge, reach the     |
    |              | edge point nearest the goal) to the next; contact tolerance 1e-9 cell  |
    | Settled      | no admissible direction has a positive pull: on an edge at the point   |
    |              | nearest the goal, or in a concave corner (overlapping triangles, a     |
    |              | triangle and a wall, two walls)                                        |
    | Step budget  | `max_events` (1000) events; exhausting it counts as not reached        |
    | Target       | int64: 1 iff the point reaches the goal, 0 iff it settles              |
    | Guarantee    | a start-goal segment that meets no triangle is always 1                |
    | Balance      | about half reached (defaults); measured, with the best grid-only       |
    |              | error: docs/guides/problems.md                                         |
    | Symmetries   | the 8 of the square (`symmetries`): cells, start, goal and walls       |
    |              | move together (100 - x rounds to float32); label unchanged             |
    | Variants     | `simulation-paperbase-v1`: `num_triangles` = 110, `radius` = (2, 5),   |
    |              | calibrated to the paper's Base cell (47.0%; docs/results/paperbase.md) |
    | Network      | C15/50-M2-C14/30-M3-C5/20-M2-F100-F100 (Table I)                       |
    | Efficient    | `efficient` (beyond the paper):                                        |
    |              | C4/16s4n-C3/32p-M2-C3/64p-C3/64s2p-F100-F100, batch norm after the     |
    |              | stem only (after every convolution it swamps mix-in's side inputs);    |
    |              | why, and its training FLOPs against the Table I network:               |
    |              | docs/guides/architectures.md                                           |

    Version history: v1, first version.
    """

    id: ClassVar[str] = "simulation-v1"
    name: ClassVar[str] = "Simulation"
    grid_shape: ClassVar[tuple[int, ...]] = (100, 100)
    side_dim: ClassVar[int] = 4
    task: ClassVar[Task] = CLASSIFICATION
    num_classes: ClassVar[int] = 2
    target_range: ClassVar[tuple[float, float]] = (0.0, 1.0)
    spec: ClassVar[str] = "C15/50-M2-C14/30-M3-C5/20-M2-F100-F100"
    # Beyond the paper: Col 2D's efficient network with Table I's F100-F100 head.
    specs: ClassVar[dict[str, str]] = {"efficient": "C4/16s4n-C3/32p-M2-C3/64p-C3/64s2p-F100-F100"}
    paper_errors: ClassVar[dict[str, float | None]] = {
        "activation": 0.239,
        "mixin": 0.268,
        "stack": 0.350,
        "kernel": None,
        "baseline": 0.470,
    }
    symmetries: ClassVar[tuple[str, ...]] = SQUARE
    # An edge a -> b is a compliant motion, valid iff released at a, pulled toward b, the
    # point reaches b (label 1); the motion from b to a is another one.
    plannable: ClassVar[bool] = True
    valid_class: ClassVar[int] = REACHED
    directed: ClassVar[bool] = True

    num_triangles: int = 22
    """Triangles per example (they may overlap)."""
    radius: tuple[float, float] = (6.0, 16.0)
    """Range of each triangle's circumradius, in cells."""
    jitter: float = 30.0
    """Largest angular offset of a vertex from the equilateral position, in degrees (< 60)."""
    max_events: int = 1000
    """Contact events simulated before giving up (counted as not reached)."""

    def __post_init__(self):
        if not 0 <= self.num_triangles <= MAX_TRIANGLES:
            raise UserError(f"num_triangles must be in [0, {MAX_TRIANGLES}], got {self.num_triangles}")
        if not 0 < self.radius[0] <= self.radius[1]:
            raise UserError(f"radius must be (min, max) with 0 < min <= max, got {self.radius}")
        if not 0 <= self.jitter < 60:
            raise UserError(f"jitter must be in [0, 60) degrees, got {self.jitter}")
        if not 1 <= self.max_events <= MAX_EVENTS:
            raise UserError(f"max_events must be in [1, {MAX_EVENTS}], got {self.max_events}")

    def side_range(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(4, dtype=np.float32), np.full(4, self.grid_shape[0], dtype=np.float32)

    def obstacles(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Triangles (n, K, 3, 2) float64 in cells and their grids (n, 100, 100) uint8."""
        size = float(self.grid_shape[0])
        tris = _triangles(n, self.num_triangles, rng, size, self.radius, np.deg2rad(self.jitter))
        occ = np.zeros((n, *self.grid_shape), dtype=np.uint8)
        rasterize_triangles(occ, tris, np.full(n, self.num_triangles, dtype=np.int64))
        return tris, occ

    def endpoints(self, occ: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start, goal (n, 2) uniform in free cells, as float32 values held in float64,
        and a mask of grids without a free cell (to be redrawn)."""
        n = len(occ)
        free = occ.reshape(n, -1) == 0
        pts, bad = [], np.zeros(n, dtype=bool)
        for _ in range(2):
            cell = pick_free_cells(free, rng.random(n))
            bad |= cell < 0
            ij = np.stack(np.unravel_index(np.maximum(cell, 0), self.grid_shape), axis=-1)
            # float32 side channel: round first so the simulated point is the stored one;
            # the offset stays strictly inside the cell after rounding.
            pts.append((ij + rng.uniform(1e-3, 1 - 1e-3, size=(n, 2))).astype(np.float32).astype(np.float64))
        return pts[0], pts[1], bad

    def generate(self, n: int, rng: np.random.Generator) -> Batch:
        tris, occ = self.obstacles(n, rng)
        start, goal, bad = self.endpoints(occ, rng)
        for _ in range(100):
            if not bad.any():
                break
            rows = np.flatnonzero(bad)  # no free cell at all: draw those obstacles again
            tris[rows], occ[rows] = self.obstacles(len(rows), rng)
            start[rows], goal[rows], bad[rows] = self.endpoints(occ[rows], rng)
        else:
            raise UserError(f"{self.id}: the triangles keep filling the whole grid; use fewer or smaller ones")
        outcome = self.simulate(tris, start, goal)
        side = np.concatenate([start, goal], axis=1).astype(np.float32)
        return SimulationBatch(main=occ, side=side, target=(outcome == REACHED).astype(np.int64), triangles=tris)

    def _transform(self, batch: Batch, element: np.ndarray) -> Batch:
        # The pull toward the goal, the projection onto admissible directions and the
        # square's walls are all invariant under its symmetries (a mirror flips triangle
        # orientation, which the dynamics normalize). Triangles are not kept: the result
        # is a plain Batch.
        side = square_transform_side(batch.side, element, size=float(self.grid_shape[0]), points=(0, 2))
        return Batch(main=square_transform_grid(batch.main, element), side=side, target=batch.target.copy())

    def simulate(self, tris: np.ndarray, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Outcomes (n,) for triangles (n, K, 3, 2) and start/goal (n, 2) in cells."""
        count = np.full(len(tris), tris.shape[1], dtype=np.int64)
        return simulate(tris, count, start, goal, size=float(self.grid_shape[0]), max_events=self.max_events)

    def edges_valid(self, grid, obstacles, a, b):
        """`obstacles`: the scene's triangles (K, 3, 2)."""
        return self.simulate(np.broadcast_to(obstacles, (len(a), *obstacles.shape)), a, b) == REACHED

    def edge_motion(self, obstacles, a, b):
        return trajectory(obstacles, a, b, size=float(self.grid_shape[0]), max_events=self.max_events)[1]

    def draw(self, ax, batch: Batch, i: int) -> None:
        """Fig. 7: the grid, the triangles and the simulated trajectory when the batch
        has them (a fresh `generate`), start (circle) and goal (square), the label."""
        w = self.grid_shape[0]
        draw_grid(ax, batch.main[i], vmax=1.6)
        start, goal = batch.side[i, :2].astype(np.float64), batch.side[i, 2:].astype(np.float64)
        reached = bool(batch.target[i])
        color = "tab:green" if reached else "tab:red"
        tris = getattr(batch, "triangles", None)
        if tris is not None:
            for tri in tris[i]:
                ax.fill(tri[:, 0], tri[:, 1], facecolor="none", edgecolor="black", lw=0.7)
            _, path = trajectory(tris[i], start, goal, size=float(w), max_events=self.max_events)
            ax.plot(path[:, 0], path[:, 1], "-", color=color, lw=2)
        else:
            ax.plot([start[0], goal[0]], [start[1], goal[1]], ":", color=color, lw=1)
        ax.plot(*start, "o", color=color, ms=8, mec="black")
        ax.plot(*goal, "s", color=color, ms=8, mec="black")
        ax.set_title("reached" if reached else "settled", color=color)


SimulationPaperBase = register_variant(
    Simulation,
    "SimulationPaperBase",
    "simulation-paperbase-v1",
    name="Simulation (paper Base)",
    note=(
        "Calibrated (benchmarks/problem_stats.py) so that the best grid-only predictor errs about as "
        "much as the paper's Base cell, 47.0%: many small triangles make every grid look alike, so "
        "the grid alone tells less."
    ),
    num_triangles=110,
    radius=(2.0, 5.0),
)
