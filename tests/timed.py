"""Helpers for the tests of budgets in CPU seconds (the `long` preset, `scaling`): a tiny
timed preset on the toy problems, and a probe that counts what it measures."""

from __future__ import annotations

from dataclasses import replace

import sidechannel.experiments.compare as compare_module
from sidechannel.experiments.presets import PRESETS, Budget
from sidechannel.problems import get_problem


def table2_variant(pid: str) -> str:
    """Table II's problem as the campaigns run it: its calibrated variant where there is one."""
    try:
        return get_problem(f"{pid}-paperbase").id
    except Exception:
        return get_problem(pid).id


def use_tiny_timed_preset(monkeypatch, beyond: tuple[str, ...] = ()) -> list[str]:
    """Register `tiny-long` (1.5 CPU s a run, tiny sets) and count the probes compare makes:
    returns the list the probed architectures are appended to."""
    budget = Budget(
        steps=1000, batch_size=20, train_size=1000, test_size=150, eval_every=10, eval_subset=60, smooth=3, time_limit=None,
        cpu_seconds=1.5, beyond=beyond,
    )  # fmt: skip
    monkeypatch.setitem(compare_module.PRESETS, "tiny-long", replace(PRESETS["long"], name="tiny-long", default=budget, per_problem={}))
    probed: list[str] = []
    real = compare_module.probe_costs

    def counting(problem_id, arch, *args, **kwargs):
        probed.append(arch)
        return real(problem_id, arch, *args, **kwargs)

    monkeypatch.setattr(compare_module, "probe_costs", counting)
    return probed
