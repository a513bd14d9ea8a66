"""Simulation: the event-driven sliding simulation against hand-solved scenes, a second
integrator (fine time steps with projection), shapely, and the registry contracts."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import sim_reference
from file_checks import assert_two_worker_file_equals_one_worker

from sidechannel.problems import get_problem, list_problems
from sidechannel.problems.simulation import (
    BUDGET,
    REACHED,
    SETTLED,
    Simulation,
    rasterize_triangles,
    simulate,
    trajectory,
)


@pytest.fixture(scope="module")
def batch():
    return Simulation().generate(2000, np.random.default_rng(11))


def _polygons(tris):
    return [shapely.Polygon(t) for t in tris]


# --- hand-solved scenes -------------------------------------------------------------------

TRI = np.array([[[40.0, 50.0], [60.0, 50.0], [50.0, 60.0]]])  # flat bottom edge at y = 50


def test_free_segment_goes_straight():
    outcome, path = trajectory(TRI, (10.0, 10.0), (30.0, 90.0))
    assert outcome == REACHED
    np.testing.assert_allclose(path, [[10, 10], [30, 90]])


def test_head_on_edge_settles_where_it_hits():
    # Pull perpendicular to the edge: no tangential component, settled on contact.
    outcome, path = trajectory(TRI, (45.0, 30.0), (45.0, 80.0))
    assert outcome == SETTLED
    np.testing.assert_allclose(path[-1], (45, 50), atol=1e-9)


def test_slides_to_the_edge_point_nearest_the_goal():
    outcome, path = trajectory(TRI, (45.0, 30.0), (55.0, 80.0))
    assert outcome == SETTLED
    np.testing.assert_allclose(path[-1], (55, 50), atol=1e-9)  # foot of the goal on the edge
    assert len(path) == 3  # hit the edge, slide to the foot


def test_slides_off_a_convex_corner_and_reaches():
    outcome, path = trajectory(TRI, (45.0, 30.0), (80.0, 90.0))
    assert outcome == REACHED
    np.testing.assert_allclose(path[-2], (60, 50), atol=1e-9)  # left the triangle at its corner
    np.testing.assert_allclose(path[-1], (80, 90))


def test_turns_onto_the_next_edge_at_an_obtuse_corner():
    # Obtuse corner at (60, 50): after sliding right along the bottom edge, the pull
    # (toward a goal above) still points into the triangle, so the point turns onto the
    # right edge, climbs it to its top corner (70, 70) and goes straight to the goal.
    tri = np.array([[[20.0, 50.0], [60.0, 50.0], [70.0, 70.0]]])
    outcome, path = trajectory(tri, (30.0, 20.0), (71.0, 95.0))
    assert outcome == REACHED
    np.testing.assert_allclose(path[-3], (60, 50), atol=1e-9)
    np.testing.assert_allclose(path[-2], (70, 70), atol=1e-9)


def test_concave_corner_of_overlapping_triangles_traps():
    # Two overlapping triangles form a V open downward; their edges cross at (50, 56).
    tris = np.array([[[30.0, 40.0], [55.0, 60.0], [30.0, 70.0]], [[70.0, 40.0], [45.0, 60.0], [70.0, 70.0]]])
    outcome, path = trajectory(tris, (48.0, 10.0), (50.0, 90.0))
    assert outcome == SETTLED
    np.testing.assert_allclose(path[-1], (50, 56), atol=1e-9)


def test_slides_along_a_wall_into_a_corner_with_a_triangle():
    # Goal beyond a triangle that crosses the bottom wall: the point slides along the
    # triangle's edge down into the corner it makes with the wall, and stays there.
    tri = np.array([[[50.0, -10.0], [60.0, 30.0], [40.0, 30.0]]])
    start, goal = (30.0, 1.0), (80.0, 0.5)
    outcome, path = trajectory(tri, start, goal)
    assert outcome == SETTLED
    assert abs(path[-1][1]) < 1e-9  # on the wall
    np.testing.assert_allclose(path[-1][0], 50 - 10 * 10 / 40, atol=1e-9)  # where the edge meets y = 0


def test_orientation_of_the_triangle_does_not_matter():
    flipped = TRI[:, ::-1].copy()
    for start, goal in [((45.0, 30.0), (55.0, 80.0)), ((45.0, 30.0), (80.0, 90.0))]:
        a, pa = trajectory(TRI, start, goal)
        b, pb = trajectory(flipped, start, goal)
        assert a == b
        np.testing.assert_allclose(pa, pb, atol=1e-9)


# --- generated examples -------------------------------------------------------------------


def test_registered_with_spec_table():
    assert "simulation-v1" in list_problems()
    p = get_problem("simulation")
    assert isinstance(p, Simulation)
    assert (p.name, p.grid_shape, p.side_dim, p.task, p.num_classes) == ("Simulation", (100, 100), 4, "classification", 2)
    assert p.spec == "C15/50-M2-C14/30-M3-C5/20-M2-F100-F100"
    assert set(p.paper_errors) == {"activation", "mixin", "stack", "kernel", "baseline"}
    assert p.paper_errors["baseline"] == 0.47 and p.paper_errors["kernel"] is None
    doc = Simulation.__doc__
    for word in ("Main channel", "Side channel", "Obstacles", "Start, goal", "Dynamics", "Settled", "Step budget", "Target"):
        assert word in doc


def test_balance_neither_class_dominates(batch):
    rate = batch.target.mean()
    print(f"\nSimulation: {rate:.1%} reached over {len(batch)} examples")
    assert 0.4 < rate < 0.6


def test_grid_density_alone_predicts_poorly(batch):
    # The best threshold on the occupied fraction (a grid-only statistic) stays near chance.
    dens = batch.main.reshape(len(batch), -1).mean(axis=1)
    order = np.argsort(dens)
    y = batch.target[order]
    # predict "reached" below the threshold: accuracy for each cut point
    acc = (np.cumsum(y) + (len(y) - np.arange(1, len(y) + 1) - (y.sum() - np.cumsum(y)))) / len(y)
    best = max(acc.max(), 1 - acc.min(), max(y.mean(), 1 - y.mean()))
    assert best < 0.62


def test_start_and_goal_in_free_cells_outside_triangles(batch):
    for e in range(0, 2000, 40):
        polys = _polygons(batch.triangles[e])
        for pt in (batch.side[e, :2], batch.side[e, 2:]):
            i, j = np.floor(pt).astype(int)
            assert batch.main[e, i, j] == 0
            assert not any(poly.intersects(shapely.Point(pt)) for poly in polys)


def test_straight_free_segment_is_always_reached(batch):
    free = 0
    for e in range(len(batch)):
        seg = shapely.LineString([batch.side[e, :2], batch.side[e, 2:]])
        if not any(seg.intersects(poly) for poly in _polygons(batch.triangles[e])):
            free += 1
            assert batch.target[e] == 1, e
    assert free > 300  # the property is exercised on many examples
    assert batch.target.sum() > free  # and sliding reaches goals a straight line cannot


def test_rasterization_is_conservative_against_shapely():
    # A cell is occupied iff its interior meets a triangle's interior (positive area).
    p = Simulation()
    tris, occ = p.obstacles(5, np.random.default_rng(5))
    i, j = np.meshgrid(np.arange(100), np.arange(100), indexing="ij")
    boxes = shapely.box(i, j, i + 1, j + 1)
    for e in range(len(tris)):
        expected = np.zeros((100, 100), dtype=bool)
        for poly in _polygons(tris[e]):
            expected |= shapely.area(shapely.intersection(boxes, poly)) > 1e-12
        np.testing.assert_array_equal(occ[e].astype(bool), expected)


def test_rasterization_hand_count():
    # Right triangle with legs on the lines x = 10 and y = 10, hypotenuse through cell corners.
    occ = np.zeros((1, 100, 100), dtype=np.uint8)
    rasterize_triangles(occ, np.array([[[[10.0, 10.0], [13.0, 10.0], [10.0, 13.0]]]]), np.array([1]))
    assert occ.sum() == 6  # 3 + 2 + 1 cells below the hypotenuse x + y = 23


def test_agrees_with_fine_step_integrator():
    p = Simulation()
    b = p.generate(300, np.random.default_rng(2024))
    start, goal = b.side[:, :2].astype(np.float64), b.side[:, 2:].astype(np.float64)
    walls = sim_reference.walls()
    h = 0.02
    ref = sim_reference.fine_step_batch(b.triangles, walls, start, goal, h, int(400 / h))
    agree = ref == b.target
    print(f"\nSimulation vs fine-step integrator (h = {h}): {agree.mean():.1%} agree on {len(agree)} examples")
    assert agree.mean() >= 0.98
    # Where they differ, the finer integrator must side with the exact simulation.
    bad = np.flatnonzero(~agree)
    if len(bad):
        finer = sim_reference.fine_step_batch(b.triangles[bad], walls, start[bad], goal[bad], h / 5, int(2000 / h))
        np.testing.assert_array_equal(finer, b.target[bad])


def test_budget_never_runs_out(batch):
    count = np.full(len(batch), batch.triangles.shape[1])
    out = simulate(batch.triangles, count, batch.side[:, :2], batch.side[:, 2:])
    assert (out != BUDGET).all()
    np.testing.assert_array_equal(out == REACHED, batch.target == 1)


def test_dataset_file_round_trip(tmp_path):
    from sidechannel.data import open_dataset, write_dataset

    p = Simulation()
    path = write_dataset(tmp_path / "sim.h5", p, 40, seed=3, chunk=16, workers=1, progress=False)
    with open_dataset(path, "simulation-v1") as ds:
        got = ds.load()
    direct = [p.generate(n, np.random.default_rng(s)) for s, n in zip(np.random.SeedSequence(3).spawn(3), (16, 16, 8))]
    np.testing.assert_array_equal(got.main, np.concatenate([d.main for d in direct]))
    np.testing.assert_array_equal(got.side, np.concatenate([d.side for d in direct]))
    np.testing.assert_array_equal(got.target, np.concatenate([d.target for d in direct]))


def test_two_worker_file_after_use_in_this_process(tmp_path):
    assert_two_worker_file_equals_one_worker(Simulation(), tmp_path)


def test_pictures(tmp_path):
    from typer.testing import CliRunner

    from sidechannel.cli import app

    out = tmp_path / "sim.png"
    result = CliRunner().invoke(app, ["show", "simulation", "--n", "3", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 10_000


@pytest.mark.parametrize("params", [{"num_triangles": -1}, {"radius": (5.0, 2.0)}, {"jitter": 60.0}, {"max_events": 0}])
def test_bad_parameters_are_user_errors(params):
    from sidechannel.errors import UserError

    with pytest.raises(UserError):
        get_problem("simulation", **params)


def test_triangle_angles_follow_the_jitter(batch):
    v = batch.triangles.reshape(-1, 3, 2)
    for k in range(3):
        a, b = v[:, (k + 1) % 3] - v[:, k], v[:, (k + 2) % 3] - v[:, k]
        cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        angle = np.degrees(np.arccos(cos))
        assert angle.min() >= 30 - 1e-9 and angle.max() <= 90 + 1e-9  # jitter 30 deg
    side = np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2)
    assert side.max() <= 2 * 16 + 1e-9  # a chord of the circumcircle
