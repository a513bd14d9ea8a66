"""How hard is each problem for one channel alone? (paper Section IV, Table II "Base")

For every registered problem (Col Arm: see benchmarks/generators_ii.py): the class
balance or target distribution, and the Bayes error of a predictor that sees only the
grid (the best possible baseline CNN) or only the side channel. Estimated by drawing
many queries per scene (grid-only) or many scenes per query (side-only), so these are
properties of the generators, not of a trained net.

Grid-only, classification: per scene s, `draws` queries with labels y; p_s their mean.
The Bayes error is E_s[min(p_s, 1 - p_s)]. Plugging in the sample p_s gives an estimate
that is low in expectation (min is concave; worst near p = 0.5, by about
0.4 / sqrt(draws)); choosing each scene's majority label on half of its draws and
counting errors on the other half gives one that is high in expectation (it is the
error of a real, slightly worse predictor). Both are reported, each with its standard
error over scenes (scene-to-scene spread / sqrt(scenes)); the Bayes error lies between
them up to those sampling errors.

Prints a table and writes benchmarks/results/problem_stats.json.

    .venv/bin/python benchmarks/problem_stats.py [--scenes 2000] [--draws 200] [--sim-scenes 500]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sidechannel.problems import get_problem, list_problems
from sidechannel.problems.col2d import Col2DF, Col2DV, _first_hit_times, _path_collisions, _steps_ahead, sample_disks
from sidechannel.problems.geometry import segments_hit
from sidechannel.problems.line_collision import _LineCollision
from sidechannel.problems.simulation import REACHED, Simulation


def _error(values: np.ndarray, classification: bool) -> float:
    """Bayes error of predicting each row (one group) by a constant: (groups, draws)."""
    if classification:
        p = values.mean(axis=1)
        return float(np.minimum(p, 1 - p).mean())
    return float(np.sqrt(values.var(axis=1).mean()))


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
    return {
        "target_mean": float(mean),
        "target_std": float(np.sqrt((w * (t - mean) ** 2).sum())),
        "grid_only_rmse": float(np.sqrt((w * (t - grid_mean) ** 2).sum())),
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
    return {
        "target_mean": float(t.mean()),
        "target_std": float(t.std()),
        "grid_only_rmse": _error(t, False),
        "side_only_rmse": float(np.sqrt(np.mean([v.var() for v in side_t]))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=2000)
    parser.add_argument("--draws", type=int, default=200)
    parser.add_argument("--sim-scenes", type=int, default=500, help="scenes for Simulation (its labels are slow)")
    parser.add_argument("--only", nargs="*", help="problem ids to measure (default: all registered)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "problem_stats.json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = {}
    for pid in args.only or list_problems():
        problem = get_problem(pid)
        if isinstance(problem, _LineCollision):
            rows[pid] = line_stats(problem, args.scenes, args.draws, rng)
        elif isinstance(problem, Simulation):
            rows[pid] = simulation_stats(problem, args.sim_scenes, args.draws, rng)
        elif isinstance(problem, Col2DF):
            rows[pid] = col2d_f_stats(problem, args.scenes, rng)
        elif isinstance(problem, Col2DV):
            rows[pid] = col2d_v_stats(problem, args.scenes, args.draws, rng)
        else:
            continue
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
            print(f"{pid:<24} {dist:>20} {r['grid_only_rmse']:>24.2f} {r['side_only_rmse']:>10.2f} {r['paper_base']:>10.2f}")
    meta = {"scenes": args.scenes, "draws": args.draws, "sim_scenes": args.sim_scenes, "machine": "2-core Xeon (shared)"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({**meta, "problems": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
