"""Writing dataset files: `write_dataset` generates a problem's examples in chunks (chunk i
from child i of `np.random.SeedSequence(seed)`, so a file is a function of (problem,
params, seed, chunk) whatever the number of workers) into a temporary file that is renamed
into place once complete; `save_batch` writes examples already in memory the same way."""

from __future__ import annotations

import concurrent.futures as cf
import json
import math
import multiprocessing
import os
import sys
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from sidechannel import __version__
from sidechannel.data.format import COMPRESSION, DEFAULT_CHUNK, FORMAT_VERSION, block_rows, cells, check_memory, file_bound, pack_main
from sidechannel.errors import UserError
from sidechannel.fsio import atomic_h5, check_file_target
from sidechannel.problems import Batch, Problem
from sidechannel.processes import die_with_parent


def _generate_chunk(problem: Problem, seed: np.random.SeedSequence, size: int):
    # Runs in a worker process: generate, then pack there so less crosses the pipe.
    batch = problem.generate(size, np.random.default_rng(seed))
    return pack_main(batch.main), batch.side, batch.target


def _create(f: h5py.File, problem: Problem, n: int, chunk: int, attrs: dict) -> None:
    rows = min(block_rows(problem, chunk), n)
    packed = math.ceil(cells(problem) / 8)
    main = f.create_dataset("main", shape=(n, packed), dtype=np.uint8, chunks=(rows, packed), **COMPRESSION)
    main.attrs["packbits"] = 1
    f.create_dataset("side", shape=(n, problem.side_dim), dtype=np.float32, chunks=(rows, problem.side_dim), **COMPRESSION)
    f.create_dataset("target", shape=(n,), dtype=problem.task.target_dtype, chunks=(rows,), **COMPRESSION)
    f.attrs.update(
        {
            "format": "sidechannel-dataset",
            "format_version": FORMAT_VERSION,
            "problem_id": problem.id,
            "params": json.dumps(problem.params(), sort_keys=True),
            "n": n,
            "chunk": chunk,
            "package_version": __version__,
            **attrs,
        }
    )


def write_dataset(
    path: str | Path,
    problem: Problem,
    n: int,
    seed: int,
    *,
    chunk: int = DEFAULT_CHUNK,
    workers: int = 2,
    progress: bool = True,
) -> Path:
    """Generate `n` examples of `problem` from `seed` into the HDF5 file `path`.

    Memory stays bounded by about 2 * workers chunks whatever `n` is. Returns the path."""
    path = Path(path)
    for name, value, low in (("n", n, 1), ("chunk", chunk, 1), ("workers", workers, 1), ("seed", seed, 0)):
        if not isinstance(value, (int, np.integer)) or value < low:
            raise UserError(f"{name} must be an integer >= {low}, got {value!r}")
    # Lazily: child i of SeedSequence(seed), exactly what .spawn() would give, without
    # a list of n / chunk seeds up front.
    count = math.ceil(n / chunk)
    sizes = (min(chunk, n - start) for start in range(0, n, chunk))
    seeds = (np.random.SeedSequence(seed, spawn_key=(i,)) for i in range(count))
    workers = min(workers, count)  # more would idle

    check_file_target(path)
    check_memory(
        problem, 2 * workers * min(chunk, n), "generator chunks in flight (2 x workers x chunk)", "use a smaller chunk or fewer workers"
    )

    def fill(f: h5py.File, check) -> None:
        _create(f, problem, n, chunk, {"seed": seed})
        with (
            _Chunks(problem, seeds, sizes, workers) as chunks,
            _progress(progress, f"{problem.id} -> {path.name}", n) as advance,
        ):
            start = 0
            for main, side, target in chunks:
                stop = start + len(target)
                f["main"][start:stop] = main
                f["side"][start:stop] = side
                f["target"][start:stop] = target
                check()
                start = stop
                advance(len(target))

    atomic_h5(path, fill, need=file_bound(problem, n))
    return path


class _Chunks:
    """Generated chunks in order, at most 2 * workers of them in flight.

    Entering starts the worker processes and queues the first chunks. They are forked
    where the platform allows it: a spawned worker would re-import the caller's main
    module (for the command line, torch and every sub-command); forking before any
    other thread starts (the progress bar's) keeps that safe. Workers only run numpy
    and numba code."""

    def __init__(self, problem: Problem, seeds: list, sizes: list[int], workers: int):
        self.problem, self.workers = problem, workers
        self.jobs = iter(zip(seeds, sizes))
        self.pending: deque[cf.Future] = deque()
        self.pool: cf.ProcessPoolExecutor | None = None

    def __enter__(self) -> _Chunks:
        if self.workers > 1:
            method = "fork" if sys.platform == "linux" else "spawn"
            self.pool = cf.ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context(method), initializer=die_with_parent, initargs=(os.getpid(),)
            )
            for _ in range(2 * self.workers):
                self._submit()
        return self

    def _submit(self) -> None:
        job = next(self.jobs, None)
        if job is not None:
            self.pending.append(self.pool.submit(_generate_chunk, self.problem, *job))

    def __iter__(self) -> Iterator[tuple]:
        if self.pool is None:
            for seq, size in self.jobs:
                yield _generate_chunk(self.problem, seq, size)
            return
        while self.pending:
            result = self.pending.popleft().result()
            self._submit()
            yield result

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            for future in self.pending:  # stopped early (an error, Ctrl-C): drop queued work
                future.cancel()
            self.pool.shutdown()


class _progress:
    """A rich progress bar (or nothing) as a context giving an `advance(k)` function."""

    def __init__(self, enabled: bool, label: str, total: int):
        self.enabled, self.label, self.total = enabled, label, total

    def __enter__(self):
        if not self.enabled:
            return lambda k: None
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
        )
        self.bar.start()
        task = self.bar.add_task(self.label, total=self.total)
        return lambda k: self.bar.advance(task, k)

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.stop()


def save_batch(path: str | Path, problem: Problem, batch: Batch, **attrs) -> Path:
    """Write examples already in memory (your own, or a generator's) in the dataset
    layout, atomically; `attrs` are extra metadata (e.g. seed=3)."""
    return write_batch(Path(path), problem, batch, attrs)


def write_batch(path: Path, problem: Problem, batch: Batch, attrs: dict) -> Path:
    _check_batch(problem, batch)

    def fill(f: h5py.File, check) -> None:
        _create(f, problem, len(batch), DEFAULT_CHUNK, attrs)
        f["main"][:] = pack_main(batch.main)
        f["side"][:] = batch.side
        f["target"][:] = batch.target

    atomic_h5(path, fill, need=file_bound(problem, len(batch)))
    return path


def _check_batch(problem: Problem, batch: Batch) -> None:
    n = len(batch)
    expect = {
        "main": ((n, *problem.grid_shape), np.dtype(np.uint8)),
        "side": ((n, problem.side_dim), np.dtype(np.float32)),
        "target": ((n,), problem.task.target_dtype),
    }
    for name, (shape, dtype) in expect.items():
        array = getattr(batch, name)
        if array.shape != shape or array.dtype != dtype:
            raise UserError(f"{name} is {array.dtype} {array.shape}, expected {dtype} {shape} for {problem.id}")
