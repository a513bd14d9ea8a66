"""Symmetries of the problems: for every problem with a group and every element, the
transformed example's label equals the label that the problem's own exact method gives
on the transformed scene (the boxes, cells, disks or triangles moved by the element's
matrix, then rasterized and labelled again), and the transformed grid is the
rasterization of the transformed scene. Plus the group axioms and the refusals."""

from __future__ import annotations

import numpy as np
import pytest

from sidechannel.errors import UserError
from sidechannel.problems import get_problem, list_problems
from sidechannel.problems.col2d import _first_hit_times, rasterize
from sidechannel.problems.geometry import segments_hit
from sidechannel.problems.simulation import REACHED, rasterize_triangles
from sidechannel.problems.symmetry import SQUARE, SQUARE_MATRICES, square_compose, square_inverse

ELEMENTS = list(range(len(SQUARE)))


def move_points(points: np.ndarray, g: int, size: float) -> np.ndarray:
    """(..., D) points -> the element's image: size/2 + A (p - size/2) on the first two
    coordinates, by matrix product (independent of the library's index bookkeeping)."""
    out = np.array(points, dtype=np.float64)
    c = size / 2
    out[..., :2] = (points[..., :2] - c) @ SQUARE_MATRICES[g].T + c
    return out


def move_boxes(lo: np.ndarray, hi: np.ndarray, g: int, size: float):
    """Cell-range boxes (n, B, D): move both corners, take the new per-axis min and max."""
    a, b = move_points(lo.astype(float), g, size), move_points(hi.astype(float), g, size)
    return np.minimum(a, b).round().astype(np.int64), np.maximum(a, b).round().astype(np.int64)


@pytest.mark.parametrize("pid, n", [("2d-block-v1", 3000), ("3d-block-v1", 1000)])
@pytest.mark.parametrize("g", ELEMENTS)
def test_block_labels_are_invariant(pid, n, g):
    problem = get_problem(pid)
    batch, (lo, hi) = problem.generate_with_scene(n, np.random.default_rng(g))
    dims = len(problem.grid_shape)
    size = problem.grid_shape[0]
    moved = problem.transform(batch, g)
    grid = problem.paint(move_boxes(lo, hi, g, size))
    np.testing.assert_array_equal(moved.main, grid)
    start = move_points(batch.side[:, :dims].astype(float), g, size)
    goal = move_points(batch.side[:, dims:].astype(float), g, size)
    np.testing.assert_array_equal(moved.side, np.concatenate([start, goal], axis=1))  # exact, on the lattice
    np.testing.assert_array_equal(segments_hit(grid, start, goal), moved.target.astype(bool))
    assert moved.target.dtype == np.int64 and (moved.target == batch.target).all()
    if g:  # the scene really moved
        assert (moved.main != batch.main).any()


@pytest.mark.parametrize("g", ELEMENTS)
def test_indep_labels_are_invariant(g):
    problem = get_problem("2d-indep-v1")
    batch = problem.generate(3000, np.random.default_rng(g))
    moved = problem.transform(batch, g)
    # The scene is the set of occupied cells: move each cell's centre.
    e, i, j = np.nonzero(batch.main)
    centre = move_points(np.column_stack([i, j]) + 0.5, g, 20.0)
    grid = np.zeros_like(batch.main)
    grid[(e, *np.floor(centre).astype(int).T)] = 1
    np.testing.assert_array_equal(moved.main, grid)
    start = move_points(batch.side[:, :2].astype(float), g, 20.0)
    goal = move_points(batch.side[:, 2:].astype(float), g, 20.0)
    np.testing.assert_array_equal(moved.side, np.concatenate([start, goal], axis=1))
    np.testing.assert_array_equal(segments_hit(grid, start, goal), moved.target.astype(bool))


@pytest.mark.parametrize("g", ELEMENTS)
def test_col2d_v_times_are_invariant(g):
    problem = get_problem("col2d-v-v1")
    batch, centers, radii = problem.generate_with_disks(2000, np.random.default_rng(g))
    moved = problem.transform(batch, g)
    centers = move_points(centers, g, 100.0)
    np.testing.assert_array_equal(moved.main, rasterize(centers, radii))
    pos = move_points(batch.side[:, :2].astype(float), g, 100.0)
    vel = batch.side[:, 2:].astype(float) @ SQUARE_MATRICES[g].T
    np.testing.assert_allclose(moved.side[:, :2], pos, atol=2**-17)  # float32 rounding of 100 - x
    np.testing.assert_array_equal(moved.side[:, 2:], vel)
    t = _first_hit_times(
        moved.side[:, :2].astype(float), moved.side[:, 2:].astype(float), centers, radii, 100.0, problem.walls, problem.max_time
    )
    np.testing.assert_allclose(t, moved.target, atol=1e-3)
    assert (moved.target == batch.target).all()


@pytest.mark.parametrize("g", ELEMENTS)
def test_simulation_labels_are_invariant(g):
    problem = get_problem("simulation-v1")
    batch = problem.generate(500, np.random.default_rng(g))
    moved = problem.transform(batch, g)
    tris = move_points(batch.triangles, g, 100.0)  # a mirror reverses vertex order: allowed
    grid = np.zeros_like(batch.main)
    rasterize_triangles(grid, tris, np.full(len(tris), tris.shape[1], dtype=np.int64))
    np.testing.assert_array_equal(moved.main, grid)
    start, goal = moved.side[:, :2].astype(float), moved.side[:, 2:].astype(float)
    np.testing.assert_allclose(start, move_points(batch.side[:, :2].astype(float), g, 100.0), atol=2**-17)
    np.testing.assert_array_equal((problem.simulate(tris, start, goal) == REACHED).astype(np.int64), moved.target)


# --- the group ----------------------------------------------------------------------------


def test_square_group_table():
    # Eight distinct elements, identity first, closed under composition, each with an inverse.
    assert len({m.tobytes() for m in SQUARE_MATRICES}) == 8 and SQUARE[0] == "identity"
    np.testing.assert_array_equal(SQUARE_MATRICES[0], np.eye(2))
    for g in ELEMENTS:
        assert square_compose(g, square_inverse(g)) == 0 == square_compose(square_inverse(g), g)
        for h in ELEMENTS:
            np.testing.assert_array_equal(SQUARE_MATRICES[square_compose(g, h)], SQUARE_MATRICES[g] @ SQUARE_MATRICES[h])
    # Names match the matrices: rot90 is counter-clockwise, rot90 twice is rot180, etc.
    rot90 = SQUARE.index("rot90")
    assert SQUARE[square_compose(rot90, rot90)] == "rot180"
    assert SQUARE[square_compose(rot90, square_compose(rot90, rot90))] == "rot270"
    assert SQUARE[square_compose(SQUARE.index("flip_x"), SQUARE.index("flip_y"))] == "rot180"
    np.testing.assert_array_equal(SQUARE_MATRICES[rot90] @ [1, 0], [0, 1])


WITH_GROUP = [pid for pid in list_problems() if get_problem(pid).symmetries]


def test_every_problem_declares_its_group():
    # The line, disk-ray and sliding problems are square-symmetric; the fixed paths are not.
    for pid in list_problems():
        expected = SQUARE if not pid.startswith(("col2d-f", "col-arm", "toy")) else ()
        assert get_problem(pid).symmetries == expected, pid


@pytest.mark.parametrize("pid", WITH_GROUP)
def test_transforms_compose_like_the_group(pid):
    problem = get_problem(pid)
    batch = problem.generate(40, np.random.default_rng(3))
    exact = pid.startswith(("2d-", "3d-"))  # lattice end points; others round 100 - x to float32
    for g in ELEMENTS:
        back = problem.transform(problem.transform(batch, g), square_inverse(g))
        np.testing.assert_array_equal(back.main, batch.main)
        np.testing.assert_allclose(back.side, batch.side, rtol=0, atol=0 if exact else 2**-16)
        for h in ELEMENTS:
            twice = problem.transform(problem.transform(batch, h), g)
            once = problem.transform(batch, square_compose(g, h))
            np.testing.assert_array_equal(twice.main, once.main)
            np.testing.assert_allclose(twice.side, once.side, rtol=0, atol=0 if exact else 2**-16)


def test_per_example_elements_and_augment():
    problem = get_problem("2d-block-v1")
    batch = problem.generate(400, np.random.default_rng(0))
    element = np.random.default_rng(1).integers(0, 8, size=400)
    mixed = problem.transform(batch, element)
    for g in ELEMENTS:
        rows = element == g
        one = problem.transform(batch, g)
        np.testing.assert_array_equal(mixed.main[rows], one.main[rows])
        np.testing.assert_array_equal(mixed.side[rows], one.side[rows])
    a = problem.augment(batch, np.random.default_rng(5))
    b = problem.augment(batch, np.random.default_rng(5))
    np.testing.assert_array_equal(a.main, b.main)
    # augment draws its elements as rng.integers(0, 8, n): the same as transforming by them.
    drawn = problem.transform(batch, np.random.default_rng(5).integers(0, 8, size=400))
    np.testing.assert_array_equal(a.main, drawn.main)
    np.testing.assert_array_equal(a.side, drawn.side)
    with pytest.raises(ValueError, match="integers in"):
        problem.transform(batch, 8)


@pytest.mark.parametrize("pid", ["col2d-f-v1", "col-arm-v1"])
def test_no_group_is_one_clear_error(pid):
    problem = get_problem(pid)
    batch = get_problem("2d-block-v1").generate(2, np.random.default_rng(0))  # refused before any work
    with pytest.raises(UserError, match=f"problem {pid} has no symmetry group.*2d-block-v1"):
        problem.augment(batch, np.random.default_rng(0))
    with pytest.raises(UserError, match="no symmetry group"):
        problem.transform(batch, 0)
    with pytest.raises(UserError, match="no symmetry group"):
        problem.require_symmetries()
    get_problem("2d-block-v1").require_symmetries()  # a problem with a group passes
