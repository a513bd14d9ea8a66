"""Slow, obviously right per-example versions of the problem generators.

The tests check the fast, vectorized generators against these functions, and
`benchmarks/generators.py` times them as the per-example baseline. Each works on one
example in plain Python, in exact arithmetic (fractions) where the label is exact, and
shares no code with the fast path beyond the problem's parameters.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from sidechannel.problems.base import Batch, Problem

# --- straight-line collision (2D Block, 2D Indep, 3D Block) ------------------------------


def segment_meets_open_box(p0, p1, lo, hi) -> bool:
    """Whether the closed segment p0 -> p1 has a point strictly inside the box lo < x < hi.

    Slab test in exact rationals: the times t in [0, 1] inside the box are the
    intersection of one open interval per axis."""
    t_lo, t_hi = None, None
    for a in range(len(p0)):
        x0 = Fraction(float(p0[a]))
        d = Fraction(float(p1[a])) - x0
        if d == 0:
            if not lo[a] < x0 < hi[a]:
                return False
            continue
        ta, tb = (lo[a] - x0) / d, (hi[a] - x0) / d
        ta, tb = min(ta, tb), max(ta, tb)
        t_lo = ta if t_lo is None else max(t_lo, ta)
        t_hi = tb if t_hi is None else min(t_hi, tb)
    if t_lo is None:
        return True  # a single point, inside the box on every axis
    return t_lo < t_hi and t_lo < 1 and t_hi > 0


def segment_collides(grid: np.ndarray, p0, p1) -> bool:
    """Whether the segment p0 -> p1 meets the interior of an occupied cell of `grid`,
    trying every occupied cell that the segment's bounding box can reach."""
    low = np.minimum(p0, p1)
    high = np.maximum(p0, p1)
    for cell in zip(*np.nonzero(grid)):
        cell = [int(c) for c in cell]
        if any(c + 1 < lo or c > hi for c, lo, hi in zip(cell, low, high)):
            continue
        if segment_meets_open_box(p0, p1, cell, [c + 1 for c in cell]):
            return True
    return False


def _boxes(problem: Problem, rng: np.random.Generator) -> np.ndarray:
    grid = np.zeros(problem.grid_shape, dtype=np.uint8)
    for _ in range(problem.num_boxes):
        sides = [int(rng.integers(problem.box_size[0], problem.box_size[1] + 1)) for _ in grid.shape]
        corner = [int(rng.integers(0, w - s + 1)) for w, s in zip(grid.shape, sides)]
        grid[tuple(slice(c, c + s) for c, s in zip(corner, sides))] = 1
    return grid


def _independent(problem: Problem, rng: np.random.Generator) -> np.ndarray:
    return (rng.random(problem.grid_shape) < problem.density).astype(np.uint8)


def _line_example(problem: Problem, rng: np.random.Generator):
    shape = problem.grid_shape
    dims = len(shape)
    while True:
        grid = _independent(problem, rng) if problem.id == "2d-indep-v1" else _boxes(problem, rng)
        if dims == 2:
            layers = (grid, grid)
        else:
            layers = (grid[:, :, -1], grid[:, :, 0])  # start above the top, goal below the bottom
        ends = []
        for layer in layers:
            cells = np.argwhere(layer == 0) if problem.endpoints_free else np.argwhere(layer >= 0)
            if not len(cells):
                break
            cell = cells[rng.integers(len(cells))]
            ends.append([float(c) + float(rng.integers(1, 2**16)) / 2**16 for c in cell])
        if len(ends) == 2:
            break
    start, goal = ends
    if dims == 3:
        start, goal = start + [float(shape[2])], goal + [0.0]
    return grid, start + goal, int(segment_collides(grid, start, goal))


# --- 2D collision time (Col 2D F, Col 2D V) ---------------------------------------------


def disk_raster(centers, radii, shape=(100, 100)) -> np.ndarray:
    """Cells whose interior meets an open disk: distance from the centre to the closed
    cell box (its nearest point, by clamping) below the radius."""
    grid = np.zeros(shape, dtype=np.uint8)
    for (cx, cy), r in zip(centers, radii):
        for i in range(shape[0]):
            for j in range(shape[1]):
                nx, ny = min(max(cx, i), i + 1), min(max(cy, j), j + 1)
                if (cx - nx) ** 2 + (cy - ny) ** 2 < r * r:
                    grid[i, j] = 1
    return grid


def in_some_disk(point, centers, radii) -> bool:
    return any(math.dist(point, c) < r for c, r in zip(centers, radii))


def path_steps_to_collision(path, k: int, centers, radii) -> int:
    """Walk the closed path from position k until a position lies inside a disk."""
    for j in range(len(path)):
        if in_some_disk(path[(k + j) % len(path)], centers, radii):
            return j
    return -1


def _segment_distance(c, a, b) -> float:
    """Distance from point c to the segment a -> b."""
    ab = (b[0] - a[0], b[1] - a[1])
    length2 = ab[0] ** 2 + ab[1] ** 2
    s = 0.0 if length2 == 0 else max(0.0, min(1.0, ((c[0] - a[0]) * ab[0] + (c[1] - a[1]) * ab[1]) / length2))
    return math.dist(c, (a[0] + s * ab[0], a[1] + s * ab[1]))


def ray_time_to_collision(p, v, centers, radii, *, size=100.0, walls=True, t_max=100.0, iters=60) -> float:
    """First time the point p + t v is in an open disk or, with walls, off the open
    workspace; t_max if never before. Bisection on "the swept segment [p, p + t v]
    comes closer to a centre than its radius, or its end is off the workspace", which
    only grows with t; accurate to t_max / 2**iters."""

    def hit(t: float) -> bool:
        end = (p[0] + t * v[0], p[1] + t * v[1])
        if walls and not (0 < end[0] < size and 0 < end[1] < size):
            return True
        return any(_segment_distance(c, p, end) < r for c, r in zip(centers, radii) if r > 0)

    if not hit(t_max):
        return t_max
    lo, hi = 0.0, t_max
    for _ in range(iters):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if hit(mid) else (mid, hi)
    return hi


def _disks(problem: Problem, rng: np.random.Generator):
    count = int(rng.integers(problem.num_disks[0], problem.num_disks[1] + 1))
    centers = [(float(rng.random()) * 100, float(rng.random()) * 100) for _ in range(count)]
    radii = [problem.radius[0] + float(rng.random()) * (problem.radius[1] - problem.radius[0]) for _ in range(count)]
    return centers, radii


def _raster_numpy(centers, radii, shape=(100, 100)) -> np.ndarray:
    # The same clamp test as `disk_raster`, one disk at a time over the whole grid.
    i = np.arange(shape[0])[:, None]
    j = np.arange(shape[1])[None, :]
    grid = np.zeros(shape, dtype=bool)
    for (cx, cy), r in zip(centers, radii):
        dx = cx - np.clip(cx, i, i + 1)
        dy = cy - np.clip(cy, j, j + 1)
        grid |= dx**2 + dy**2 < r * r
    return grid.astype(np.uint8)


def _col2d_f_example(problem: Problem, rng: np.random.Generator):
    path = [tuple(p) for p in problem.path]
    while True:
        centers, radii = _disks(problem, rng)
        blocked = [in_some_disk(p, centers, radii) for p in path]
        starts = [k for k, b in enumerate(blocked) if not b] if problem.start_free else list(range(len(path)))
        if any(blocked) and starts:
            break
    k = starts[int(rng.integers(len(starts)))]
    return _raster_numpy(centers, radii), list(path[k]), float(path_steps_to_collision(path, k, centers, radii))


def _col2d_v_example(problem: Problem, rng: np.random.Generator):
    centers, radii = _disks(problem, rng)
    while True:
        p = (float(rng.random()) * 100, float(rng.random()) * 100)
        if not problem.start_free or not in_some_disk(p, centers, radii):
            break
    lo, hi = problem.speed
    v = tuple((lo + float(rng.random()) * (hi - lo)) * (1 if rng.random() < 0.5 else -1) for _ in range(2))
    t = ray_time_to_collision(p, v, centers, radii, walls=problem.walls, t_max=problem.max_time)
    return _raster_numpy(centers, radii), [*p, *v], t


_EXAMPLE = {
    "2d-block-v1": _line_example,
    "2d-indep-v1": _line_example,
    "3d-block-v1": _line_example,
    "col2d-f-v1": _col2d_f_example,
    "col2d-v-v1": _col2d_v_example,
}


def generate(problem: Problem, n: int, rng: np.random.Generator) -> Batch:
    """`problem.generate` written one example at a time: the same distribution and the
    same label definition, though not the same random stream."""
    rows = [_EXAMPLE[problem.id](problem, rng) for _ in range(n)]
    return Batch(
        main=np.stack([r[0] for r in rows]).astype(np.uint8),
        side=np.array([r[1] for r in rows], dtype=np.float32),
        target=np.array([r[2] for r in rows], dtype=problem.task.target_dtype),
    )
