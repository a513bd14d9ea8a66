"""The paper's comparison (Section V, Table II): every architecture trained on one
problem under one budget, then a report with the table and the figures.

A comparison folder holds one run folder per architecture (`{problem}__{arch}__{seed}`),
plus compare.json (the plan), report.md, table.csv, table.json and the figures. Here the
runs are planned; `sidechannel.experiments.launch` trains each in a fresh process, so its
peak memory is its own. Interrupting is safe (Ctrl-C, SIGINT or SIGTERM): a finished run
is kept, an unfinished one resumes from its checkpoint when `compare` is run again.

A folder holds one comparison: the same command run again continues it, one of another
preset or config is refused before any work, and one of other architectures or seeds is
refused too unless `add` merges its runs into the folder's comparison (its compare.json
and report then cover all of them).
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Mapping
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch

from sidechannel.config import TrainConfig
from sidechannel.data import dataset_rows, resolve_problem
from sidechannel.errors import UserError
from sidechannel.experiments.launch import INTERRUPTED, PlannedRun, check_run_options, execute, parse_seeds, short, threads_per_run
from sidechannel.experiments.presets import PRESETS, Preset
from sidechannel.experiments.probe import clock_fields, probe_costs
from sidechannel.experiments.report import write_report
from sidechannel.fsio import locks_folder, write_text
from sidechannel.machine import machine_description
from sidechannel.models import PAPER_FAMILIES, arch_family, list_models, parse_arch, resolve_spec
from sidechannel.options import check_error_levels
from sidechannel.outputs import check_folder_kind, folder_of
from sidechannel.problems import Problem, problem_spec
from sidechannel.processes import stops_on_signals
from sidechannel.runs import (
    COMPARISON_META,
    check_comparison_files,
    has_comparison,
    has_config,
    read_comparison,
    read_config,
    read_failure,
    read_summary,
    run_name,
)


def default_archs(problem: Problem, preset: Preset, *, everything: bool = False) -> list[str]:
    """The paper's set for `problem` (activation at the preset's widths, stacking where the
    paper stacked) with the preset's own architectures for it (`Budget.beyond`) right after
    the activation map: the runs a campaign reaches first are the ones that decide the best
    cell; with `everything`, followed by every other registered architecture."""
    beyond = list(preset.budget(problem.id).beyond)
    archs = []
    for name in PAPER_FAMILIES:
        if name == "activation":
            archs += [f"activation:hidden={w}" for w in preset.activation_widths] + beyond
        elif name == "stack" and getattr(problem, "paper_stack_at", 0):
            archs.append(f"stack:at={problem.paper_stack_at}")  # the paper's "*" rows
        else:
            archs.append(name)
    if everything:
        taken = {arch_family(a) for a in beyond}
        archs += [name for name in list_models() if name not in PAPER_FAMILIES and name not in taken]
    return archs


# ----------------------------------------------------------------------------- planning

# The fields a comparison sets; a run folder already there must agree on them.
_PLANNED_FIELDS = (
    "problem",
    "arch",
    "spec",
    "data",
    "seed",
    "lr",
    "steps",
    "batch_size",
    "train_size",
    "val_size",
    "test_size",
    "eval_every",
    "eval_subset",
    "smooth",
    "time_limit",
    "clock",
)


def budget_label(preset: str, overrides: Mapping[str, Any] | None = None) -> str:
    """The preset and the fields that override it, for a folder name: `quick`, `quick-steps50`,
    `quick-batch_size20-online`; so that changing an override does not reuse the earlier folder."""
    parts = [preset]
    for key, value in sorted((overrides or {}).items()):
        if isinstance(value, bool):
            text = key if value else f"no_{key}"
        elif isinstance(value, dict):
            text = key + ",".join(f"{k}={v}" for k, v in sorted(value.items()))
        elif isinstance(value, (list, tuple)):
            text = key + ",".join(map(str, value))
        else:
            text = f"{key}{value}"
        parts.append(re.sub(r"[^A-Za-z0-9=.,_-]+", "_", text))
    return "-".join(parts)


def comparison_name(problem_id: str, preset: str, seeds: list[int], overrides: Mapping[str, Any] | None = None) -> str:
    """`compare__2d-block-v1__quick__0`, or `compare__2d-block-v1__quick-steps50__0` with overrides."""
    return f"compare__{problem_id}__{budget_label(preset, overrides)}__{'-'.join(map(str, seeds))}"


def plan(
    problem_id: str,
    out: str | Path,
    *,
    preset: str = "quick",
    archs: list[str] | None = None,
    seeds: list[int] = (0,),
    data: str | None = None,
    overrides: dict | None = None,
    device: str = "auto",
    costs: Mapping[str, dict] | None = None,
    existing: str = "refuse",
) -> tuple[dict, list[PlannedRun]]:
    """The comparison's meta data (compare.json) and its runs; checks everything and
    creates nothing.

    costs: where the preset's budget is in CPU seconds, each architecture's probed step and
    evaluation (`probe_costs`), which set its step cap, warm-up and evaluation interval
    (`clock_fields`); without them the runs keep the budget's nominal steps and are not
    yet checked against the folders there (`plan_on_clock` plans, probes, plans again).
    existing: what a comparison already in `out` (its compare.json) may be (`_continued`):
    "refuse" anything but this one (the same config and runs: it resumes), "add" the runs
    to one of the same config, or "replan" (a folder whose plan its caller owns, as
    `equal_time`'s: only each run folder is checked)."""
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    p = PRESETS[preset]
    overrides = dict(overrides or {})
    # A data file decides the problem (its own, if self-describing); its last rows are the
    # test set unless a test file is given, and the rows before them the validation set:
    # each the preset's number, at most a fifth of the file.
    problem = resolve_problem(problem_id, None, data, overrides.get("test_data"))
    if data is not None:
        fifth = max(1, min(p.budget(problem.id).test_size, dataset_rows(data) // 5))
        if overrides.get("test_data") is None and "test_size" not in overrides:
            overrides["test_size"] = fifth
        overrides.setdefault("val_size", fifth)
    seeds = parse_seeds(list(seeds))
    if not seeds:
        raise UserError("--seeds: give at least one seed")
    if not archs or archs == ["paper"]:
        archs = default_archs(problem, p)
    elif archs == ["all"]:
        archs = default_archs(problem, p, everything=True)
    for arch in archs:
        parse_arch(arch)  # every name and option is checked before the first run starts
    if len(set(archs)) != len(archs):
        raise UserError(f"an architecture is named twice in {', '.join(archs)}")
    budget = p.budget(problem.id, overrides)  # the budget rule: the user's steps lift the preset's time
    base = TrainConfig(**{"problem": problem.id, "data": data, "seed": seeds[0], "device": device, **p.run_fields(problem, overrides)})
    base = replace(base, spec=problem_spec(problem, base.spec))  # as train() writes it, so folders compare equal
    resolve_spec(base.spec, problem.main_shape)  # a network that does not fit the grid fails here, not in every run
    base.validate()  # every value against sidechannel.options' rows, and the fields together
    check_error_levels(base.error_levels, problem.task.classification)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder; a comparison folder is a folder")
    check_folder_kind(out, "comparison")  # a tune, recipe, scaling or run folder is another command's
    if existing not in EXISTING:
        raise ValueError(f"existing must be one of {', '.join(EXISTING)}, not {existing!r}")
    pairs = [(arch, seed) for arch in archs for seed in seeds]
    if existing != "replan" and has_comparison(out):
        pairs = _continued(out, read_comparison(out), p.name, base, pairs, add=existing == "add")
        archs, seeds = list(dict.fromkeys(a for a, _ in pairs)), list(dict.fromkeys(s for _, s in pairs))
        base = replace(base, seed=seeds[0])
    module = type(problem).__module__
    timed = {}  # per architecture: the fields its probed step sets under a CPU-second budget
    if budget.cpu_seconds is not None and costs:
        # An explicit step or time override is the user's budget: the probe sets only the rest.
        keep = {k: overrides[k] for k in ("steps", "warmup", "eval_every", "checkpoint_every") if k in overrides}
        timed = {a: {**clock_fields(base.time_limit, costs[a]), **keep} for a in archs if a in costs}
    runs = [
        PlannedRun(replace(base, arch=arch, seed=seed, **timed.get(arch, {})), out / run_name(problem.id, arch, seed), module)
        for arch, seed in pairs
    ]
    if budget.cpu_seconds is None or costs is not None:  # else the runs are not final: their steps await the probe
        for run in runs:
            _check_existing(run)
    meta = {
        "problem": problem.id,
        "problem_name": problem.name,
        "preset": {"name": p.name, "description": p.description, "budget": asdict(budget)},
        "archs": archs,
        "seeds": seeds,
        "runs": [{"run": r.name, "arch": r.config.arch, "seed": r.config.seed} for r in runs],
        "config": asdict(base),
        **({"costs": {a: dict(costs[a]) for a in archs if a in costs}} if timed else {}),
        "machine": machine_description(),
        "torch": torch.__version__,
    }
    return meta, runs


PROBE_SHARE = 0.05  # of a CPU-second budget, the most one architecture's probe spends measuring beyond its floor
PROBE_ROUNDS_PLAN = 3  # rounds of the probe that plans a CPU-second budget (it shapes only cap, warm-up, evaluations)


def plan_on_clock(problem_id: str, out: str | Path, *, threads: int | None, **kwargs) -> tuple[dict, list[PlannedRun]]:
    """`plan`, and where the preset's budget is in CPU seconds, each architecture's step
    probed (or read from the folder's compare.json, so that a re-run plans the same runs)
    and the runs planned again with those costs. threads: the torch threads each run will
    get (`threads_per_run`), which the probe measures on. Each probe is a plain line on
    stderr, live board or not: it comes before the runs and their board start."""
    meta, runs = plan(problem_id, out, **kwargs)
    seconds = meta["config"]["time_limit"]
    if meta["preset"]["budget"].get("cpu_seconds") is None:
        return meta, runs
    saved = read_comparison(out).get("costs", {}) if has_comparison(out) else {}
    costs = {}
    for run in runs:
        arch = run.config.arch
        if arch in costs:
            continue
        if arch in saved:
            costs[arch] = saved[arch]
            continue
        print(f"{meta['problem']}: probing a step of {arch} ({seconds:g} CPU s a run)", file=sys.stderr, flush=True)
        fields = {k: v for k, v in asdict(run.config).items() if k not in ("problem", "arch", "device", "seed")}
        costs[arch] = probe_costs(meta["problem"], arch, fields, threads or 1, "cpu", rounds=PROBE_ROUNDS_PLAN, limit=PROBE_SHARE * seconds)
    return plan(problem_id, out, **kwargs, costs=costs)


EXISTING = ("refuse", "add", "replan")  # `plan`'s answers to a comparison already in its folder


def _continued(out: Path, saved: dict, preset: str, base: TrainConfig, pairs: list[tuple[str, int]], *, add: bool) -> list[tuple[str, int]]:
    """The (architecture, seed) runs a plan of `pairs` gives the comparison already in
    `out` (its compare.json, `saved`). A folder belongs to one comparison: one of another
    preset or config (any TrainConfig field but the architecture and the seed) is refused;
    one of the same config continues when it plans the same runs (it resumes), or with
    `add` takes the new runs after its own, so that its report covers all of them; other
    runs are refused, naming the flag that adds them."""
    was = saved.get("preset", {}).get("name")
    if was != preset:
        raise UserError(f"{out} holds a comparison under the preset {was}, not {preset}; give another --out")
    diff = _config_diff(saved.get("config", {}), asdict(base))
    if diff:
        raise UserError(
            f"{out} holds a comparison of another config (differs in {diff}); give another --out, or remove that folder to start again"
        )
    if "runs" in saved:
        had = [(r["arch"], r["seed"]) for r in saved["runs"]]
    else:  # a compare.json before the runs (and seeds) were listed: every architecture at its seeds
        had = [(a, s) for a in saved["archs"] for s in saved.get("seeds", [saved["config"]["seed"]])]
    if set(had) == set(pairs):
        return had  # in the folder's order, whatever the order asked
    if add:
        return had + [p for p in pairs if p not in had]
    raise UserError(
        f"{out} holds a comparison of {runs_text(had)}, not {runs_text(pairs)}; give another --out, "
        "or --add to add these runs to it (its report then covers all of them)"
    )


def _config_diff(saved: dict, wanted: dict) -> str:
    """The TrainConfig fields but arch and seed where `saved` (a compare.json's config; a
    field it lacks, from an older version, has its default) and `wanted` differ, in words."""
    wanted, default = json.loads(json.dumps(wanted)), json.loads(json.dumps(asdict(TrainConfig())))
    return ", ".join(
        f"{key} ({short(json.dumps(saved.get(key, default[key])), 40)} there, {short(json.dumps(value), 40)} here)"
        for key, value in wanted.items()
        if key not in ("arch", "seed") and saved.get(key, default[key]) != value
    )


def runs_text(pairs: list[tuple[str, int]]) -> str:
    """`mixin, stack (seeds 0, 1)`, or each run where they are not every architecture at every seed."""
    archs, seeds = list(dict.fromkeys(a for a, _ in pairs)), list(dict.fromkeys(s for _, s in pairs))
    if len(pairs) == len(archs) * len(seeds):
        text = f"{', '.join(archs)} (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})"
    else:
        text = ", ".join(f"{a} seed {s}" for a, s in pairs)
    return short(text, 160)


def planned_differences(saved: Mapping[str, Any], config: TrainConfig) -> list[str]:
    """The fields a comparison plans (_PLANNED_FIELDS) in which a run's saved config.json
    differs from `config`; a field the saved one lacks (written by an older version) agrees."""
    wanted = asdict(config)
    return [k for k in _PLANNED_FIELDS if k in saved and saved[k] != wanted[k]]


def _check_existing(run: PlannedRun) -> None:
    """A run folder already there is resumed or reused only if it is of the same budget."""
    if not has_config(run.path):
        return
    diff = planned_differences(read_config(run.path), run.config)
    if diff:
        raise UserError(
            f"{run.path} holds a run of another config (differs in {', '.join(diff)}); "
            "use another --out, or remove that folder to train it again"
        )


# ----------------------------------------------------------------------------- commands


def _results(runs: list[PlannedRun], outcomes: dict[Path, dict]) -> list[dict]:
    out = []
    for run in runs:
        o = outcomes.get(run.path, {})
        if o.get("summary") is not None:
            out.append(o["summary"])
        else:
            out.append({"arch": run.config.arch, "seed": run.config.seed, "status": "failed", "error": o.get("error", "not run")})
    return out


@stops_on_signals(INTERRUPTED)
@locks_folder("out", "comparison folder", check=folder_of("comparison"))
def compare(
    problem_id: str,
    out: str | Path,
    *,
    preset: str = "quick",
    archs: list[str] | None = None,
    seed: int = 0,
    seeds: list[int] | None = None,
    data: str | None = None,
    overrides: dict | None = None,
    device: str = "auto",
    progress: bool = True,
    threads: int | None = None,
    jobs: int = 1,
    executor: str = "local",
    isolate: bool = True,
    add: bool = False,
) -> list[dict]:
    """Train each architecture on `problem_id` under `preset` for each seed, write the
    report in `out`; returns each run's summary (or {"status": "failed", "error": ...}).

    overrides: TrainConfig fields that replace the preset's (e.g. {"steps": 300}).
    isolate: train each run in a fresh process (measures its own peak memory).
    add: add these runs to the comparison of the same config already in `out` (without
    it, a comparison there of other runs is refused; of the same runs, resumed)."""
    check_run_options(preset=preset, jobs=jobs, threads=threads, executor=executor, device=device)
    meta, runs = plan_on_clock(
        problem_id,
        out,
        threads=threads_per_run(threads, jobs),
        preset=preset,
        archs=archs,
        seeds=[seed] if seeds is None else seeds,
        data=data,
        overrides=overrides,
        device=device,
        existing="add" if add else "refuse",
    )
    check_comparison_files(out)  # before the runs: a link in place of report.md is refused, not found after hours
    write_meta(Path(out), meta)
    outcomes = execute(runs, jobs=jobs, threads=threads, executor=executor, progress=progress, isolate=isolate)
    write_report(Path(out))
    return _results(runs, outcomes)


def failed_runs(folders: list[Path]) -> tuple[list[str], int]:
    """The runs of these comparison folders (their compare.json) that have no summary.json,
    each as `name: error` (the error from its failed.json); and how many runs they hold.
    A folder without compare.json holds none."""
    failed, total = [], 0
    for folder in map(Path, folders):
        for entry in read_comparison(folder)["runs"] if has_comparison(folder) else []:
            total += 1
            if read_summary(folder / entry["run"]) is None:
                failure = read_failure(folder / entry["run"])
                failed.append(f"{entry['run']}: {failure['error'] if failure else 'not run'}")
    return failed, total


def write_meta(folder: Path, meta: dict) -> None:
    """The comparison's plan (`plan`'s meta) as its folder's compare.json."""
    folder.mkdir(parents=True, exist_ok=True)
    write_text(folder / COMPARISON_META, json.dumps(meta, indent=2) + "\n")
