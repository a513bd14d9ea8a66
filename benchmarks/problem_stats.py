"""How hard is each problem for one channel alone? (paper Section IV, Table II "Base")

For every registered problem: the class balance or target distribution, and the Bayes
error of a predictor that sees only the grid (the best possible baseline CNN) or only
the side channel. Estimated by drawing many queries per scene (grid-only) or many
scenes per query (side-only), so these are properties of the generators, not of a
trained net.

Grid-only, classification: per scene s, `draws` queries with labels y; p_s their mean.
The Bayes error is E_s[min(p_s, 1 - p_s)]. Plugging in the sample p_s gives an estimate
that is low in expectation (min is concave; worst near p = 0.5, by about
0.4 / sqrt(draws)); choosing each scene's majority label on half of its draws and
counting errors on the other half gives one that is high in expectation (it is the
error of a real, slightly worse predictor). Both are reported, each with its standard
error over scenes (scene-to-scene spread / sqrt(scenes)); the Bayes error lies between
them up to those sampling errors.

Grid-only, regression: sqrt(E_s[Var(target | scene)]), the RMSE of predicting each
scene's mean target (Col 2D F: exact, every start of the path weighed; Col 2D V: over
`draws` starts and velocities). It conditions on the exact disks rather than on their
rasterization, so it is a lower bound of the grid-only Bayes RMSE (the grid hides at
most sub-cell detail). Its standard error over scenes is the delta method's
sd_s(Var_s) / (2 RMSE sqrt(scenes)). The constant guess (the target's mean) has RMSE
target_std.

Col Arm: its grid shows the robot at the current step, so the grid alone decodes the
step and the grid-only Bayes error is the Bayes error of both channels together. What
is left unknown is the people's exact shape behind their voxels: per scene, a
Metropolis chain (`--arm-iters` moves, each of one person's centre, radius and height by
at most `--arm-delta` m) started at the true people accepts a move iff the people stay
where the generator puts them, paint the same grid voxel for voxel and are still hit
somewhere (times the Metropolis ratio of the centre's density: uniform over an area that
shrinks as the radius grows); the target's variance along the chain, averaged over
`--arm-scenes` scenes. The step and the number of people are held at their true values
and a finite chain explores less than the whole posterior, so this too is a lower
estimate. The variances are heavy-tailed (a grazing contact: hit on this pass or only on
a later one), so the row also gives a bootstrap interval and the tail's share; the full
run's Col Arm row takes about 4 minutes of one core.

Prints a table and writes benchmarks/results/problem_stats.json. With `--only`, each
problem named draws from its own generator seeded `--seed` (so one row can be
reproduced alone) and its row replaces that problem's row in the JSON file; without it,
every problem is measured in registry order from one generator seeded `--seed` and the
file is rewritten.

    .venv/bin/python benchmarks/problem_stats.py [--scenes 2000] [--draws 200] [--sim-scenes 500] [--only ID ...]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numba
import numpy as np

from sidechannel.problems import col_arm, get_problem, list_problems
from sidechannel.problems.col2d import Col2DF, Col2DV, _first_hit_times, _path_collisions, _steps_ahead, sample_disks
from sidechannel.problems.col_arm import ColArm
from sidechannel.problems.geometry import segments_hit
from sidechannel.problems.line_collision import _LineCollision
from sidechannel.problems.simulation import REACHED, Simulation


def rmse_with_se(variances: np.ndarray) -> tuple[float, float]:
    """sqrt(mean) of per-scene target variances and its delta-method standard error."""
    rmse = float(np.sqrt(variances.mean()))
    return rmse, float(variances.std() / (2 * rmse * np.sqrt(len(variances)))) if rmse > 0 else 0.0


def grid_only(labels: np.ndarray) -> dict:
    """Grid-only Bayes error estimates from (scenes, draws) 0/1 labels (module docstring)."""
    p = labels.mean(axis=1)
    low = np.minimum(p, 1 - p)
    half = labels.shape[1] // 2
    first = labels[:, :half].mean(axis=1)
    # Ties go to the overall majority class.
    guess = np.where(first == 0.5, labels.mean() >= 0.5, first > 0.5)
    high = (labels[:, half:] != guess[:, None]).mean(axis=1)
    k = np.sqrt(len(labels))
    return {
        "grid_only_error": float(low.mean()),
        "grid_only_error_se": float(low.std() / k),
        "grid_only_error_holdout": float(high.mean()),
        "grid_only_error_holdout_se": float(high.std() / k),
    }


def simulation_stats(problem, scenes: int, draws: int, rng) -> dict:
    tris, occ = problem.obstacles(scenes, rng)
    start, goal, bad = problem.endpoints(np.repeat(occ, draws, 0), rng)
    reached = (problem.simulate(np.repeat(tris, draws, 0), start, goal) == REACHED).reshape(scenes, draws)
    reached = reached[~bad.reshape(scenes, draws).any(1)]
    return {"balance": float(reached.mean()), "reached": float(reached.mean()), **grid_only(reached), "side_only_error": None}


def line_stats(problem, scenes: int, draws: int, rng) -> dict:
    occ = problem.obstacles(scenes, rng)
    rep = np.repeat(occ, draws, axis=0)
    start, goal, bad = problem.endpoints(rep, rng)
    hit = segments_hit(rep, start, goal).reshape(scenes, draws)[~bad.reshape(scenes, draws).any(1)]
    # Side only: fix a segment, draw grids in which its end points are free (as generated).
    start, goal = start[::draws][: scenes // 4], goal[::draws][: scenes // 4]
    side_hits = []
    for s, g in zip(start, goal):
        grids = problem.obstacles(4 * draws, rng)
        cells = [tuple(np.minimum(p.astype(int), np.array(problem.grid_shape) - 1)) for p in (s, g)]
        free = np.ones(len(grids), dtype=bool)
        if problem.endpoints_free:
            for c in cells:
                free &= grids[(slice(None), *c)] == 0
        grids = grids[free][:draws]
        side_hits.append(segments_hit(grids, np.repeat(s[None], len(grids), 0), np.repeat(g[None], len(grids), 0)).mean())
    side_p = np.array(side_hits)
    return {
        "balance": float(hit.mean()),
        "collide": float(hit.mean()),
        **grid_only(hit),
        "side_only_error": float(np.minimum(side_p, 1 - side_p).mean()),
    }


def col2d_f_stats(problem, scenes: int, rng) -> dict:
    _, centers, radii = problem.generate_with_disks(scenes, rng)
    coll = _path_collisions(problem.path, centers, radii)
    steps = coll.shape[1]
    t = np.stack([_steps_ahead(coll, np.full(scenes, k)) for k in range(steps)], axis=1).astype(float)
    # Each scene is equally likely, then its start uniform among its free steps.
    w = (~coll) / (~coll).sum(axis=1, keepdims=True) / scenes
    mean = (w * t).sum()
    grid_mean = (w * t).sum(1, keepdims=True) / w.sum(1, keepdims=True)
    side_mean = (w * t).sum(0, keepdims=True) / np.maximum(w.sum(0, keepdims=True), 1e-300)
    grid, grid_se = rmse_with_se(scenes * (w * (t - grid_mean) ** 2).sum(1))
    return {
        "target_mean": float(mean),
        "target_std": float(np.sqrt((w * (t - mean) ** 2).sum())),
        "grid_only_rmse": grid,
        "grid_only_rmse_se": grid_se,
        "side_only_rmse": float(np.sqrt((w * (t - side_mean) ** 2).sum())),
    }


def col2d_v_stats(problem, scenes: int, draws: int, rng) -> dict:
    batch, centers, radii = problem.generate_with_disks(scenes, rng)
    _, t = problem.queries(np.repeat(centers, draws, 0), np.repeat(radii, draws, 0), rng)
    t = t.reshape(scenes, draws).astype(float)
    # Side only: fix (x, y, v), draw disk sets that leave the start free.
    side_t = []
    for row in batch.side[: scenes // 4].astype(float):
        c, r = sample_disks(2 * draws, rng, problem.num_disks, problem.radius)
        free = ~(((row[None, None, :2] - c) ** 2).sum(-1) < r**2).any(1)
        c, r = c[free][:draws], r[free][:draws]
        m = len(c)
        side_t.append(
            _first_hit_times(np.repeat(row[None, :2], m, 0), np.repeat(row[None, 2:], m, 0), c, r, 100.0, problem.walls, problem.max_time)
        )
    grid, grid_se = rmse_with_se(t.var(axis=1))
    return {
        "target_mean": float(t.mean()),
        "target_std": float(t.std()),
        "grid_only_rmse": grid,
        "grid_only_rmse_se": grid_se,
        "side_only_rmse": float(np.sqrt(np.mean([v.var() for v in side_t]))),
    }


_ARM_GRID, _ARM_ORIGIN, _ARM_VOXEL, _ARM_BLOCK = col_arm.GRID, col_arm.ORIGIN, col_arm.VOXEL, col_arm.BLOCK


@numba.njit(cache=True)
def _allowed_area(r, half, clearance):
    # Where a person of radius r may stand: in the box, outside the disk kept clear.
    return 4 * (half - r) ** 2 - math.pi * (clearance + r) ** 2


@numba.njit(cache=True)
def _arm_chain(k, cyl, lo, hi, half, clearance, iters, delta, seed, geo):
    # Targets along a Metropolis chain over the people cyl (K, 4) of one scene at step k
    # (module docstring); returns them, the number of accepted moves and the true target.
    p0, p1, radii, box_lo, box_hi, vox_offsets, vox_index = geo
    np.random.seed(seed)
    ncyl = cyl.shape[0]
    people = cyl.reshape(1, ncyl, 4).copy()
    ks = np.array([k])
    count = np.array([ncyl])
    ref = np.zeros((1, _ARM_GRID[0], _ARM_GRID[1], _ARM_GRID[2]), dtype=np.uint8)
    col_arm._paint(ref, ks, vox_offsets, vox_index, people, count, _ARM_ORIGIN, _ARM_VOXEL)
    grid = np.empty_like(ref)
    start = col_arm.steps_to_collision(k, people[0], ncyl, p0, p1, radii, box_lo, box_hi, _ARM_BLOCK)
    cur = start
    out = np.empty(iters)
    accepted = 0
    for it in range(iters):
        c = np.random.randint(ncyl)
        old = people[0, c].copy()
        for a in range(4):
            people[0, c, a] = old[a] + (2 * np.random.random() - 1) * delta
        x, y, r, h = people[0, c, 0], people[0, c, 1], people[0, c, 2], people[0, c, 3]
        ok = lo[0] <= r <= hi[0] and lo[1] <= h <= hi[1] and max(abs(x), abs(y)) <= half - r
        ok = ok and math.hypot(x, y) >= clearance + r
        # A centre is uniform over the allowed area, which shrinks as the radius grows.
        ok = ok and np.random.random() * _allowed_area(r, half, clearance) <= _allowed_area(old[2], half, clearance)
        if ok:
            grid[:] = 0
            col_arm._paint(grid, ks, vox_offsets, vox_index, people, count, _ARM_ORIGIN, _ARM_VOXEL)
            ok = (grid == ref).all()
        t = -1
        if ok:
            t = col_arm.steps_to_collision(k, people[0], ncyl, p0, p1, radii, box_lo, box_hi, _ARM_BLOCK)
        if t >= 0:
            cur = t
            accepted += 1
        else:
            people[0, c] = old
        out[it] = cur
    return out, accepted, start


def col_arm_stats(problem, scenes: int, iters: int, delta: float, rng, side_steps: int = 40, side_sets: int = 400) -> dict:
    g = problem.geometry()
    geo = (g.p0, g.p1, g.radii, g.box_lo, g.box_hi, g.vox_offsets, g.vox_index)
    batch = problem.generate(scenes, rng)
    lo = np.array([problem.radius[0], problem.height[0]])
    hi = np.array([problem.radius[1], problem.height[1]])
    var, accepted = np.empty(scenes), 0
    seeds = rng.integers(0, 2**31, size=scenes)
    for i in range(scenes):
        cyl = batch.cylinders[i]
        cyl = np.ascontiguousarray(cyl[~np.isnan(cyl[:, 0])])
        k = int(batch.side[i, 0])
        t, acc, start = _arm_chain(k, cyl, lo, hi, -col_arm.ORIGIN[0], problem.clearance, iters, delta, int(seeds[i]), geo)
        assert start == batch.target[i], "the chain starts at the scene itself"
        var[i], accepted = t.var(), accepted + acc
    grid, grid_se = rmse_with_se(var)
    # The per-scene variances are heavy-tailed (a grazing contact: hit on this pass or on
    # a later one), so also a bootstrap interval over scenes and how much the tail holds.
    boot = np.sqrt(var[rng.integers(0, scenes, size=(2000, scenes))].mean(axis=1))
    top = np.sort(var)[::-1]
    # Side only: for a fixed step, the spread of the target over people sets (never-hit
    # sets are the ones the generator redraws).
    side = []
    for k in rng.integers(0, col_arm.STEPS, size=side_steps):
        cyl, count = problem.cylinders(side_sets, rng)
        j = problem.steps_to_collision(np.full(side_sets, k), cyl, count)
        side.append(j[j >= 0].astype(float).var())
    t = batch.target.astype(float)
    return {
        "target_mean": float(t.mean()),
        "target_std": float(t.std()),
        "grid_only_rmse": grid,
        "grid_only_rmse_se": grid_se,
        "grid_only_rmse_ci95": [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))],
        "grid_only_share_of_top_1pct_scenes": float(top[: max(1, scenes // 100)].sum() / max(top.sum(), 1e-300)),
        "grid_only_scene_sd_quantiles": {str(q): float(np.sqrt(np.quantile(var, q))) for q in (0.5, 0.9, 0.99, 1.0)},
        "grid_only_acceptance": accepted / (scenes * iters),
        "side_only_rmse": float(np.sqrt(np.mean(side))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=2000)
    parser.add_argument("--draws", type=int, default=200)
    parser.add_argument("--sim-scenes", type=int, default=500, help="scenes for Simulation (its labels are slow)")
    parser.add_argument("--arm-scenes", type=int, default=2000, help="scenes for Col Arm (one Metropolis chain each)")
    parser.add_argument("--arm-iters", type=int, default=2000, help="moves per Col Arm chain")
    parser.add_argument("--arm-delta", type=float, default=0.005, help="largest move of a Col Arm person's parameters, in m")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="*", help="problem ids to measure (default: all registered)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "problem_stats.json")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    rows = {}
    for pid in args.only or list_problems():
        problem = get_problem(pid)
        pid = problem.id
        if args.only:
            rng = np.random.default_rng(args.seed)
        if isinstance(problem, _LineCollision):
            rows[pid], sample = line_stats(problem, args.scenes, args.draws, rng), ("scenes", "draws")
        elif isinstance(problem, Simulation):
            rows[pid], sample = simulation_stats(problem, args.sim_scenes, args.draws, rng), ("sim_scenes", "draws")
        elif isinstance(problem, Col2DF):
            rows[pid], sample = col2d_f_stats(problem, args.scenes, rng), ("scenes",)
        elif isinstance(problem, Col2DV):
            rows[pid], sample = col2d_v_stats(problem, args.scenes, args.draws, rng), ("scenes", "draws")
        elif isinstance(problem, ColArm):
            rows[pid] = col_arm_stats(problem, args.arm_scenes, args.arm_iters, args.arm_delta, rng)
            sample = ("arm_scenes", "arm_iters", "arm_delta")
        else:
            continue
        if args.only:  # how this row was measured (the file's header holds the full run's)
            rows[pid]["sample"] = {k: getattr(args, k) for k in (*sample, "seed")}
        paper = problem.paper_errors.get("baseline")
        rows[pid]["paper_base"] = paper
        print(f"measured {pid}", flush=True)
    # balance: the fraction of label 1 (collides, reached).
    print(f"{'problem':<24} {'balance / mean±std':>20} {'grid-only (low..high)':>24} {'side-only':>10} {'paper Base':>10}")
    for pid, r in rows.items():
        if "balance" in r:
            side = "-" if r["side_only_error"] is None else f"{r['side_only_error']:.1%}"
            grid = f"{r['grid_only_error']:.1%}..{r['grid_only_error_holdout']:.1%} ±{r['grid_only_error_holdout_se']:.1%}"
            print(f"{pid:<24} {r['balance']:>19.1%}  {grid:>24} {side:>10} {r['paper_base']:>10.1%}")
        else:
            dist = f"{r['target_mean']:.1f} ± {r['target_std']:.1f}"
            grid = f"{r['grid_only_rmse']:.2f}" + (f" ±{r['grid_only_rmse_se']:.2f}" if "grid_only_rmse_se" in r else "")
            print(f"{pid:<24} {dist:>20} {grid:>24} {r['side_only_rmse']:>10.2f} {r['paper_base']:>10.2f}")
    meta = {"scenes": args.scenes, "draws": args.draws, "sim_scenes": args.sim_scenes, "machine": "2-core Xeon (shared)"}
    if args.only and args.out.exists():  # replace these rows, keep the rest
        old = json.loads(args.out.read_text())
        meta, rows = {k: v for k, v in old.items() if k != "problems"}, {**old["problems"], **rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({**meta, "problems": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
