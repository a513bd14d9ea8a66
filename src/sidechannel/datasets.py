"""Dataset files: the labelled examples of one problem in one HDF5 file (paper Section IV:
"millions of examples are available for training").

Layout (format version 1); a file in this layout, however it was made, can be trained on:

    main     uint8, (n, ceil(cells / 8)) with attribute packbits = 1: each grid flattened
             in C order and bit-packed by np.packbits (what `write_dataset` writes), or
             (n, *grid_shape) 0/1 values without that attribute
    side     float32, (n, side_dim)
    target   int64 class labels (classification) or float32 values (regression), (n,)
    attrs    format_version = 1, problem_id (e.g. "2d-block-v1"), complete = True, and
             optionally params (JSON of the generator parameters; defaults otherwise),
             seed, n, chunk, package_version, format = "sidechannel-dataset";
             problem (JSON) makes the file self-describing: written by `import_arrays`
             (`sidechannel import`), it describes the user's own problem (grid shape,
             side size, task, classes or target range, side range, network; see
             problems/imported.py) and problem_id is then its name, registered nowhere

`write_dataset` generates in chunks of `chunk` rows; chunk i is drawn from child i of
`np.random.SeedSequence(seed)`, so a file is a function of (problem, params, seed,
chunk) whatever the number of workers. It writes to a temporary file in the same
folder, sets `complete` last, and renames it into place, so an interrupted run never
leaves a file that looks finished. Datasets are gzip-compressed (level 1) with
fletcher32 checksums, so corruption is detected on reading instead of being trained on.
Bit-packing then gzip gives 20 bytes per 2D Block example (400 raw) and writes about
four times faster than gzip alone.

`open_dataset` reads lazily: rows are decoded only when asked for, so a file larger
than memory can be trained on. `iter_batches` shuffles in two levels because random
single rows are slow to read from compressed chunks: it visits the storage blocks
(HDF5 chunks of contiguous rows) in random order, fills a buffer of about
`buffer_bytes` of decoded rows from several blocks, and shuffles rows within it.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import math
import multiprocessing
import os
import re
import sys
import threading
import time
import warnings
import zipfile
from collections import deque
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path

import h5py
import numpy as np

from sidechannel import __version__, limits
from sidechannel.errors import UserError
from sidechannel.fsio import atomic_h5, check_file_target, os_error
from sidechannel.problems import Batch, Problem, get_problem
from sidechannel.problems.base import problem_class
from sidechannel.problems.imported import ImportedProblem, check_name, from_arrays, registered_like

FORMAT_VERSION = 1
DEFAULT_CHUNK = 4096  # generator rows per seed; part of what a file's contents depend on
_COMPRESSION = dict(compression="gzip", compression_opts=1, fletcher32=True)


def _cells(problem: Problem) -> int:
    return math.prod(problem.grid_shape)


def _block_rows(problem: Problem, chunk: int) -> int:
    # Rows per HDF5 chunk: about 256 KB of packed grids, a power of two so that it
    # divides the default generator chunk (partial-chunk writes recompress).
    packed = math.ceil(_cells(problem) / 8)
    rows = 1 << max(4, (2**18 // packed).bit_length() - 1)
    return max(1, min(rows, chunk, DEFAULT_CHUNK))


def _file_bound(problem: Problem, n: int) -> int:
    """An upper bound on a dataset file's size: uncompressed packed rows (gzip at
    level 1 does not grow them by more than a little) plus 1 MB for metadata."""
    row = math.ceil(_cells(problem) / 8) + 4 * problem.side_dim + problem.task.target_dtype.itemsize
    return int(n * row * 1.01) + 2**20


def example_bytes(problem: Problem) -> int:
    """Bytes of one example in memory, unpacked (grid as uint8, side, target)."""
    return _cells(problem) + 4 * problem.side_dim + problem.task.target_dtype.itemsize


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


def _pack(main: np.ndarray) -> np.ndarray:
    return np.packbits(main.reshape(len(main), -1), axis=1)


def _generate_chunk(problem: Problem, seed: np.random.SeedSequence, size: int):
    # Runs in a worker process: generate, then pack there so less crosses the pipe.
    batch = problem.generate(size, np.random.default_rng(seed))
    return _pack(batch.main), batch.side, batch.target


def _create(f: h5py.File, problem: Problem, n: int, chunk: int, attrs: dict) -> None:
    rows = min(_block_rows(problem, chunk), n)
    packed = math.ceil(_cells(problem) / 8)
    main = f.create_dataset("main", shape=(n, packed), dtype=np.uint8, chunks=(rows, packed), **_COMPRESSION)
    main.attrs["packbits"] = 1
    f.create_dataset("side", shape=(n, problem.side_dim), dtype=np.float32, chunks=(rows, problem.side_dim), **_COMPRESSION)
    f.create_dataset("target", shape=(n,), dtype=problem.task.target_dtype, chunks=(rows,), **_COMPRESSION)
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

    atomic_h5(path, fill, need=_file_bound(problem, n))
    return path


def die_with_parent(parent: int) -> None:
    """Worker initializer: end this worker when its parent dies, however it dies
    (`kill -9` included), instead of working on for nobody (generate's chunk workers,
    compare's and tune's training processes). On Linux the kernel
    sends SIGKILL at the parent's death (PR_SET_PDEATHSIG); everywhere a daemon
    thread also checks once a second that the parent is still the one that started
    the worker (a dead parent's children are adopted by another process)."""
    if sys.platform == "linux":
        import ctypes
        import signal

        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the line above took effect
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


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
    return _write_batch(Path(path), problem, batch, attrs)


def _write_batch(path: Path, problem: Problem, batch: Batch, attrs: dict) -> Path:
    _check_batch(problem, batch)

    def fill(f: h5py.File, check) -> None:
        _create(f, problem, len(batch), DEFAULT_CHUNK, attrs)
        f["main"][:] = _pack(batch.main)
        f["side"][:] = batch.side
        f["target"][:] = batch.target

    atomic_h5(path, fill, need=_file_bound(problem, len(batch)))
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


# --- reading --------------------------------------------------------------------------


class DatasetFile:
    """A dataset file opened for lazy reading (see the module docstring).

    len(ds) rows; ds.problem is the problem rebuilt from the file's metadata; ds.attrs
    the metadata. Use as a context manager, or call close()."""

    def __init__(self, path: Path, f: h5py.File, problem: Problem):
        self.path = path
        self.problem = problem
        self.attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}
        self._f = f
        self._main, self._side, self._target = f["main"], f["side"], f["target"]
        self._packed = bool(self._main.attrs.get("packbits", 0))
        self._n = self._target.shape[0]
        # Storage blocks of about 256 KB, whole HDF5 chunks where the file is chunked.
        base = self._main.chunks[0] if self._main.chunks else 1
        want = max(1, 2**18 // max(1, self._main.dtype.itemsize * math.prod(self._main.shape[1:])))
        self.block_rows = base * max(1, want // base)

    def __len__(self) -> int:
        return self._n

    def __enter__(self) -> DatasetFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    def __getstate__(self):  # reopen by path in another process (e.g. a DataLoader worker)
        return {"path": self.path, "problem_id": self.problem.id}

    def __setstate__(self, state):
        other = open_dataset(state["path"], state["problem_id"])
        self.__dict__.update(other.__dict__)

    def _decode(self, main: np.ndarray) -> np.ndarray:
        if self._packed:
            main = np.unpackbits(main, axis=1, count=_cells(self.problem))
        return main.reshape(len(main), *self.problem.grid_shape)

    def _rows(self, index) -> Batch:
        try:
            main, side, target = self._main[index], self._side[index], self._target[index]
        except OSError as err:
            raise UserError(f"{self.path}: cannot read rows ({_reason(err)}); the file is corrupted") from None
        return Batch(main=self._decode(main), side=side, target=target)

    def read(self, start: int, stop: int) -> Batch:
        """Rows start <= i < stop (clipped to the file)."""
        start, stop, _ = slice(start, stop).indices(self._n)
        return self._rows(slice(start, max(start, stop)))

    def read_indices(self, idx) -> Batch:
        """Rows at the given indices, in that order (repeats allowed). Random rows cost
        a chunk decompression each unless the chunk is cached (64 MB of chunks per
        dataset are); for passes over a large file prefer `iter_batches`."""
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= self._n):
            raise IndexError(f"row indices must be in [0, {self._n}), got {idx.min()}..{idx.max()}")
        rows, inverse = np.unique(idx, return_inverse=True)  # h5py wants increasing indices
        return take_rows(self._rows(rows), inverse)

    def validate(self, block_rows: int | None = None) -> None:
        """Check every row's values against the problem before training on them:
        grid cells in {0, 1} (always true of bit-packed grids), side values finite,
        targets one of the classes 0..num_classes-1 (classification) or finite and in
        the target range (regression). The whole file is read, `block_rows` rows at a
        time (default: 65,536, fewer where that is more than 64 MB of stored rows), so
        memory stays bounded however large it is. The first bad row is a one-line
        `UserError`."""
        p = self.problem
        if block_rows is None:
            row_bytes = math.prod(self._main.shape[1:]) + 4 * p.side_dim + 8
            block_rows = max(1, min(65536, 2**26 // row_bytes))
        lo, hi = p.target_range
        slack = 1e-6 * max(1.0, hi - lo)  # float32 rounding of values on the bounds
        for start in range(0, self._n, block_rows):
            try:
                main, side, target = (d[start : start + block_rows] for d in (self._main, self._side, self._target))
            except OSError as err:
                raise UserError(f"{self.path}: cannot read rows ({_reason(err)}); the file is corrupted") from None
            if not self._packed and main.size and main.max() > 1:
                row = start + int(np.argwhere(main.reshape(len(main), -1) > 1)[0, 0])
                raise UserError(
                    f"{self.path}: grid of row {row} has a cell value {int(main[row - start].max())}; grids hold 0 (free) or 1 (occupied)"
                )
            bad = ~np.isfinite(side).all(axis=1)
            if bad.any():
                row = start + int(np.argmax(bad))
                raise UserError(f"{self.path}: side channel of row {row} is not finite ({side[row - start].tolist()})")
            if p.task.classification:
                bad = (target < 0) | (target >= p.num_classes)
                allowed = f"one of the classes 0..{p.num_classes - 1} of {p.id}"
            else:
                bad = ~np.isfinite(target) | (target < lo - slack) | (target > hi + slack)
                allowed = f"in {p.id}'s target range [{lo:g}, {hi:g}]"
            if bad.any():
                row = start + int(np.argmax(bad))
                raise UserError(f"{self.path}: target of row {row} is {target[row - start].item()!r}, not {allowed}")

    def load(self) -> Batch:
        """All rows in memory (for small files)."""
        return self.read(0, self._n)

    def iter_batches(
        self,
        batch_size: int,
        rng: np.random.Generator | None = None,
        *,
        shuffle: bool = True,
        drop_last: bool = False,
        buffer_bytes: int = 2**28,
        block_rows: int | None = None,
    ) -> Iterator[Batch]:
        """One pass over the file in batches of `batch_size` rows (the last one shorter
        unless `drop_last`). With `shuffle`, blocks of `block_rows` contiguous rows
        (default `self.block_rows`, whole storage chunks of about 256 KB) come in random
        order and rows are shuffled within a buffer of about `buffer_bytes` of decoded
        rows; every row is visited exactly once. `rng` drives the shuffle."""
        if batch_size < 1:
            raise UserError(f"batch_size must be >= 1, got {batch_size}")
        if shuffle and rng is None:
            raise ValueError("iter_batches(shuffle=True) needs an rng")
        block = block_rows or self.block_rows
        starts = np.arange(0, self._n, block)
        order = rng.permutation(len(starts)) if shuffle else np.arange(len(starts))
        row_bytes = _cells(self.problem) + 4 * self.problem.side_dim + 8
        per_buffer = max(1, buffer_bytes // (block * row_bytes))
        carry: Batch | None = None
        for g in range(0, len(order), per_buffer):
            # Read the buffer's blocks in file order (faster); their rows get shuffled.
            parts = [self.read(s, s + block) for s in np.sort(starts[order[g : g + per_buffer]])]
            if carry is not None:
                parts.append(carry)
            buffer = concat_batches(parts, self.problem)
            if shuffle:
                buffer = take_rows(buffer, rng.permutation(len(buffer)))
            full = len(buffer) // batch_size * batch_size
            for s in range(0, full, batch_size):
                yield take_rows(buffer, slice(s, s + batch_size))
            carry = take_rows(buffer, slice(full, None)) if full < len(buffer) else None
        if carry is not None and not drop_last:
            yield carry


def take_rows(batch: Batch, index) -> Batch:
    return Batch(batch.main[index], batch.side[index], batch.target[index])


def concat_batches(parts: list[Batch], problem: Problem) -> Batch:
    if not parts:
        return Batch(
            np.zeros((0, *problem.grid_shape), np.uint8),
            np.zeros((0, problem.side_dim), np.float32),
            np.zeros(0, problem.task.target_dtype),
        )
    if len(parts) == 1:
        return parts[0]
    return Batch(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("main", "side", "target")))


def _reason(err: Exception) -> str:
    return str(err).split("\n")[0].strip() or type(err).__name__


def open_dataset(path: str | Path, problem_id: str | None = None, *, validate: bool = False) -> DatasetFile:
    """Open a dataset file for lazy reading, checking its layout and metadata.

    With `problem_id`, the file must hold that problem (a version-less id such as
    "2d-block" matches any version). With `validate`, every row's values are checked
    too (`DatasetFile.validate`; the trainer asks for it). Every mistake is a one-line
    `UserError`."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    try:
        # A 64 MB chunk cache per dataset: a 2D problem's million packed grids fit.
        f = h5py.File(path, "r", rdcc_nbytes=2**26, rdcc_nslots=100_003)
    except OSError as err:
        raise UserError(f"{path}: not a readable HDF5 file ({_reason(err)}); is it truncated or corrupted?") from None
    try:
        problem = _problem_of(path, f, problem_id)
        _check_layout(path, f, problem)
        ds = DatasetFile(path, f, problem)
        if validate:
            ds.validate()
    except BaseException:
        f.close()
        raise
    return ds


def _problem_of(path: Path, f: h5py.File, problem_id: str | None) -> Problem:
    attrs = f.attrs
    if "format_version" not in attrs:
        raise UserError(f"{path}: not a sidechannel dataset (no format_version attribute; layout in sidechannel.datasets)")
    version = _int_attr(path, attrs, "format_version")
    if version > FORMAT_VERSION:
        raise UserError(f"{path}: format version {version} is newer than this sidechannel reads ({FORMAT_VERSION}); upgrade sidechannel")
    if version < 1:
        raise UserError(f"{path}: format_version {version} is not a format version (this sidechannel reads 1 to {FORMAT_VERSION})")
    complete = attrs.get("complete", False)
    if not (_scalar(complete) and isinstance(complete, (bool, np.bool_, int, np.integer)) and complete):
        raise UserError(f"{path}: incomplete file (its writer did not finish, no complete=True attribute); write it again")
    if "problem" in attrs:
        return _described_problem(path, attrs, problem_id)
    if "problem_id" not in attrs:
        raise UserError(f"{path}: no problem_id attribute; it says which problem the rows belong to")
    pid = _text_attr(path, attrs, "problem_id", limit=200)
    try:
        cls = problem_class(pid)
    except UserError as err:
        raise UserError(f"{path}: {err}") from None
    if problem_id is not None and problem_class(problem_id) is not cls:
        raise UserError(f"{path} holds problem {cls.id}, not {problem_id}")
    params = _json_attr(path, attrs, "params") if "params" in attrs else {}
    if not isinstance(params, dict):
        raise UserError(f"{path}: params attribute must be a JSON object, got {type(params).__name__}")
    defaults = {fd.name: fd.default for fd in fields(cls)}
    params = {k: _typed(path, cls.id, k, v, defaults[k]) if k in defaults else v for k, v in params.items()}
    try:
        return get_problem(cls.id, **params)
    except UserError as err:
        raise UserError(f"{path}: {err}") from None


def _typed(path: Path, pid: str, key: str, value, default):
    """A generator parameter from a file's params, of its default's type (as the command
    line's `key=value` is read): a JSON list for a tuple of as many values; else a UserError."""

    def bad() -> UserError:
        shown = json.dumps(list(default) if isinstance(default, tuple) else default)
        return UserError(f"{path}: params attribute: {pid}'s {key} takes a value like {shown}, got {_shown_attr(value)}")

    if isinstance(default, tuple):
        if not isinstance(value, list) or len(value) != len(default):
            raise bad()
        return tuple(_typed(path, pid, key, v, d) for v, d in zip(value, default))
    if isinstance(default, bool) or isinstance(value, bool):
        if not (isinstance(default, bool) and isinstance(value, bool)):
            raise bad()
        return value
    if isinstance(default, int):
        if not isinstance(value, int):
            raise bad()
        return value
    if isinstance(default, float):
        if not isinstance(value, (int, float)):
            raise bad()
        return float(value)
    if isinstance(default, str) and not isinstance(value, str):
        raise bad()
    return value


def _scalar(value) -> bool:
    return not isinstance(value, np.ndarray) or value.ndim == 0


def _int_attr(path: Path, attrs, key: str) -> int:
    """An integer attribute (a Python or NumPy integer, not a bool); else a UserError."""
    value = attrs[key]
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise UserError(f"{path}: the {key} attribute must be an integer, got {_shown_attr(value)}")
    return int(value)


def _text_attr(path: Path, attrs, key: str, limit: int) -> str:
    """A string attribute (str, or UTF-8 bytes) of at most `limit` characters."""
    value = attrs[key]
    if isinstance(value, (bytes, np.bytes_)):
        try:
            value = bytes(value).decode("utf-8")
        except UnicodeDecodeError:
            raise UserError(f"{path}: the {key} attribute is not UTF-8 text") from None
    if not isinstance(value, str):
        raise UserError(f"{path}: the {key} attribute must be a string, got {_shown_attr(value)}")
    if len(value) > limit:
        raise UserError(f"{path}: the {key} attribute holds {len(value):,} characters, more than the {limit:,} it may")
    return value


def _shown_attr(value) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} ({value.dtype})"
    text = repr(value)
    return f"{type(value).__name__} {text[:40]}{'...' if len(text) > 40 else ''}"


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def _json_attr(path: Path, attrs, key: str):
    """A JSON attribute, parsed defensively: at most MAX_ATTRIBUTE_BYTES of UTF-8 text,
    nested at most MAX_JSON_DEPTH deep, integers of at most MAX_JSON_DIGITS digits
    (sidechannel.limits); whatever is wrong is a one-line UserError."""
    text = _text_attr(path, attrs, key, limit=limits.MAX_ATTRIBUTE_BYTES)
    # The depth, outside strings, before the parser recurses into it.
    bare = np.frombuffer(_JSON_STRING.sub('""', text).encode(), dtype=np.uint8)
    depth = np.cumsum(np.isin(bare, (ord("["), ord("{"))).astype(np.int64) - np.isin(bare, (ord("]"), ord("}"))))
    if len(depth) and depth.max() > limits.MAX_JSON_DEPTH:
        raise UserError(
            f"{path}: the {key} attribute is JSON nested {int(depth.max()):,} deep, more than {limits.MAX_JSON_DEPTH} (sidechannel.limits.MAX_JSON_DEPTH)"
        )

    def integer(digits: str) -> int:
        if len(digits.lstrip("-")) > limits.MAX_JSON_DIGITS:
            raise UserError(
                f"{path}: the {key} attribute holds an integer of {len(digits):,} digits, more than {limits.MAX_JSON_DIGITS} (sidechannel.limits.MAX_JSON_DIGITS)"
            )
        return int(digits)

    try:
        return json.loads(text, parse_int=integer)
    except UserError:
        raise
    except (ValueError, RecursionError) as err:  # JSONDecodeError is a ValueError
        raise UserError(f"{path}: {key} attribute is not valid JSON ({_reason(err)})") from None


def _described_problem(path: Path, attrs, problem_id: str | None) -> ImportedProblem:
    """The problem a self-describing file (from `sidechannel import`) describes."""
    try:
        problem = ImportedProblem.from_description(_json_attr(path, attrs, "problem"))
    except UserError as err:
        message = str(err)
        raise UserError(message if message.startswith(f"{path}: ") else f"{path}: {message}") from None
    pid = _text_attr(path, attrs, "problem_id", limit=200) if "problem_id" in attrs else ""
    if pid != problem.id:
        raise UserError(f"{path}: problem_id {pid!r} is not the described problem's name {problem.id!r}")
    if problem_id is not None and problem_id != problem.id:
        raise UserError(f"{path} holds problem {problem.id} (imported data), not {problem_id}")
    return problem


def _check_layout(path: Path, f: h5py.File, problem: Problem) -> None:
    target_dtype = problem.task.target_dtype
    grid = ", ".join(str(s) for s in problem.grid_shape)
    layout = f"main (n, {grid}) uint8, side (n, {problem.side_dim}) float32, target (n,) {target_dtype}"
    for name in ("main", "side", "target"):
        _check_stored(path, f, name, layout, problem)
    main, target = f["main"], f["target"]
    n = target.shape[0] if target.ndim else -1
    packed = bool(_int_attr(path, main.attrs, "packbits")) if "packbits" in main.attrs else False
    expect = {
        "main": ((n, math.ceil(_cells(problem) / 8)) if packed else (n, *problem.grid_shape), np.dtype(np.uint8)),
        "side": ((n, problem.side_dim), np.dtype(np.float32)),
        "target": ((n,), target_dtype),
    }
    for name, (shape, dtype) in expect.items():
        ds = f[name]
        if ds.shape != shape:
            what = "bit-packed " if name == "main" and packed else ""
            raise UserError(f"{path}: {name} has shape {ds.shape}, expected {what}{shape} for {problem.id}")
        if ds.dtype != dtype:
            raise UserError(f"{path}: {name} has dtype {ds.dtype}, expected {dtype} for {problem.id}")
    if "n" in f.attrs and _int_attr(path, f.attrs, "n") != n:
        raise UserError(f"{path}: metadata says n = {_int_attr(path, f.attrs, 'n')} but the datasets hold {n} rows")
    for name in ("main", "side", "target"):
        _check_allocated(path, f[name], name)


def _check_stored(path: Path, f: h5py.File, name: str, layout: str, problem: Problem) -> None:
    """`name` is a dataset whose rows are in this file: not a link (external or soft),
    not a virtual dataset, not raw data kept in an external file. Such a file could make
    a dataset read another file (any file the user can read) or loop forever."""
    try:
        link = f.get(name, getlink=True)
    except (KeyError, OSError, RuntimeError):
        link = None
    if link is None:
        raise UserError(f"{path}: no dataset {name!r}; a {problem.id} file holds {layout}")
    if not isinstance(link, h5py.HardLink):
        kind = "an external link to another file" if isinstance(link, h5py.ExternalLink) else f"a {type(link).__name__}"
        raise UserError(f"{path}: {name!r} is {kind}; a dataset file must hold its datasets itself (links are refused)")
    obj = f[name]
    if not isinstance(obj, h5py.Dataset):
        raise UserError(f"{path}: no dataset {name!r}; a {problem.id} file holds {layout}")
    if obj.is_virtual:
        raise UserError(f"{path}: {name!r} is a virtual dataset (its rows are in other files); a dataset file must hold its rows itself")
    if obj.external:
        raise UserError(f"{path}: {name!r} keeps its rows in external files; a dataset file must hold its rows itself")


def _check_allocated(path: Path, ds: h5py.Dataset, name: str) -> None:
    """Every row of `ds` is stored: a chunked dataset has all its chunks, a contiguous one
    its bytes. A file that declares a trillion rows it does not hold is refused here,
    before a pass over them would read fill values for days."""
    if ds.size == 0:
        return
    try:
        if ds.chunks:
            need = math.prod(math.ceil(s / c) for s, c in zip(ds.shape, ds.chunks))
            have = ds.id.get_num_chunks()
        else:
            need, have = ds.size * ds.dtype.itemsize, ds.id.get_storage_size()
    except (OSError, RuntimeError, AttributeError):
        return  # an HDF5 library without the query: reading reports what is missing
    if have < need:
        unit = "chunks" if ds.chunks else "bytes"
        raise UserError(
            f"{path}: {name} stores {have:,} of its {need:,} {unit}; rows the file declares are not in it (truncated or forged)"
        )


def resolve_problem(
    problem_id: str | None, params: dict | None = None, data: str | Path | None = None, test_data: str | Path | None = None
) -> Problem:
    """The problem a run trains on, from its config's problem, problem_params, data and
    test_data (the one place that decides it, for training, reports and plots).

    A self-describing file (from `sidechannel import`) names its own problem: it is that
    one, `problem_id` must be None or its name, and there are no parameters. Otherwise
    the registered problem `problem_id` (None: the data file's) with `params`; a data file
    of another problem is a UserError. A test file must fit the training problem."""
    params = params or {}
    if data is None:
        if problem_id is None:
            raise UserError("give a problem id or a dataset file (--data)")
        if test_data is not None:
            raise UserError("test_data given without data; give both files or neither")
        return get_problem(problem_id, **params)
    if problem_id is not None and problem_id not in _imported_names(data):
        problem_id = problem_class(problem_id).id  # the full id, for messages and checks
    with open_dataset(data, problem_id) as ds:
        problem = ds.problem
    if isinstance(problem, ImportedProblem):
        if params:
            raise UserError(f"problem {problem.id} is imported data and takes no parameters (got {', '.join(sorted(params))})")
    else:
        problem = get_problem(problem.id, **params)
    if test_data is not None:
        with open_dataset(test_data) as ds:
            _check_fits(test_data, ds.problem, problem)
    return problem


def _imported_names(path: str | Path) -> set[str]:
    """The problem name of a self-describing file, as a set (empty otherwise)."""
    try:
        with h5py.File(path, "r") as f:
            return {str(f.attrs["problem_id"])} if "problem" in f.attrs and "problem_id" in f.attrs else set()
    except OSError:
        return set()  # open_dataset says what is wrong with the file


def dataset_rows(path: str | Path) -> int:
    """Number of examples in a dataset file (checked as `open_dataset` checks it)."""
    with open_dataset(path) as ds:
        return len(ds)


def fingerprint(path: str | Path) -> dict:
    """A dataset file's provenance: {"path": absolute (links resolved), "bytes": size,
    "sha256": hex digest of the whole file, read in 1 MiB blocks}. A run keeps it for
    each file it trains on; a command that reads the file again compares the digest."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    h, size = hashlib.sha256(), 0
    try:
        with open(path, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
                size += len(block)
    except OSError as err:
        raise os_error(path, err, "read") from None
    return {"path": str(path.resolve()), "bytes": size, "sha256": h.hexdigest()}


def config_problem(cfg) -> Problem:
    """`resolve_problem` for a TrainConfig or its dict (a run folder's config.json)."""
    get = cfg.get if isinstance(cfg, dict) else lambda key: getattr(cfg, key)
    return resolve_problem(get("problem"), get("problem_params"), get("data"), get("test_data"))


def _check_fits(path, test: Problem, train: Problem) -> None:
    same = (test.id, test.grid_shape, test.side_dim, test.task) == (train.id, train.grid_shape, train.side_dim, train.task)
    if not same or (train.task.classification and test.num_classes > train.num_classes):
        raise UserError(
            f"{path} holds {test.id} ({_shape_words(test)}), which does not fit the training problem {train.id} ({_shape_words(train)})"
        )


def _shape_words(p: Problem) -> str:
    """E.g. '20x20 grid, side 4, classification, 2 classes' (classes only for classification)."""
    classes = f", {p.num_classes} classes" if p.task.classification else ""
    return f"{'x'.join(map(str, p.grid_shape))} grid, side {p.side_dim}, {p.task}{classes}"


# --- importing the user's own arrays ----------------------------------------------------


def load_arrays(
    main: str | Path | None = None, side: str | Path | None = None, target: str | Path | None = None, npz: str | Path | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(main, side, target) from three .npy files, or from one .npz holding arrays with
    those names; a missing or unreadable file is a UserError. Each array's header is read
    and checked first: numbers only (no Python objects), and a shape whose bytes the
    file holds, so an absurd header is refused before anything is allocated."""
    if npz is not None:
        if any(p is not None for p in (main, side, target)):
            raise UserError("give either --npz or all of --main, --side and --target, not both")
        z = _load(npz)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise UserError(f"{npz} is a single .npy array; give it with --main, --side or --target, or save all three with np.savez")
        with z:
            missing = [k for k in ("main", "side", "target") if k not in z.files]
            if missing:
                raise UserError(
                    f"{npz} has no array {', '.join(missing)}; it holds {', '.join(z.files) or 'nothing'} "
                    "(save with np.savez(FILE, main=..., side=..., target=...))"
                )
            # Members are read into memory (a zip cannot be mapped): their sizes first.
            need = 0
            for key in ("main", "side", "target"):
                info = z.zip.getinfo(f"{key}.npy")
                with z.zip.open(info) as member:
                    need += _check_header(f"{npz} (array {key})", member, info.file_size)
            _check_room(need, f"{npz}: its arrays")
            try:
                return z["main"], z["side"], z["target"]
            except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
                raise UserError(f"{npz}: not a NumPy .npz file of numbers ({_reason(err)})") from None
    if any(p is None for p in (main, side, target)):
        raise UserError("give all of --main, --side and --target (.npy files), or --npz")
    arrays = []
    for key, path in (("main", main), ("side", side), ("target", target)):
        arrays.append(_load(path))
        if isinstance(arrays[-1], np.lib.npyio.NpzFile):
            raise UserError(f"--{key} {path} is an .npz archive; give it with --npz, or one array per .npy file")
    return tuple(arrays)


def _load(path: str | Path):
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            if f.read(6) == np.lib.format.MAGIC_PREFIX:
                f.seek(0)
                _check_header(str(path), f, path.stat().st_size)
        # A memory map: the checks read the arrays once, nothing is copied until written.
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except UserError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise UserError(f"{path}: not a NumPy .npy/.npz file of numbers ({_reason(err)})") from None


def _check_header(what: str, f, size: int) -> int:
    """Read and check the header of the .npy stream `f` of `size` bytes: a version this
    reads, a dtype of numbers, and a shape whose bytes the stream holds after the header.
    Returns the array's bytes. The data is not read."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise UserError(
                f"{what}: .npy format version {version[0]}.{version[1]} is not one of 1.0 and 2.0 that np.save writes for numbers"
            )
    except (ValueError, EOFError, SyntaxError) as err:
        raise UserError(f"{what}: not a NumPy .npy array ({_reason(err)})") from None
    if dtype.hasobject:
        raise UserError(f"{what}: holds Python objects (dtype {dtype}), which are never loaded; save an array of numbers")
    if dtype.kind not in "biuf":
        raise UserError(f"{what}: has dtype {dtype}; expected numbers")
    nbytes = math.prod(shape) * dtype.itemsize
    held = size - f.tell()
    if nbytes > held:
        raise UserError(
            f"{what}: its header claims shape {shape} of {dtype}, {nbytes:,} bytes, but the file holds {max(held, 0):,} after the header "
            "(truncated, or a forged header)"
        )
    return nbytes


def _check_room(need: int, what: str) -> None:
    free = available_memory()
    if free is not None and need > free // 2:
        raise UserError(
            f"{what} need {need / 2**30:,.1f} GiB in memory, more than half of the {free / 2**30:,.1f} GiB available; "
            "import fewer examples at a time"
        )


def import_arrays(path: str | Path, main: np.ndarray, side: np.ndarray, target: np.ndarray, *, name: str, **describe) -> ImportedProblem:
    """Check the user's arrays, describe them (`problems.imported.from_arrays`, whose
    keyword arguments `describe` takes) and write a self-describing dataset file.

    Everything is checked before the file is created: the name must not be a registered
    problem's, ignoring letter case and version (`2D-BLOCK` and `2d-block-v9` are
    `2d-block-v1`'s); the memory the checks and the file's rows need must be available;
    a `--spec` must fit the grid. A numeric warning (an overflow in a cast) is part of the
    one-line error, never printed beside it. Returns the problem."""
    check_name(name)
    taken = registered_like(name)
    if taken is not None:
        raise UserError(
            f"name {name!r} is taken by the registered problem {taken}; choose another --name (names are compared ignoring case and version)"
        )
    arrays = [np.asarray(a) for a in (main, side, target)]
    cells = math.prod(arrays[0].shape[1:])
    if all(a.ndim >= 1 for a in arrays) and cells <= limits.MAX_GRID_CELLS:  # (larger grids: from_arrays says so)
        # The checks make a mask and a copy of the grids, and the file's writer packs them.
        n = len(arrays[0])
        side_entries = math.prod(arrays[1].shape[1:])
        _check_room(n * (2 * cells + cells // 8 + 8 * side_entries + 16), f"import: {n:,} examples of {cells:,} cells")
    try:
        # Underflow is no error: a side value of 1e-300 is 0 as a float32, as it should be.
        with warnings.catch_warnings(), np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
            warnings.simplefilter("error", RuntimeWarning)
            problem, batch = from_arrays(*arrays, name=name, **describe)
    except (FloatingPointError, RuntimeWarning) as err:
        raise UserError(f"the arrays do not convert to the dataset's types ({_reason(err)}); check them for values out of range") from None
    if describe.get("spec"):
        from sidechannel.models.spec import resolve_spec

        resolve_spec(problem.spec, problem.main_shape)  # a bad token or a kernel larger than its input: one line
    _write_batch(Path(path), problem, batch, {"problem": json.dumps(problem.describe())})
    return problem
