"""A tiny problem for trainer tests: is the grid fuller than the side-channel threshold?

It is learnable in a few hundred steps, so training tests stay fast; it is registered
only where the tests import this module.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np

from sidechannel.config import TrainConfig
from sidechannel.problems import Batch, Problem, list_problems, register_problem


@dataclass(frozen=True)
class ToyLookup(Problem):
    """Toy lookup: is the grid fuller than the side-channel threshold?

    | Item         | Value                                                            |
    |--------------|------------------------------------------------------------------|
    | Main channel | (6, 6) uint8; each example draws a density p ~ U(0.2, 0.8), each |
    |              | cell occupied with probability p                                 |
    | Side channel | (t, u) float32: t ~ U(0.2, 0.8) the threshold, u ~ U(0, 6) unused |
    | Target       | int64: 1 iff the occupied fraction exceeds t; neither channel    |
    |              | predicts it alone                                                |

    Version history: v1, first version.
    """

    id = "toy-lookup-v1"
    name = "Toy lookup"
    grid_shape = (6, 6)
    side_dim = 2
    task = "classification"
    num_classes = 2
    target_range = (0.0, 1.0)
    spec = "C3/4-F16"
    paper_errors = {}

    def side_range(self):
        return np.array([0.2, 0.0]), np.array([0.8, 6.0])

    def generate(self, n, rng):
        p = rng.uniform(0.2, 0.8, (n, 1, 1))
        main = (rng.random((n, 6, 6)) < p).astype(np.uint8)
        side = np.stack([rng.uniform(0.2, 0.8, n), rng.uniform(0, 6, n)], 1).astype(np.float32)
        return Batch(main, side, (main.mean((1, 2)) > side[:, 0]).astype(np.int64))


@dataclass(frozen=True)
class ToyDistance(ToyLookup):
    """Toy distance, the regression twin of Toy lookup.

    | Item         | Value                                                            |
    |--------------|------------------------------------------------------------------|
    | Main channel | as Toy lookup                                                    |
    | Side channel | as Toy lookup                                                    |
    | Target       | float32: 6 x the occupied fraction + u, in [0, 12]               |

    Version history: v1, first version.
    """

    id = "toy-distance-v1"
    task = "regression"
    num_classes = 0
    target_range = (0.0, 12.0)

    def generate(self, n, rng):
        b = super().generate(n, rng)
        return Batch(b.main, b.side, (6 * b.main.mean((1, 2)) + b.side[:, 1]).astype(np.float32))


if ToyLookup.id not in list_problems():
    register_problem(ToyLookup)
    register_problem(ToyDistance)


_TINY = TrainConfig(
    problem="toy-lookup-v1",
    arch="mixin",
    train_size=200,
    val_size=50,
    test_size=50,
    batch_size=16,
    steps=4,
    eval_every=4,
    eval_subset=50,
    smooth=1,
    device="cpu",
)


def tiny_config(**changes) -> TrainConfig:
    """A run of seconds on the CPU: Toy lookup, mixin, 200 training examples, 50 for
    validation and for test, 4 steps of 16 examples, evaluated at the end; `changes` set
    any other field (a test that trains longer names every size it uses)."""
    return replace(_TINY, **changes)


def ddp_worker(rank: int, world: int, port: int, cfg_dict: dict, out: str) -> None:
    """Entry point of one rank in the DDP test (spawned, so it must be importable)."""
    import torch

    torch.set_num_threads(1)  # as the tests' own process: two ranks of two threads would share two cores
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    from sidechannel.config import config_from_dict
    from sidechannel.train import train

    train(config_from_dict(cfg_dict), out, progress=False)
