"""Speed and label statistics of the Simulation and Col Arm generators (paper Section IV-b,
IV-d; issue "Test problems II").

Measures labelled examples per second of `generate` in this process (one core: the
kernels are serial) and of writing a dataset file with two worker processes (both
cores, what `sidechannel generate` does), the time and size of the one-time Col Arm path cache, the Simulation class
balance and how well the grid alone can predict it (Bayes error, estimated by drawing
many start/goal pairs per obstacle set), and the Col Arm target distribution. Prints a
table and writes benchmarks/results/generators_ii.json.

    .venv/bin/python benchmarks/generators_ii.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from sidechannel.data import write_dataset
from sidechannel.problems import col_arm
from sidechannel.problems.col_arm import ColArm
from sidechannel.problems.simulation import BUDGET, REACHED, Simulation


def rate(problem, chunk: int, seconds: float, rng) -> tuple[float, int]:
    """Examples per second of problem.generate(chunk) over at least `seconds`."""
    problem.generate(min(chunk, 100), rng)  # compile / load caches first
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        n += len(problem.generate(chunk, rng))
    return n / (time.perf_counter() - start), n


def file_rate(problem, n: int) -> float:
    """Examples per second of write_dataset(workers=2), start-up included."""
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        write_dataset(Path(folder) / "bench.h5", problem, n, seed=0, workers=2, progress=False)
        return n / (time.perf_counter() - start)


def simulation_stats(scenes: int, draws: int, rng) -> dict:
    p = Simulation()
    tris, occ = p.obstacles(scenes, rng)
    rep_tris, rep_occ = np.repeat(tris, draws, 0), np.repeat(occ, draws, 0)
    start, goal, bad = p.endpoints(rep_occ, rng)
    assert not bad.any()
    outcome = p.simulate(rep_tris, start, goal)
    reached = (outcome == REACHED).reshape(scenes, draws)
    per_scene = reached.mean(axis=1)
    return {
        "reached": float(reached.mean()),
        "budget_exhausted": int((outcome == BUDGET).sum()),
        "examples": scenes * draws,
        # The best any grid-only predictor can do: for each grid, the majority label.
        "grid_only_bayes_error": float(np.minimum(per_scene, 1 - per_scene).mean()),
        "occupied_fraction": float(occ.mean()),
    }


def col_arm_stats(n: int, ks: int, sets: int, rng) -> dict:
    p = ColArm()
    t = p.generate(n, rng).target
    # Side only: for a fixed step, the spread of the target over people sets.
    side = []
    for k in rng.integers(0, col_arm.STEPS, size=ks):
        cyl, count = p.cylinders(sets, rng)
        j = p.steps_to_collision(np.full(sets, k), cyl, count)
        j = j[j >= 0].astype(float)
        side.append(j.var())
    never = ColArm(require_collision=False)
    cyl, count = never.cylinders(n, rng)
    j = never.steps_to_collision(rng.integers(0, col_arm.STEPS, size=n), cyl, count)
    hist, edges = np.histogram(t, bins=[0, 1, 50, 100, 250, 500, 1000, 2000, 3000, 4726])
    return {
        "examples": n,
        "zero": float(np.mean(t == 0)),
        "mean": float(t.mean()),
        "std": float(t.std()),
        "quantiles": {str(q): float(np.quantile(t, q)) for q in (0.1, 0.25, 0.5, 0.75, 0.9, 0.99)},
        "histogram": {f"[{int(a)},{int(b)})": int(c) for a, b, c in zip(edges[:-1], edges[1:], hist)},
        "side_only_rmse": float(np.sqrt(np.mean(side))),
        "never_hit_fraction_before_rejection": float(np.mean(j < 0)),
    }


def cache_stats() -> dict:
    """Build the path cache in an empty folder twice (the first build in a process also
    loads or compiles the numba kernels), then load it."""
    out = {}
    with tempfile.TemporaryDirectory() as folder:
        old = os.environ.get("SIDECHANNEL_CACHE_DIR")
        os.environ["SIDECHANNEL_CACHE_DIR"] = folder
        try:
            for label in ("first_build_s", "rebuild_s"):
                col_arm._MEMO.clear()
                for f in Path(folder).glob("*"):
                    f.unlink()
                start = time.perf_counter()
                col_arm.path_geometry()
                out[label] = time.perf_counter() - start
            col_arm._MEMO.clear()
            start = time.perf_counter()
            geom = col_arm.path_geometry()
            out["load_s"] = time.perf_counter() - start
            out["file_mb"] = col_arm.cache_file().stat().st_size / 1e6
            out["robot_voxels_per_step"] = float(np.diff(geom.vox_offsets).mean())
        finally:
            if old is None:
                del os.environ["SIDECHANNEL_CACHE_DIR"]
            else:
                os.environ["SIDECHANNEL_CACHE_DIR"] = old
            col_arm._MEMO.clear()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="timing window per problem")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    cache = cache_stats()
    sim_rate, sim_n = rate(Simulation(), 2000, args.seconds, rng)
    arm_rate, arm_n = rate(ColArm(), 1000, args.seconds, rng)
    sim_file = file_rate(Simulation(), 100_000)
    arm_file = file_rate(ColArm(), 50_000)
    sim = simulation_stats(400, 100, rng)
    arm = col_arm_stats(20000, 40, 400, rng)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores\n")
    print(f"{'problem':<14}{'generate/s':>12}{'file/s':>10}{'target':>8}   timed")
    print(f"{'simulation-v1':<14}{sim_rate:>12,.0f}{sim_file:>10,.0f}{2000:>8,}   {sim_n:,} in chunks of 2000; file 100,000")
    print(f"{'col-arm-v1':<14}{arm_rate:>12,.0f}{arm_file:>10,.0f}{1000:>8,}   {arm_n:,} in chunks of 1000; file 50,000")
    print("(generate/s: one process, one core; file/s: write_dataset with 2 worker processes, start-up included)")
    print(
        f"\nCol Arm path cache: first build {cache['first_build_s']:.2f} s (incl. numba kernel load/compile), rebuild "
        f"{cache['rebuild_s']:.2f} s, load {cache['load_s']:.2f} s, {cache['file_mb']:.1f} MB "
        f"({cache['robot_voxels_per_step']:.0f} robot voxels per step)"
    )
    print(
        f"\nSimulation: {sim['reached']:.1%} reached over {sim['examples']:,} examples, grid-only Bayes error "
        f"{sim['grid_only_bayes_error']:.1%} (paper's baseline CNN: 47.0%), {sim['occupied_fraction']:.1%} of cells "
        f"occupied, step budget exhausted {sim['budget_exhausted']} times"
    )
    q = arm["quantiles"]
    print(
        f"Col Arm targets over {arm['examples']:,}: {arm['zero']:.1%} zero (colliding now), mean {arm['mean']:.0f}, "
        f"std {arm['std']:.0f}, quantiles 10/25/50/75/90/99% = "
        + "/".join(f"{v:.0f}" for v in q.values())
        + f"; side-only RMSE {arm['side_only_rmse']:.0f}; {arm['never_hit_fraction_before_rejection']:.1%} of people sets "
        "never hit (redrawn)"
    )
    print("  histogram: " + ", ".join(f"{k} {v}" for k, v in arm["histogram"].items()))

    out = Path(__file__).parent / "results" / "generators_ii.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()},
                "examples_per_s": {"simulation-v1": sim_rate, "col-arm-v1": arm_rate},
                "file_examples_per_s_2_workers": {"simulation-v1": sim_file, "col-arm-v1": arm_file},
                "targets_per_s": {"simulation-v1": 2000, "col-arm-v1": 1000},
                "col_arm_cache": cache,
                "simulation": sim,
                "col_arm": arm,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
