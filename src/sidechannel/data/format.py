"""The dataset file's layout (format version 1) and what it costs: bytes per example, the
file's size bound, and the check that a set fits in memory. See `sidechannel.data` for the
layout itself."""

from __future__ import annotations

import math

import numpy as np

from sidechannel.errors import UserError
from sidechannel.problems import Problem

FORMAT_VERSION = 1
DEFAULT_CHUNK = 4096  # generator rows per seed; part of what a file's contents depend on
COMPRESSION = dict(compression="gzip", compression_opts=1, fletcher32=True)


def cells(problem: Problem) -> int:
    return math.prod(problem.grid_shape)


def block_rows(problem: Problem, chunk: int) -> int:
    # Rows per HDF5 chunk: about 256 KB of packed grids, a power of two so that it
    # divides the default generator chunk (partial-chunk writes recompress).
    packed = math.ceil(cells(problem) / 8)
    rows = 1 << max(4, (2**18 // packed).bit_length() - 1)
    return max(1, min(rows, chunk, DEFAULT_CHUNK))


def file_bound(problem: Problem, n: int) -> int:
    """An upper bound on a dataset file's size: uncompressed packed rows (gzip at
    level 1 does not grow them by more than a little) plus 1 MB for metadata."""
    row = math.ceil(cells(problem) / 8) + 4 * problem.side_dim + problem.task.target_dtype.itemsize
    return int(n * row * 1.01) + 2**20


def example_bytes(problem: Problem) -> int:
    """Bytes of one example in memory, unpacked (grid as uint8, side, target)."""
    return cells(problem) + 4 * problem.side_dim + problem.task.target_dtype.itemsize


def available_memory() -> int | None:
    """Bytes of memory available to new allocations (Linux /proc/meminfo), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(
    problem: Problem, n: int, what: str, hint: str = "use fewer examples, or a dataset file written by `sidechannel generate`"
) -> None:
    """Refuse up front to hold `n` examples of `problem` in memory when they need more
    than half of the available memory (a generator also makes temporaries of a few
    times its output)."""
    need = n * example_bytes(problem)
    free = available_memory()
    if free is not None and need > free // 2:
        raise UserError(
            f"{what}: {n:,} examples of {problem.id} need {need / 2**30:,.1f} GiB in memory "
            f"({example_bytes(problem):,} bytes each), more than half of the {free / 2**30:,.1f} GiB available; {hint}"
        )


def pack_main(main: np.ndarray) -> np.ndarray:
    return np.packbits(main.reshape(len(main), -1), axis=1)


def failure_reason(err: Exception) -> str:
    """The first line of an error's message, for a one-line refusal."""
    return str(err).split("\n")[0].strip() or type(err).__name__
