"""The planner with a learned checker: every returned path is exactly valid whatever the
model says (checked by dense sampling, not by the planner's own check), the learned
planner solves exactly the queries the exact one solves, hand-made scenes, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from toy_problem import tiny_config

from sidechannel.deploy import planner as pl
from sidechannel.errors import UserError
from sidechannel.problems import get_problem
from sidechannel.train import train


def _dense_collides(grid: np.ndarray, a: np.ndarray, b: np.ndarray, samples: int = 4001) -> bool:
    """Brute force: does any of `samples` points along a -> b lie inside an occupied cell
    (off every cell face)? Independent of the exact traversal the planner uses."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    p = a + t * (b - a)
    inside = (p != np.floor(p)).all(axis=1)
    cells = np.minimum(np.floor(p).astype(int), np.asarray(grid.shape) - 1)
    return bool((grid[tuple(cells.T)][inside] == 1).any())


def _coin(seed: int):
    rng = np.random.default_rng(seed)
    return lambda grid, a, b: rng.random(len(a)) < 0.5  # a model no better than a coin


MODELS = {"coin": _coin(0), "always free": lambda g, a, b: np.ones(len(a), bool), "always blocked": lambda g, a, b: np.zeros(len(a), bool)}


@pytest.mark.parametrize("pid", ["2d-block-v1", "3d-block-v1"])
def test_paths_are_exactly_valid_and_as_complete_as_exact_checks(pid):
    queries = pl.scenes(get_problem(pid), 6, seed=1)
    for i, scene in enumerate(queries):
        exact = pl.plan(scene, "exact", seed=i, nodes=30, rounds=2)
        for name, model in MODELS.items():
            res = pl.plan(scene, "learned", predict=model, seed=i, nodes=30, rounds=2)
            assert res.success == exact.success, (pid, i, name)
            if res.success:
                path = res.points()
                assert np.array_equal(path[0], scene.start) and np.array_equal(path[-1], scene.goal)
                assert not any(_dense_collides(scene.grid, a, b) for a, b in zip(path[:-1], path[1:])), (pid, i, name)
            assert res.learned_checks > 0
        if exact.success:
            assert all(
                pl.path_is_valid(scene, pl.plan(scene, c, predict=MODELS["coin"], seed=i, nodes=30, rounds=2).points()) for c in pl.CHECKERS
            )


def test_a_perfect_model_needs_exact_checks_only_on_the_path():
    """When the first roadmap connects, a perfect model checks each path edge once and
    nothing else (a failed round checks its blocked edges too, so those scenes are skipped)."""
    checked = 0
    for scene in pl.scenes(get_problem("2d-block"), 8, seed=4):
        oracle = lambda grid, a, b, scene=scene: scene.exact(a, b)  # noqa: E731
        res = pl.plan(scene, "learned", predict=oracle, seed=0, nodes=40)
        assert res.success and res.wrong_free == 0 and res.wrong_blocked == 0
        if res.rounds == 1:
            assert res.exact_checks == len(res.path) - 1
            checked += 1
    assert checked >= 3


def test_hand_made_wall_with_a_gap():
    problem = get_problem("2d-block")
    grid = np.zeros((20, 20), dtype=np.uint8)
    grid[9:11, :] = 1  # a wall across x in [9, 11)
    start, goal = np.array([2.5, 10.5]), np.array([17.5, 10.5])
    closed = pl.Scene(problem, grid, start, goal)
    for checker in pl.CHECKERS:
        assert not pl.plan(closed, checker, predict=MODELS["coin"], nodes=40, rounds=2).success
    grid = grid.copy()
    grid[9:11, 16:19] = 0  # a gap at y in [16, 19)
    open_ = pl.Scene(problem, grid, start, goal)
    res = pl.plan(open_, "learned", predict=MODELS["coin"], nodes=60, rounds=3)
    assert res.success
    path = res.points()
    # The path crosses the wall's band only inside the gap.
    for a, b in zip(path[:-1], path[1:]):
        t = np.linspace(0, 1, 2001)[:, None]
        p = a + t * (b - a)
        band = (p[:, 0] > 9) & (p[:, 0] < 11)
        assert ((p[band, 1] >= 16) & (p[band, 1] <= 19)).all()


def test_simulation_edges_are_compliant_motions_in_both_directions():
    scene = pl.scenes(get_problem("simulation"), 1, seed=2)[0]
    res = pl.plan(scene, "exact", nodes=20, rounds=1)
    pairs = {tuple(e) for e in res.edges}
    assert all((b, a) in pairs for a, b in pairs)  # directed: each direction is its own edge
    if res.success:
        from sidechannel.problems.simulation import REACHED, trajectory

        path = res.points()
        for a, b in zip(path[:-1], path[1:]):
            outcome, traj = trajectory(scene.triangles, a, b)
            assert outcome == REACHED and np.allclose(traj[-1], b)


def test_unsupported_problem_and_bad_checker():
    with pytest.raises(UserError, match="plan supports 2d-block, 2d-indep, 3d-block and simulation runs, not col2d-f-v1"):
        pl.scenes(get_problem("col2d-f"), 1, 0)
    scene = pl.scenes(get_problem("2d-block"), 1, 0)[0]
    with pytest.raises(UserError, match="unknown checker 'magic'"):
        pl.plan(scene, "magic")


def test_cli_plan_prints_the_comparison_and_draws(tmp_path):
    from typer.testing import CliRunner

    from sidechannel.cli import app

    train(tiny_config(problem="2d-block-v1", spec="C3/4-M2-F8", val_size=2_000), tmp_path / "run", progress=False)
    png, out = tmp_path / "plan.png", tmp_path / "plan.json"
    result = CliRunner().invoke(
        app, ["plan", str(tmp_path / "run"), "--scenes", "3", "--nodes", "20", "--rounds", "2", "--picture", str(png), "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "Lazy PRM on 3 2D Block scenes" in result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = {r["checker"]: r for r in json.loads(out.read_text())["checkers"]}
    assert set(rows) == set(pl.CHECKERS)
    assert rows["learned"]["success"] == rows["exact"]["success"]
    assert rows["exact"]["learned_checks"] == 0 and rows["learned"]["learned_checks"] > 0
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = CliRunner().invoke(app, ["plan", str(empty), "--scenes", "3"])
    assert isinstance(bad.exception, UserError) and "is not a finished run" in str(bad.exception)
    assert list(empty.iterdir()) == []
