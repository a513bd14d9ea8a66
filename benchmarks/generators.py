"""Generator speed: labelled examples per second, vectorized vs one example at a time.

For each problem: `problem.generate` in one process, the per-example reference of
`sidechannel.problems.reference` (plain Python, exact arithmetic; the version the tests
trust), their ratio, and `write_dataset` with 2 workers (generate + pack + compress +
write). Then a million 2D Block examples through `write_dataset`. Prints a table and
writes benchmarks/results/generators.json.

    .venv/bin/python benchmarks/generators.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from sidechannel.data import write_dataset
from sidechannel.problems import get_problem, reference

# problem -> (target examples/s, examples for the fast run, examples for the reference)
PROBLEMS = {
    "2d-block-v1": (100_000, 200_000, 2_000),
    "2d-indep-v1": (100_000, 200_000, 2_000),
    "3d-block-v1": (20_000, 50_000, 300),
    "col2d-f-v1": (5_000, 20_000, 300),
    "col2d-v-v1": (5_000, 20_000, 300),
}


def rate(fn, n: int, repeats: int) -> float:
    """Best examples/s over `repeats` timed calls of fn(n)."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn(n)
        best = min(best, time.perf_counter() - start)
    return n / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a tenth of the examples, one repeat")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "generators.json")
    args = parser.parse_args()
    scale, repeats = (10, 1) if args.quick else (1, 3)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for pid, (target, n_fast, n_slow) in PROBLEMS.items():
            problem = get_problem(pid)
            n_fast, n_slow = n_fast // scale, max(20, n_slow // scale)
            problem.generate(100, np.random.default_rng(0))  # compile / load the numba cache
            fast = rate(lambda n: problem.generate(n, np.random.default_rng(1)), n_fast, repeats)
            slow = rate(lambda n: reference.generate(problem, n, np.random.default_rng(1)), n_slow, 1)
            path = Path(tmp) / f"{pid}.h5"
            start = time.perf_counter()
            write_dataset(path, problem, n_fast, seed=0, workers=2, progress=False)
            file_rate = n_fast / (time.perf_counter() - start)
            rows[pid] = {
                "examples_per_s": fast,
                "reference_examples_per_s": slow,
                "speedup": fast / slow,
                "target_examples_per_s": target,
                "meets_target": fast >= target,
                "file_examples_per_s_2_workers": file_rate,
                "file_bytes_per_example": path.stat().st_size / n_fast,
            }
            print(f"{pid}: {fast:,.0f}/s", flush=True)
        n_million = 1_000_000 // scale
        start = time.perf_counter()
        path = write_dataset(Path(tmp) / "million.h5", get_problem("2d-block-v1"), n_million, seed=0, workers=2, progress=False)
        million = {"n": n_million, "seconds": time.perf_counter() - start, "megabytes": path.stat().st_size / 1e6}

    head = f"{'problem':<13}{'fast ex/s':>12}{'target':>9}{'per-example ex/s':>18}{'speedup':>9}{'file ex/s (2w)':>16}{'B/ex':>7}"
    print("\n" + head)
    for pid, r in rows.items():
        print(
            f"{pid:<13}{r['examples_per_s']:>12,.0f}{r['target_examples_per_s']:>9,}{r['reference_examples_per_s']:>18,.0f}"
            f"{r['speedup']:>8,.0f}x{r['file_examples_per_s_2_workers']:>16,.0f}{r['file_bytes_per_example']:>7.0f}"
        )
    print(
        f"\n{million['n']:,} 2D Block examples generated and written (2 workers): {million['seconds']:.1f} s, "
        f"{million['megabytes']:.1f} MB (target < 60 s)"
    )
    machine = {
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"machine": machine, "quick": args.quick, "problems": rows, "million_2d_block": million}, indent=2) + "\n"
    )


if __name__ == "__main__":
    main()
