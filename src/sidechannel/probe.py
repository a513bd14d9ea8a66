"""What a training step costs, measured: a short probe run of the real kind (its data
path, precision and network), so that a budget in seconds becomes a step count.

Used by `recipes` (the fast arm's cosine needs a step count) and by `reproduce --preset
fast` (the Table I network's steps at the efficient network's CPU time)."""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import torch

from sidechannel.config import TrainConfig
from sidechannel.train import Run, RunState

PROBE_STEPS = 8  # steps a probe measures, at most
EVALUATIONS = 60  # validation evaluations per run, about, where a budget in seconds becomes steps
# A run whose cosine follows the clock (`cosine-time`) is capped at this many times the steps
# its probed budget holds: the clock, not the cap, ends it, whichever way the probe erred.
STEP_CAP = 2


def probe_costs(
    problem_id: str, arch: str, fields: dict, threads: int | None, clock: str, steps: int = PROBE_STEPS, limit: float = math.inf
) -> dict:
    """Seconds (on `clock`) of one training step and of one evaluation, for a run of these
    fields: `steps` steps after 2 of warm-up, on the recipe's own data path (an online run
    draws and augments its batches, in its prefetch thread, as the real run does).

    limit: seconds on `clock`; once the probe has used them it takes no further step (the
    second warm-up step included), so it spends at most `limit` plus its floor: one warm-up
    step, one measured step and one evaluation."""
    if threads:
        torch.set_num_threads(threads)
    now = time.process_time if clock == "cpu" else time.perf_counter
    with tempfile.TemporaryDirectory() as tmp:
        small = {"train_size": 4 * fields["batch_size"], "val_size": fields["eval_subset"], "test_size": 10}
        cfg = TrainConfig(problem=problem_id, arch=arch, **{**fields, **small, "device": "cpu"})
        run = Run(cfg, Path(tmp) / "probe", resume=False)
        try:
            start = now()
            run.train_step(0)  # warm-up: the first step's one-time costs are no step's
            s = 1
            if now() - start < limit:
                run.train_step(s)
                s += 1
            t0, measured = now(), 0
            while measured < steps and (measured == 0 or now() - start < limit):
                run.train_step(s + measured)
                measured += 1
            step = (now() - t0) / measured
            t0 = now()
            run.evaluate(RunState(step=s + measured), 0.0)
            evaluation = now() - t0
        finally:
            run.train_source.close()
    return {"step": step, "evaluation": evaluation}
