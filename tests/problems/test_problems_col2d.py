"""Col 2D F and Col 2D V: collision times against independent methods."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from sidechannel.errors import UserError
from sidechannel.problems import get_problem, list_problems, reference
from sidechannel.problems.col2d import _Col2D, _first_hit_times, rasterize, sample_disks

# The family's own problems (named variants have other balances).
COL2D = [pid for pid in list_problems() if isinstance(get_problem(pid), _Col2D) and get_problem(pid).variant_of is None]


# --- the grid: conservative rasterization of the disks ----------------------------------


@pytest.mark.parametrize("radius, cells", [(0.5, 1), (0.6, 5), (0.75, 9), (1.5, 9), (1.55, 13), (1.6, 21)])
def test_raster_hand_counts(radius, cells):
    # A disk centred in cell (50, 50): its neighbours are 0.5 away, the diagonal ones
    # sqrt(0.5) ~ 0.707, the next ring 1.5 (edge neighbours) and sqrt(2.5) ~ 1.58 away.
    grid = rasterize(np.array([[[50.5, 50.5]]]), np.array([[radius]]))[0]
    assert grid.sum() == cells and grid[50, 50] == 1


def test_raster_matches_plain_python():
    centers, radii = sample_disks(6, np.random.default_rng(3), (1, 8), (0.5, 15.0))
    fast = rasterize(centers, radii)
    for e in range(len(centers)):
        np.testing.assert_array_equal(fast[e], reference.disk_raster(centers[e], radii[e]))


def test_raster_matches_shapely_distances():
    centers, radii = sample_disks(200, np.random.default_rng(4), (1, 10), (0.5, 12.0))
    fast = rasterize(centers, radii)
    i, j = np.meshgrid(np.arange(100), np.arange(100), indexing="ij")
    boxes = shapely.box(i, j, i + 1, j + 1)
    for e in range(0, 200, 20):
        expected = np.zeros((100, 100), dtype=bool)
        for c, r in zip(centers[e], radii[e]):
            if r > 0:
                expected |= shapely.distance(shapely.points(*c), boxes) < r
        np.testing.assert_array_equal(fast[e], expected)


# --- Col 2D F -----------------------------------------------------------------------------


def test_fixed_path_targets_match_walking_the_path():
    problem = get_problem("col2d-f-v1")
    batch, centers, radii = problem.generate_with_disks(300, np.random.default_rng(21))
    path = [tuple(p) for p in problem.path]
    k = problem.step_of(batch.side)
    np.testing.assert_array_equal(batch.side, problem.path[k].astype(np.float32))
    for e in range(len(batch)):
        c, r = centers[e], radii[e]
        assert not reference.in_some_disk(path[k[e]], c, r)  # starts free
        assert batch.target[e] == reference.path_steps_to_collision(path, int(k[e]), c, r)


def test_fixed_path_single_obstacle_by_hand():
    problem = get_problem("col2d-f-v1")
    path = problem.path
    centers = np.repeat(path[100][None, None], 500, axis=0)  # a tiny disk on step 100 only
    radii = np.full((500, 1), 0.1)
    side, target = problem.queries(centers, radii, np.random.default_rng(0))
    k = problem.step_of(side)
    assert (k != 100).all()
    np.testing.assert_array_equal(target, (100 - k) % 332)
    assert target.max() <= 331


def test_fixed_path_is_closed_and_uniform_speed():
    path = get_problem("col2d-f-v1").path
    assert path.shape == (332, 2)
    steps = np.hypot(*np.diff(np.vstack([path, path[:1]]), axis=0).T)
    np.testing.assert_allclose(steps, steps.mean(), rtol=1e-3)
    assert 0.6 < steps.mean() < 0.7
    assert path.min() > 10 and path.max() < 90


def test_fixed_path_collisions_lie_in_occupied_cells():
    problem = get_problem("col2d-f-v1")
    batch, centers, radii = problem.generate_with_disks(200, np.random.default_rng(2))
    path = problem.path
    inside = ((path[None, :, None, :] - centers[:, None]) ** 2).sum(-1) < radii[:, None] ** 2
    e, s = np.nonzero(inside.any(-1))
    assert len(np.unique(e)) == 200  # every kept obstacle set touches the path
    cells = np.floor(path[s]).astype(int)
    assert (batch.main[e, cells[:, 0], cells[:, 1]] == 1).all()


# --- Col 2D V -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "pos, vel, walls, expected, why",
    [
        ((10, 50), (2, 0), True, 7.5, "hits the disk at x = 25"),
        ((10, 50), (-2, 1), True, 5.0, "reaches the wall x = 0"),
        ((10, 45), (1, 0), True, 90.0, "grazes the disk, then the wall x = 100"),
        ((10, 45), (1, 0), False, 100.0, "grazes the disk, no walls: the cap"),
        ((30, 52), (1, 1), True, 0.0, "starts inside the disk"),
        ((40, 50), (-1, 0), False, 5.0, "backwards onto the disk"),
    ],
)
def test_ray_times_by_hand(pos, vel, walls, expected, why):
    centers, radii = np.array([[[30.0, 50.0]]]), np.array([[5.0]])
    t = _first_hit_times(np.array([pos], float), np.array([vel], float), centers, radii, 100.0, walls, 100.0)
    assert t[0] == pytest.approx(expected, abs=1e-12), why
    slow = reference.ray_time_to_collision(pos, vel, centers[0], radii[0], walls=walls)
    assert slow == pytest.approx(expected, abs=1e-9), why


def test_variable_path_targets_match_bisection():
    problem = get_problem("col2d-v-v1")
    batch, centers, radii = problem.generate_with_disks(600, np.random.default_rng(31))
    side = batch.side.astype(np.float64)
    for e in range(len(batch)):
        p, v = side[e, :2], side[e, 2:]
        assert not reference.in_some_disk(p, centers[e], radii[e])  # starts free
        slow = reference.ray_time_to_collision(p, v, centers[e], radii[e])
        assert batch.target[e] == pytest.approx(slow, abs=1e-4)


def test_variable_path_velocities():
    batch = get_problem("col2d-v-v1").generate(5000, np.random.default_rng(1))
    speed = np.abs(batch.side[:, 2:])
    assert (speed >= 1).all() and (speed <= 5).all()
    assert 0.45 < (batch.side[:, 2:] > 0).mean() < 0.55
    assert batch.target.max() <= 100


def test_disk_collisions_enter_occupied_cells():
    problem = get_problem("col2d-v-v1", walls=False)
    batch, centers, radii = problem.generate_with_disks(1000, np.random.default_rng(5))
    side = batch.side.astype(np.float64)
    hit = batch.target < 100
    just_after = side[:, :2] + (batch.target[:, None] + 1e-3) * side[:, 2:]
    ok = hit & (just_after > 0).all(1) & (just_after < 100).all(1)
    assert ok.sum() > 300
    cells = np.floor(just_after[ok]).astype(int)
    assert (batch.main[np.flatnonzero(ok), cells[:, 0], cells[:, 1]] == 1).all()


# --- both ---------------------------------------------------------------------------------


@pytest.mark.parametrize("pid", COL2D)
def test_targets_vary(pid):
    # Shapes, dtypes, ranges and determinism: check_problem (tests/test_problems_check.py).
    batch = get_problem(pid).generate(2000, np.random.default_rng(1))
    assert batch.target.std() > 5


@pytest.mark.parametrize("pid, n, tol", [("col2d-f-v1", 300, 25.0), ("col2d-v-v1", 300, 2.0)])
def test_reference_generator_has_the_same_distribution(pid, n, tol):
    problem = get_problem(pid)
    fast = problem.generate(20000, np.random.default_rng(0))
    slow = reference.generate(problem, n, np.random.default_rng(0))
    assert abs(fast.target.mean() - slow.target.mean()) < tol
    assert abs(fast.main.mean() - slow.main.mean()) < 0.02


def test_bad_parameters_are_user_errors():
    with pytest.raises(UserError, match="num_disks"):
        get_problem("col2d-f-v1", num_disks=(0, 3))  # could never touch the path
    with pytest.raises(UserError, match="radius"):
        get_problem("col2d-v-v1", radius=(4.0, 2.0))
    with pytest.raises(UserError, match="path"):
        get_problem("col2d-f-v1", path_radius=45.0)


# --- the calibrated variants (paper Base cells of Table II) --------------------------------


def fixed_path_grid_only_rmse(problem, scenes: int, seed: int) -> float:
    """sqrt(E_scene Var(target | disks)) with every free start weighed equally, in numpy
    (none of the generator's kernels): the best grid-only RMSE, given the exact disks."""
    _, centers, radii = problem.generate_with_disks(scenes, np.random.default_rng(seed))
    path = problem.path
    coll = (((path[None, :, None, :] - centers[:, None]) ** 2).sum(-1) < radii[:, None] ** 2).any(-1)
    steps = coll.shape[1]
    # Steps ahead from start k: the next colliding index of the path walked twice, minus k.
    index = np.where(np.concatenate([coll, coll], axis=1), np.arange(2 * steps), 2 * steps)
    ahead = np.minimum.accumulate(index[:, ::-1], axis=1)[:, ::-1][:, :steps] - np.arange(steps)
    free = ~coll
    mean = (ahead * free).sum(1) / free.sum(1)
    var = ((ahead - mean[:, None]) ** 2 * free).sum(1) / free.sum(1)
    return float(np.sqrt(var.mean()))


def variable_path_grid_only_rmse(problem, scenes: int, draws: int, seed: int) -> tuple[float, float]:
    """sqrt(E_scene Var(target | disks)) over `draws` starts and velocities per scene, and
    the RMSE of the constant guess (the targets' standard deviation)."""
    rng = np.random.default_rng(seed)
    _, centers, radii = problem.generate_with_disks(scenes, rng)
    _, t = problem.queries(np.repeat(centers, draws, 0), np.repeat(radii, draws, 0), rng)
    t = t.reshape(scenes, draws).astype(np.float64)
    return float(np.sqrt(t.var(axis=1, ddof=1).mean())), float(t.std())


def test_fixed_path_paperbase_has_the_paper_grid_only_rmse():
    # 400 scenes, seed 0 (deterministic). One standard error at this size is 1.0 (delta
    # method over scenes; 0.20 at 10,000 scenes in benchmarks/problem_stats.py, where the
    # variant measures 71.6 and v1 78.8), so +-3 around the paper's 72.2 is 3 of them;
    # v1 on the same seed lands outside (79.1).
    variant = fixed_path_grid_only_rmse(get_problem("col2d-f-paperbase-v1"), 400, 0)
    parent = fixed_path_grid_only_rmse(get_problem("col2d-f-v1"), 400, 0)
    assert abs(variant - 72.2) < 3.0, variant
    assert parent - 72.2 > 3.0, parent


def test_variable_path_paperbase_has_the_paper_grid_only_rmse():
    # 200 scenes x 100 queries, seed 0 (deterministic). One standard error is 0.075 here
    # (0.02 at 3,000 x 200 in benchmarks/problem_stats.py: variant 5.66, v1 7.55), so
    # +-0.3 around the paper's 5.72 is 4 of them; v1 lands far outside (7.7). The grid
    # alone hardly beats the constant guess, so the target's spread moves with it.
    rmse, constant = variable_path_grid_only_rmse(get_problem("col2d-v-paperbase-v1"), 200, 100, 0)
    assert abs(rmse - 5.72) < 0.3, rmse
    assert 0 < constant - rmse < 0.3, constant
    assert variable_path_grid_only_rmse(get_problem("col2d-v-v1"), 200, 100, 0)[0] - 5.72 > 1.0


def test_v1_parameters_are_unchanged_by_the_variants():
    # The variants are the same code with other defaults; v1's examples are fixed by its
    # own defaults, which stay the first version's.
    assert get_problem("col2d-f-v1").params() == {
        "num_disks": (1, 6),
        "radius": (3.0, 12.0),
        "start_free": True,
        "path_radius": 30.0,
        "path_wobble": 8.0,
        "path_lobes": 3,
    }
    assert get_problem("col2d-v-v1").params() == {
        "num_disks": (4, 12),
        "radius": (3.0, 10.0),
        "speed": (1.0, 5.0),
        "walls": True,
        "start_free": True,
    }
    for pid, changed in (("col2d-f-paperbase-v1", {"num_disks": (1, 10)}), ("col2d-v-paperbase-v1", {"num_disks": (15, 25)})):
        variant = get_problem(pid)
        assert variant.params() == {**get_problem(variant.variant_of).params(), **changed}
