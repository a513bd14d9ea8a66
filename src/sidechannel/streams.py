"""Every random stream of a run, named once (paper Section V: examples, their order, the
evaluation subsets; beyond it: fresh examples, augmentation, validation).

A stream is a pure function of (seed, stream, index), which is what makes runs exact to
resume and two runs' data provably apart: `seeded` gives distinct triples distinct
generators (see its docstring), and each use below has its own stream id.
"""

from __future__ import annotations

import numpy as np

# Stream ids of a run's random draws; one place so that no two uses share a stream.
STREAM_TRAIN_SET, STREAM_TEST_SET, STREAM_ORDER, STREAM_EVAL, STREAM_TRAIN_EVAL, STREAM_ONLINE, STREAM_AUGMENT = range(1, 8)
STREAM_VAL_SET, STREAM_FIGURES, STREAM_PLANNER_SCENES, STREAM_PLANNER = range(8, 12)

_WORD = 2**32


def seeded(seed: int, stream: int, index: int = 0) -> np.random.Generator:
    """The generator of draw `index` of stream `stream` of the run seeded `seed`.

    SeedSequence(seed, spawn_key=(stream, index)) hashes the words [seed as 4 uint32 words,
    zero-padded; stream; index]: one word each for stream and index, so the encoding is
    injective for every seed < 2**128 (the CLI takes < 2**63): distinct triples feed the
    hash distinct entropy, so they share a generator only through a collision of its
    128-bit pool. (The earlier SeedSequence([seed, *key]) split a seed >= 2**32 into
    words that ran into the key's, and padded short entropy with zeros, so some pairs of
    runs shared streams.) Dataset files use the 1-word key (chunk,), another length."""
    if not (0 <= seed < 2**128 and 0 <= stream < _WORD and 0 <= index < _WORD):
        raise ValueError(f"stream ({seed}, {stream}, {index}) out of range: seed < 2**128, stream and index < 2**32")
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(stream, index)))
