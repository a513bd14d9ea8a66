"""Straight-line collision problems: exact labels against independent methods."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from sidechannel.errors import UserError
from sidechannel.problems import get_problem, list_problems, reference
from sidechannel.problems.base import parse_params
from sidechannel.problems.geometry import LATTICE, pick_free_cells, segments_hit
from sidechannel.problems.line_collision import _LineCollision

# The family's own problems (named variants have other balances).
LINE = [pid for pid in list_problems() if isinstance(get_problem(pid), _LineCollision) and get_problem(pid).variant_of is None]
E = 1 / LATTICE  # the smallest step on the end-point lattice


def hits(grid, p0, p1) -> bool:
    grid = np.asarray(grid, dtype=np.uint8)[None]
    return bool(segments_hit(grid, np.array([p0], float), np.array([p1], float))[0])


def visited(shape, p0, p1) -> set:
    """The cells whose interior the segment meets: occupy one cell at a time."""
    cells = set()
    for cell in np.ndindex(*shape):
        grid = np.zeros(shape, dtype=np.uint8)
        grid[cell] = 1
        if hits(grid, p0, p1):
            cells.add(cell)
    return cells


# --- hand-counted cases ------------------------------------------------------------------


def test_visited_cells_by_hand():
    # y = 0.5 + (x - 0.5) / 3 passes exactly through the corner (2, 1): a diagonal step.
    assert visited((4, 2), (0.5, 0.5), (3.5, 1.5)) == {(0, 0), (1, 0), (2, 1), (3, 1)}
    # Nudged up by one lattice step it crosses y = 1 before x = 2.
    assert visited((4, 2), (0.5, 0.5 + E), (3.5, 1.5 + E)) == {(0, 0), (1, 0), (1, 1), (2, 1), (3, 1)}
    # Horizontal, vertical and backwards segments.
    assert visited((4, 2), (3.5, 1.25), (0.25, 1.25)) == {(0, 1), (1, 1), (2, 1), (3, 1)}
    assert visited((2, 3), (1.5, 2.75), (1.5, 0.0)) == {(1, 0), (1, 1), (1, 2)}
    # 3D: the main diagonal of a 3-cube goes through corners only.
    assert visited((3, 3, 3), (0, 0, 3), (3, 3, 0)) == {(0, 0, 2), (1, 1, 1), (2, 2, 0)}


CENTRE = np.zeros((3, 3), dtype=np.uint8)
CENTRE[1, 1] = 1


@pytest.mark.parametrize(
    "p0, p1, expected, why",
    [
        ((0.5, 0.5), (2.5, 2.5), True, "through the middle"),
        ((0.0, 2.0), (2.0, 0.0), False, "touches only the corner (1, 1)"),
        ((1.0, 0.5), (1.0, 2.5), False, "slides along the left face"),
        ((0.5, 1.0), (2.5, 1.0), False, "slides along the bottom face"),
        ((0.5, 1.5), (1.0, 1.5), False, "ends on the left face"),
        ((0.5, 1.5), (1.0 + E, 1.5), True, "ends just inside"),
        ((1.25, 1.75), (1.5, 1.5), True, "lies inside the cell"),
        ((1.5, 1.5), (1.5, 1.5), True, "a point inside the cell"),
        ((1.0, 1.5), (1.0, 1.5), False, "a point on a face"),
        ((2.0, 2.0), (3.0, 3.0), False, "starts on the corner, leaves"),
        ((2.0, 2.0), (1.0 + E, 1.0 + E), True, "starts on the corner, enters"),
        ((0.0, 0.0), (3.0, 3.0), True, "the full diagonal"),
    ],
)
def test_single_cell_ties(p0, p1, expected, why):
    assert hits(CENTRE, p0, p1) is expected, why
    assert reference.segment_collides(CENTRE, p0, p1) is expected, why


def test_diagonal_gap_between_two_blocks_is_free():
    grid = np.zeros((2, 2), dtype=np.uint8)
    grid[0, 0] = grid[1, 1] = 1
    assert not hits(grid, (0.5, 1.5), (1.5, 0.5))  # squeezes through the shared corner
    assert hits(grid, (0.5, 1.5), (1.5, 0.5 + E))


def test_3d_edges_and_faces():
    grid = np.zeros((2, 2, 2), dtype=np.uint8)
    grid[1, 1, 1] = 1
    assert not hits(grid, (1.0, 1.0, 2.0), (1.0, 1.0, 0.0))  # along the cube's edge
    assert not hits(grid, (1.0, 1.5, 2.0), (1.0, 1.5, 0.0))  # along its face
    assert not hits(grid, (0.0, 2.0, 1.5), (2.0, 0.0, 1.5))  # across its edge at (1, 1, 1.5)
    assert not hits(grid, (0.0, 2.0, 2.0), (2.0, 0.0, 0.0))  # through its corner (1, 1, 1)
    assert hits(grid, (1.5, 1.5, 2.0), (1.5, 1.5, 0.0))
    assert hits(grid, (1.0 + E, 1.0 + E, 2.0), (1.0 + E, 1.0 + E, 0.0))


def test_off_lattice_points_are_refused():
    with pytest.raises(ValueError, match="LATTICE"):
        hits(CENTRE, (0.1, 0.2), (2.0, 2.0))


# --- generated examples against independent methods --------------------------------------


@pytest.mark.parametrize("pid, n", [("2d-block-v1", 3000), ("2d-indep-v1", 3000), ("3d-block-v1", 600)])
def test_labels_match_exact_slab_test(pid, n):
    problem = get_problem(pid)
    batch = problem.generate(n, np.random.default_rng(11))
    d = problem.side_dim // 2
    expected = [reference.segment_collides(g, s[:d], s[d:]) for g, s in zip(batch.main, batch.side)]
    np.testing.assert_array_equal(batch.target, np.array(expected, dtype=np.int64))


def test_ties_match_exact_slab_test():
    # End points on a half-cell lattice: segments through corners, along faces, ending
    # on faces are common here, unlike in generated data.
    rng = np.random.default_rng(5)
    for shape, n in [((6, 6), 3000), ((4, 4, 4), 800)]:
        grids = (rng.random((n, *shape)) < 0.3).astype(np.uint8)
        high = np.array(shape) * 2
        p0 = rng.integers(0, high + 1, size=(n, len(shape))) / 2
        p1 = rng.integers(0, high + 1, size=(n, len(shape))) / 2
        p1[: n // 4, 0] = p0[: n // 4, 0]  # a quarter of them axis-parallel
        fast = segments_hit(grids, p0, p1)
        slow = [reference.segment_collides(g, a, b) for g, a, b in zip(grids, p0, p1)]
        np.testing.assert_array_equal(fast, slow)
        assert 0.2 < fast.mean() < 0.9


def test_2d_labels_match_shapely():
    # A second, independent geometry: the segment's interior meets a cell's interior
    # (DE-9IM "T********") for some occupied cell.
    problem = get_problem("2d-block-v1")
    batch = problem.generate(3000, np.random.default_rng(12))
    seg, cell = np.nonzero(batch.main.reshape(len(batch), -1))
    i, j = np.unravel_index(cell, problem.grid_shape)
    boxes = shapely.box(i, j, i + 1, j + 1)
    s = batch.side.astype(np.float64)[seg]
    lines = shapely.linestrings(np.stack([s[:, :2], s[:, 2:]], axis=1))
    inside = shapely.relate_pattern(lines, boxes, "T********")
    expected = np.bincount(seg[inside], minlength=len(batch)) > 0
    np.testing.assert_array_equal(batch.target, expected.astype(np.int64))


def test_reference_generator_has_the_same_balance():
    # The per-example generator (the benchmark's baseline) draws the same distribution.
    for pid, n in [("2d-block-v1", 1500), ("3d-block-v1", 300)]:
        problem = get_problem(pid)
        fast = problem.generate(20000, np.random.default_rng(0)).target.mean()
        slow = reference.generate(problem, n, np.random.default_rng(0)).target.mean()
        assert abs(fast - slow) < 4 * np.sqrt(0.25 / n), (pid, fast, slow)


# --- sampling ----------------------------------------------------------------------------


def test_pick_free_cells_is_uniform_over_free_cells():
    free = np.zeros((20000, 10), dtype=bool)
    free[:, [1, 4, 5, 9]] = True
    free[-1] = False
    picked = pick_free_cells(free, np.random.default_rng(0).random(len(free)))
    assert picked[-1] == -1
    counts = np.bincount(picked[:-1], minlength=10)
    assert set(np.flatnonzero(counts)) == {1, 4, 5, 9}
    expected = (len(free) - 1) / 4
    chi2 = ((counts[[1, 4, 5, 9]] - expected) ** 2 / expected).sum()
    assert chi2 < 16.3  # p = 0.001 for 3 degrees of freedom


@pytest.mark.parametrize("pid", LINE)
def test_balance_and_end_points_in_free_cells(pid):
    # Shapes, dtypes, ranges and determinism: check_problem (tests/test_problems_check.py).
    problem = get_problem(pid)
    batch = problem.generate(5000, np.random.default_rng(1))
    d = len(problem.grid_shape)
    # Neither class dominates.
    assert 0.4 < batch.target.mean() < 0.6
    # End points lie strictly inside free cells (3D: in the free cell under / above them).
    start, goal = batch.side[:, :d].astype(np.float64), batch.side[:, d:].astype(np.float64)
    rows = np.arange(len(batch))
    if d == 2:
        for p in (start, goal):
            assert (p % 1 != 0).all()
            assert (batch.main[(rows, *np.floor(p).astype(int).T)] == 0).all()
    else:
        assert (start[:, 2] == 20).all() and (goal[:, 2] == 0).all()
        i, j = np.floor(start[:, :2]).astype(int).T
        assert (batch.main[rows, i, j, 19] == 0).all()
        i, j = np.floor(goal[:, :2]).astype(int).T
        assert (batch.main[rows, i, j, 0] == 0).all()


def test_obstacle_parameters_change_the_data():
    rng = np.random.default_rng(0)
    sparse = get_problem("2d-block-v1", num_boxes=1, box_size=(1, 1)).generate(2000, rng)
    assert (sparse.main.reshape(2000, -1).sum(1) == 1).all()  # exactly one cell: a hand count
    dense = get_problem("2d-indep-v1", density=0.5).generate(2000, rng)
    assert abs(dense.main.mean() - 0.5) < 0.01
    anywhere = get_problem("2d-indep-v1", density=0.5, endpoints_free=False).generate(2000, rng)
    cells = np.floor(anywhere.side[:, :2]).astype(int)
    assert anywhere.main[np.arange(2000), cells[:, 0], cells[:, 1]].any()  # some start in an obstacle


def test_bad_parameters_are_user_errors():
    with pytest.raises(UserError, match="box_size"):
        get_problem("2d-block-v1", box_size=(5, 2))
    with pytest.raises(UserError, match="density"):
        get_problem("2d-indep-v1", density=1.5)
    with pytest.raises(UserError, match="no parameter"):
        get_problem("3d-block-v1", radius=3)
    assert parse_params("2d-block", ["num_boxes=3", "box_size=1,4", "endpoints_free=false"]) == {
        "num_boxes": 3,
        "box_size": (1, 4),
        "endpoints_free": False,
    }
    with pytest.raises(UserError, match="type int"):
        parse_params("2d-block", ["num_boxes=many"])
