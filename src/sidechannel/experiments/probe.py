"""What a training step costs, measured: a short probe run of the real kind (its data
path, precision and network), so that a budget in seconds becomes a step count.

Used by `recipes` (the fast arm's cosine needs a step count), by `reproduce --preset
fast` (the Table I network's steps at the efficient network's CPU time) and by the presets
whose budget is in CPU seconds (`long`: `clock_fields` of each architecture's probe)."""

from __future__ import annotations

import math
import statistics
import tempfile
import time
from pathlib import Path

from sidechannel.config import TrainConfig
from sidechannel.experiments.presets import EVALUATIONS
from sidechannel.machine import torch_threads
from sidechannel.train import Run, RunState

PROBE_STEPS = 8  # steps in one round of a probe
PROBE_ROUNDS = 5  # rounds a probe measures, at most; the step cost is their median
# A run whose cosine follows the clock (`cosine-time`) is capped at this many times the steps
# its probed budget holds: the clock, not the cap, ends it, whichever way the probe erred
# (a probe taken while the machine is busy can measure more than twice the real step).
STEP_CAP = 4


def step_budget(seconds: float, costs: dict) -> int:
    """Steps that fill `seconds` with training and about EVALUATIONS evaluations."""
    return max(10, int((seconds - EVALUATIONS * costs["evaluation"]) / costs["step"]))


def clock_fields(seconds: float, costs: dict) -> dict:
    """The TrainConfig fields of a run whose budget is `seconds` on its clock, for a step of
    these probed `costs`: the steps they hold set the cap (STEP_CAP times), the warm-up (2%),
    the evaluation interval (about EVALUATIONS a run) and the checkpoints (about ten)."""
    n = step_budget(seconds, costs)
    return {"steps": STEP_CAP * n, "warmup": max(1, n // 50), "eval_every": max(1, n // EVALUATIONS), "checkpoint_every": max(1, n // 10)}


def probe_costs(
    problem_id: str,
    arch: str,
    fields: dict,
    threads: int | None,
    clock: str,
    steps: int = PROBE_STEPS,
    limit: float = math.inf,
    rounds: int = PROBE_ROUNDS,
) -> dict:
    """Seconds (on `clock`) of one training step and of one evaluation, for a run of these
    fields, on the recipe's own data path (an online run draws and augments its batches, in
    its prefetch thread, as the real run does): after 2 steps of warm-up, `rounds` rounds of
    `steps` steps, and the step's cost is the median of the rounds' means, so that a burst of
    other load during one round does not become the plan (a partial last round counts only
    when it is the only one).

    limit: seconds on `clock`; once the probe has used them it takes no further step (the
    second warm-up step included), so it spends at most `limit` plus its floor: one warm-up
    step, one measured step and one evaluation.

    threads: torch threads of the probe (None: as they are); the caller's count is restored after it."""
    now = time.process_time if clock == "cpu" else time.perf_counter
    with torch_threads(threads), tempfile.TemporaryDirectory() as tmp:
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
            means = []  # seconds per step of each round
            while len(means) < rounds and (not means or now() - start < limit):
                t0, measured = now(), 0
                while measured < steps and (measured == 0 or now() - start < limit):
                    run.train_step(s)
                    s += 1
                    measured += 1
                if measured < steps and means:
                    break  # a partial round after full ones: the limit cut it
                means.append((now() - t0) / measured)
            step = statistics.median(means)
            t0 = now()
            run.evaluate(RunState(step=s), 0.0)
            evaluation = now() - t0
        finally:
            run.train_source.close()
    return {"step": step, "evaluation": evaluation}
