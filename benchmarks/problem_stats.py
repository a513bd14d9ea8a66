"""How hard is each problem for one channel alone? (paper Section IV, Table II "Base")

For every problem: the class balance or target distribution, and the Bayes error of a
predictor that sees only the grid (the best possible baseline CNN) or only the side
channel. Estimated by drawing many queries per scene (grid-only) or many scenes per
query (side-only), so these are properties of the generators, not of a trained net.
Prints a table and writes benchmarks/results/problem_stats.json.

    .venv/bin/python benchmarks/problem_stats.py [--scenes 2000] [--draws 200]   (about 30 s)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sidechannel.problems import get_problem
from sidechannel.problems.col2d import _first_hit_times, _path_collisions, _steps_ahead, sample_disks
from sidechannel.problems.geometry import segments_hit


def _error(values: np.ndarray, classification: bool) -> float:
    """Bayes error of predicting each row (one group) by a constant: (groups, draws)."""
    if classification:
        p = values.mean(axis=1)
        return float(np.minimum(p, 1 - p).mean())
    return float(np.sqrt(values.var(axis=1).mean()))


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
        "collide": float(hit.mean()),
        "grid_only_error": _error(hit, True),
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
        side_t.append(_first_hit_times(np.repeat(row[None, :2], m, 0), np.repeat(row[None, 2:], m, 0), c, r, 100.0, problem.walls, problem.max_time))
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
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "problem_stats.json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = {}
    for pid in ["2d-block-v1", "2d-indep-v1", "3d-block-v1"]:
        rows[pid] = line_stats(get_problem(pid), args.scenes, args.draws, rng)
    rows["col2d-f-v1"] = col2d_f_stats(get_problem("col2d-f-v1"), args.scenes, rng)
    rows["col2d-v-v1"] = col2d_v_stats(get_problem("col2d-v-v1"), args.scenes, args.draws, rng)
    print(f"{'problem':<14} {'balance / mean±std':>20} {'grid-only':>10} {'side-only':>10}")
    for pid, r in rows.items():
        if "collide" in r:
            print(f"{pid:<14} {r['collide']:>19.1%}  {r['grid_only_error']:>9.1%} {r['side_only_error']:>10.1%}")
        else:
            dist = f"{r['target_mean']:.1f} ± {r['target_std']:.1f}"
            print(f"{pid:<14} {dist:>20} {r['grid_only_rmse']:>10.2f} {r['side_only_rmse']:>10.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"scenes": args.scenes, "draws": args.draws, "problems": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
