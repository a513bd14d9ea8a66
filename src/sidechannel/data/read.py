"""Reading dataset files: `open_dataset` (lazy: rows are decoded only when asked for, so a
file larger than memory can be trained on), the problem a file or a config names
(`resolve_problem`, `config_problem`), its size and fingerprint."""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from sidechannel.data.format import cells, failure_reason
from sidechannel.data.validate import check_layout, problem_of
from sidechannel.errors import UserError
from sidechannel.fsio import os_error
from sidechannel.problems import Batch, Problem, get_problem
from sidechannel.problems.base import problem_class
from sidechannel.problems.imported import ImportedProblem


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
            main = np.unpackbits(main, axis=1, count=cells(self.problem))
        return main.reshape(len(main), *self.problem.grid_shape)

    def _rows(self, index) -> Batch:
        try:
            main, side, target = self._main[index], self._side[index], self._target[index]
        except OSError as err:
            raise UserError(f"{self.path}: cannot read rows ({failure_reason(err)}); the file is corrupted") from None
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
                raise UserError(f"{self.path}: cannot read rows ({failure_reason(err)}); the file is corrupted") from None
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
        row_bytes = cells(self.problem) + 4 * self.problem.side_dim + 8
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
        raise UserError(f"{path}: not a readable HDF5 file ({failure_reason(err)}); is it truncated or corrupted?") from None
    try:
        problem = problem_of(path, f, problem_id)
        check_layout(path, f, problem)
        ds = DatasetFile(path, f, problem)
        if validate:
            ds.validate()
    except BaseException:
        f.close()
        raise
    return ds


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
