"""CPU cost per step of a fixed training set's mini-batch (paper Section III-F: mini-batches of
the training set, in epoch-wise permutations): the indices, and the gather of a 2D Indep batch.

`fresh` draws the epoch's permutation again every step (the trainer until this benchmark was
written); `kept` is `sidechannel.batches.batch_indices`, which draws it once per epoch. Both
give the same indices (tests/test_train.py checks it). CPU seconds of this process, one
thread. Prints a table and writes benchmarks/results/batch_order.json.

    .venv/bin/python benchmarks/batch_order.py [--steps 200]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tune_vs_compare import cpu_flags

from sidechannel.batches import Examples, batch_indices, epoch_order
from sidechannel.experiments.compare import machine_description
from sidechannel.problems import get_problem
from sidechannel.streams import STREAM_TRAIN_SET, seeded

SIZES = (20_000, 200_000, 1_000_000)  # the cpu preset's Col sets, its grid sets, the paper's


def fresh_indices(seed: int, step: int, n: int, batch_size: int) -> np.ndarray:
    """batch_indices with nothing kept: the permutation drawn again, as before the cache."""
    epoch_order.cache_clear()
    return batch_indices(seed, step, n, batch_size)


def per_step_ms(fn, steps: int) -> float:
    start = time.process_time()
    for step in range(steps):
        fn(step)
    return (time.process_time() - start) / steps * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    problem, batch = get_problem("2d-indep"), 100
    rows = []
    for n in SIZES:
        examples = Examples(problem.generate(n, seeded(0, STREAM_TRAIN_SET)))
        epoch_order.cache_clear()
        row = {
            "train_size": n,
            "fresh_indices_ms": per_step_ms(lambda s: fresh_indices(0, s, n, batch), args.steps),
            "kept_indices_ms": per_step_ms(lambda s: batch_indices(0, s, n, batch), args.steps),
            "gather_ms": per_step_ms(lambda s: examples.get(batch_indices(0, s, n, batch)), args.steps),
        }
        rows.append(row)
    machine = f"{machine_description()} ({cpu_flags()})"
    print(f"machine: {machine}; batch {batch}, 2D Indep (20x20 uint8 grids), {args.steps} steps, CPU ms per step")
    print(f"{'train_size':>10} {'fresh perm':>11} {'kept perm':>10} {'kept + gather':>14}")
    for r in rows:
        print(f"{r['train_size']:>10,} {r['fresh_indices_ms']:>11.2f} {r['kept_indices_ms']:>10.3f} {r['gather_ms']:>14.3f}")
    out = Path(__file__).parent / "results" / "batch_order.json"
    out.write_text(json.dumps({"machine": machine, "batch_size": batch, "steps": args.steps, "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
