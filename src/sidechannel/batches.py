"""The training sources (paper Section III-F: mini-batches of the training set): a fixed
set of examples readable by index (in memory or rows of a dataset file) for evaluation,
and a source of training mini-batches that answers `batch(step)`, epoch-wise
permutations of a fixed set or fresh examples every step. Every batch is a pure
function of (seed, step), which is what makes a resumed run exact."""

from __future__ import annotations

import concurrent.futures as cf
import functools
import math

import numpy as np

from sidechannel.data import DatasetFile, concat_batches, take_rows
from sidechannel.problems import Batch, Problem
from sidechannel.streams import STREAM_ONLINE, STREAM_ORDER, STREAM_TRAIN_EVAL, seeded


class Examples:
    """A fixed set of examples readable by index: an in-memory Batch, or rows of a dataset file."""

    def __init__(self, source: Batch | DatasetFile, rows: np.ndarray | None = None):
        self.source = source
        self.rows = np.arange(len(source)) if rows is None else rows

    def __len__(self) -> int:
        return len(self.rows)

    def get(self, idx: np.ndarray) -> Batch:
        rows = self.rows[idx]
        if isinstance(self.source, Batch):
            return take_rows(self.source, rows)
        return self.source.read_indices(rows)


def batch_indices(seed: int, step: int, n: int, batch_size: int) -> np.ndarray:
    """Indices of step `step`'s mini-batch: epoch-wise permutations, a pure function of
    (seed, step), so a resumed run sees the same batches."""
    per_epoch = max(1, n // batch_size)
    epoch, pos = divmod(step, per_epoch)
    return epoch_order(seed, epoch, n)[pos * batch_size : (pos + 1) * batch_size]


@functools.lru_cache(maxsize=2)
def epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    """The permutation of epoch `epoch` (read-only), drawn once per epoch and kept: drawing
    it every step cost 13 ms of CPU per step at the paper's 1,000,000 examples, about a
    third of a 2D Indep step (benchmarks/batch_order.py)."""
    perm = seeded(seed, STREAM_ORDER, epoch).permutation(n)
    perm.flags.writeable = False
    return perm


class EpochBatches:
    """Mini-batches drawn from a fixed training set in epoch-wise permutations (the paper's way).

    Every batch holds exactly `batch_size` examples (an epoch's last `n % batch_size` wait
    for a later permutation), so a run's count of examples seen is steps x batch_size; a
    batch larger than the set could not be drawn (the trainer refuses it as a UserError)."""

    def __init__(self, examples: Examples, seed: int, batch_size: int):
        if not 1 <= batch_size <= len(examples):
            raise ValueError(f"a mini-batch of {batch_size} cannot be drawn from {len(examples)} examples")
        self.examples, self.seed, self.batch_size = examples, seed, batch_size
        self.epoch_size: int | None = len(examples)

    def batch(self, step: int) -> Batch:
        return self.examples.get(batch_indices(self.seed, step, len(self.examples), self.batch_size))

    def sample(self, n: int, step: int) -> Batch:
        """Up to n training examples for the train-error measurement."""
        return self.examples.get(seeded(self.seed, STREAM_TRAIN_EVAL).choice(len(self.examples), min(n, len(self.examples)), replace=False))

    def close(self) -> None:
        pass


class OnlineBatches:
    """Fresh examples every step, drawn from the problem's generator with the stream
    (seed, step), so no example is seen twice and a resumed run sees the same batches.

    A background thread prepares the next `prefetch` batches while the model trains (the
    numba generators release the GIL, torch does too), so generation is hidden behind the
    step wherever it is faster than the step and overlaps with it where it is not."""

    def __init__(self, problem: Problem, seed: int, batch_size: int, prefetch: int = 2):
        self.problem, self.seed, self.batch_size, self.prefetch = problem, seed, batch_size, prefetch
        self.epoch_size: int | None = None
        self._pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="online-batches") if prefetch else None
        self._pending: dict[int, cf.Future] = {}

    def _make(self, step: int) -> Batch:
        return self.problem.generate(self.batch_size, seeded(self.seed, STREAM_ONLINE, step))

    def batch(self, step: int) -> Batch:
        if self._pool is None:
            return self._make(step)
        for s in list(self._pending):  # a jump (resume, another step) drops stale work
            if s < step or s >= step + self.prefetch + 1:
                self._pending.pop(s).cancel()
        for s in range(step, step + self.prefetch + 1):
            if s not in self._pending:
                self._pending[s] = self._pool.submit(self._make, s)
        return self._pending.pop(step).result()

    def sample(self, n: int, step: int) -> Batch:
        """The examples of the last steps before `step`, the ones trained on most recently
        (each once): an online run has no other training set to measure a gap on."""
        first = max(0, step - math.ceil(n / self.batch_size))
        recent = concat_batches([self._make(s) for s in range(first, step)], self.problem)
        return take_rows(recent, slice(max(0, len(recent.target) - n), None))

    def close(self) -> None:
        if self._pool is not None:
            for fut in self._pending.values():
                fut.cancel()
            self._pool.shutdown(wait=True)
            self._pending.clear()


# --- which problem a run trains on ------------------------------------------------------
