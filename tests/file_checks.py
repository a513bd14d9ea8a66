"""Checks shared by the problem tests."""

from __future__ import annotations

import numpy as np

from sidechannel.problems import Problem


def assert_two_worker_file_equals_one_worker(problem: Problem, tmp_path) -> None:
    """After the problem's kernels ran in this process, a file written by 2 forked workers
    equals one written by 1: the kernels survive the fork (a numba OpenMP pool would not)
    and the file does not depend on the worker count."""
    from sidechannel.data import open_dataset, write_dataset

    problem.generate(8, np.random.default_rng(0))
    one = write_dataset(tmp_path / "one.h5", problem, 48, seed=5, chunk=16, workers=1, progress=False)
    two = write_dataset(tmp_path / "two.h5", problem, 48, seed=5, chunk=16, workers=2, progress=False)
    with open_dataset(one) as a, open_dataset(two) as b:
        x, y = a.load(), b.load()
    for name in ("main", "side", "target"):
        np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
