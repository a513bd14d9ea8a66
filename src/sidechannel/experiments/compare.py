"""The paper's comparison (Section V, Table II): every architecture trained on one
problem under one budget, then a report with the table and the figures.

A comparison folder holds one run folder per architecture (`{problem}__{arch}__{seed}`),
plus report.md, table.csv, table.json and the figures. Each run trains in a fresh
process, so its peak memory is its own. Interrupting is safe: a finished run is kept,
an unfinished one resumes from its checkpoint when `compare` is run again.
"""

from __future__ import annotations

import concurrent.futures as cf
import importlib
import json
import math
import multiprocessing
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from sidechannel.config import SEED_MAX, TrainConfig, config_from_dict
from sidechannel.data import dataset_rows, resolve_problem
from sidechannel.errors import UserError
from sidechannel.experiments.presets import PRESETS, Preset, recipe_overrides
from sidechannel.experiments.probe import clock_fields, probe_costs
from sidechannel.experiments.report import write_report, write_table2
from sidechannel.fsio import check_file_target, locks_folder, write_text
from sidechannel.machine import cpu_cores, machine_description
from sidechannel.models import PAPER_FAMILIES, arch_family, list_models, parse_arch, resolve_spec
from sidechannel.precision import pick_device
from sidechannel.problems import Problem, get_problem, problem_spec
from sidechannel.processes import die_with_parent
from sidechannel.runs import (
    COMPARISON_META,
    check_comparison_files,
    clear_failure,
    has_checkpoint,
    has_config,
    last_row,
    last_step,
    read_config,
    read_failure,
    read_summary,
    run_name,
    started_since,
    write_failure,
)
from sidechannel.train import train


def default_archs(problem: Problem, preset: Preset, *, everything: bool = False) -> list[str]:
    """The paper's set for `problem` (activation at the preset's widths, stacking where the
    paper stacked), then the preset's own architectures for it (`Budget.beyond`); with
    `everything`, followed by every other registered architecture."""
    archs = []
    for name in PAPER_FAMILIES:
        if name == "activation":
            archs += [f"activation:hidden={w}" for w in preset.activation_widths]
        elif name == "stack" and getattr(problem, "paper_stack_at", 0):
            archs.append(f"stack:at={problem.paper_stack_at}")  # the paper's "*" rows
        else:
            archs.append(name)
    beyond = list(preset.budget(problem.id).beyond)
    archs += beyond
    if everything:
        taken = {arch_family(a) for a in beyond}
        archs += [name for name in list_models() if name not in PAPER_FAMILIES and name not in taken]
    return archs


# ----------------------------------------------------------------------------- checks

EXECUTORS = ("local", "ray")
SEEDS_MAX = 1000  # seeds in one comparison; each is a run of every architecture
JOBS_MAX = 256  # runs at once
THREADS_MAX = 256  # torch threads per run (a Ray task's node may have more cores than this machine)
RAY_CONNECT_TIMEOUT = 10.0  # seconds for RAY_ADDRESS to answer; Ray itself retries for minutes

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
_POSITIVE_INTS = ("steps", "batch_size", "train_size", "val_size", "test_size", "eval_every", "eval_subset", "smooth", "checkpoint_every")


def parse_seeds(text: str | list[int] | tuple[int, ...]) -> list[int]:
    """`"0,1,2"` -> [0, 1, 2]: at most SEEDS_MAX distinct integers from 0 to SEED_MAX (2**63 - 1)."""
    items = [str(t).strip() for t in text] if isinstance(text, (list, tuple)) else str(text).split(",")
    given = _short(text if isinstance(text, str) else ",".join(items))
    if len(items) > SEEDS_MAX:
        raise UserError(f"--seeds {given}: {len(items):,} seeds; a comparison takes at most {SEEDS_MAX:,}")
    seeds = []
    for item in items:
        item = item.strip()
        if not re.fullmatch(r"\d+", item):
            raise UserError(f"--seeds {given}: {_short(item)!r} is not a seed; give integers >= 0 separated by commas, e.g. 0,1,2")
        # The length first: int() refuses strings of more than 4,300 digits.
        if len(item) > len(str(SEED_MAX)) or int(item) > SEED_MAX:
            raise UserError(f"--seeds {given}: {_short(item)} is too large; a seed is at most 2**63 - 1 = {SEED_MAX}")
        seeds.append(int(item))
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {given}: a seed is repeated; give each seed once")
    return seeds


def parse_jobs(text: str) -> int:
    """`--jobs` as given: a whole number from 1 to JOBS_MAX."""
    if not re.fullmatch(r"\s*\d{1,9}\s*", text) or not 1 <= int(text) <= JOBS_MAX:
        raise UserError(f"--jobs {_short(text)}: runs at once must be an integer >= 1 and <= {JOBS_MAX}")
    return int(text)


def _short(text: str, width: int = 40) -> str:
    """`text` for a message, cut to `width` characters."""
    text = str(text)
    return text if len(text) <= width else text[: width - 3] + "..."


def parse_problems(text: str) -> list[str]:
    """`"2d-block,col2d-v"` -> registered ids; unknown, empty or repeated names are refused."""
    names = [t.strip() for t in text.split(",")]
    if not all(names):
        raise UserError(f"--problems {text!r}: an empty name; give problem ids separated by commas, e.g. 2d-block,col2d-v")
    ids = [get_problem(n).id for n in names]
    if len(set(ids)) != len(ids):
        raise UserError(f"--problems {text!r}: a problem is named twice")
    return ids


def check_run_options(*, preset: str, jobs: int, threads: int | None, executor: str, device: str) -> None:
    """Every option of compare/reproduce that is not a training field, before any work."""
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    if not isinstance(jobs, int) or isinstance(jobs, bool) or not 1 <= jobs <= JOBS_MAX:
        raise UserError(f"--jobs {jobs}: runs at once must be an integer >= 1 and <= {JOBS_MAX}")
    if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or not 1 <= threads <= THREADS_MAX):
        raise UserError(f"--threads {threads}: threads per run must be an integer >= 1 and <= {THREADS_MAX}")
    if executor not in EXECUTORS:
        raise UserError(f"--executor {executor!r}: known executors are {', '.join(EXECUTORS)}")
    if executor == "ray" and not _ray_module().is_initialized():
        check_ray_address()
    dev = pick_device(device)
    if dev.type == "cuda" and executor == "local" and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine")


def _check_budget(cfg: TrainConfig) -> None:
    for key in _POSITIVE_INTS:
        value = getattr(cfg, key)
        if not isinstance(value, int) or value < 1:
            raise UserError(f"{key}={value!r}: must be an integer >= 1")
    if cfg.time_limit is not None and not (math.isfinite(cfg.time_limit) and cfg.time_limit > 0):
        raise UserError(f"time_limit={cfg.time_limit!r}: must be a number of seconds > 0")
    if not (math.isfinite(cfg.lr) and cfg.lr > 0):
        raise UserError(f"lr={cfg.lr!r}: must be a number > 0")


def _ray_module():
    try:
        import ray
    except ImportError:
        raise UserError("--executor ray needs Ray, the optional extra: pip install 'sidechannel[ray]'") from None
    return ray


def check_ray_address(timeout: float = RAY_CONNECT_TIMEOUT) -> None:
    """A RAY_ADDRESS of the form host:port (or ray://host:port) must accept a connection
    within `timeout` seconds, before any folder exists: `ray.init` retries an unreachable
    one for minutes. Unset, `auto` and `local` are Ray's to resolve (a local instance, or
    the cluster `ray start` left)."""
    address = os.environ.get("RAY_ADDRESS", "").strip()
    if address in ("", "auto", "local"):
        return
    where = re.sub(r"^[A-Za-z]+://", "", address).split("/", 1)[0]
    host, _, port = where.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"RAY_ADDRESS={_short(address)!r}: not an address; give host:port, ray://host:port, auto or local")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as err:
        reason = f"no answer in {timeout:g} s" if isinstance(err, TimeoutError) else (err.strerror or str(err) or type(err).__name__)
        raise UserError(
            f"RAY_ADDRESS={address}: no Ray cluster reachable there ({reason}); "
            "start one (ray start --head), or unset RAY_ADDRESS for a local Ray instance"
        ) from None


# ----------------------------------------------------------------------------- planning


@dataclass(frozen=True)
class PlannedRun:
    """One run of a comparison: its config and its folder inside the comparison folder."""

    config: TrainConfig
    path: Path
    # The module that registers the problem, imported first in the run's fresh process
    # (a user's own problem is not among the built-in ones a new process knows).
    module: str = "sidechannel.problems"

    @property
    def name(self) -> str:
        return self.path.name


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
) -> tuple[dict, list[PlannedRun]]:
    """The comparison's meta data (compare.json) and its runs; checks everything and
    creates nothing.

    costs: where the preset's budget is in CPU seconds, each architecture's probed step and
    evaluation (`probe_costs`), which set its step cap, warm-up and evaluation interval
    (`clock_fields`); without them the runs keep the budget's nominal steps and are not
    yet checked against the folders there (`plan_on_clock` plans, probes, plans again)."""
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
    budget = p.budget(problem.id)
    base = TrainConfig(problem=problem.id, data=data, seed=seeds[0], device=device, **budget.config_fields())
    if p.recipe is not None:
        base = replace(base, **recipe_overrides(p.recipe, problem, overrides.get("steps", budget.steps)))
    base = replace(base, **p.fixed)
    if overrides:
        unknown = sorted(set(overrides) - set(asdict(base)))
        if unknown:
            raise UserError(f"unknown training options {', '.join(unknown)}")
        base = replace(base, **overrides)
    base = replace(base, spec=problem_spec(problem, base.spec))  # as train() writes it, so folders compare equal
    resolve_spec(base.spec, problem.main_shape)  # a network that does not fit the grid fails here, not in every run
    _check_budget(base)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder; a comparison folder is a folder")
    module = type(problem).__module__
    timed = {}  # per architecture: the fields its probed step sets under a CPU-second budget
    if budget.cpu_seconds is not None and costs:
        # An explicit step or time override is the user's budget: the probe sets only the rest.
        keep = {k: overrides[k] for k in ("steps", "warmup", "eval_every", "checkpoint_every") if k in overrides}
        timed = {a: {**clock_fields(base.time_limit, costs[a]), **keep} for a in archs if a in costs}
    runs = [
        PlannedRun(replace(base, arch=arch, seed=seed, **timed.get(arch, {})), out / run_name(problem.id, arch, seed), module)
        for arch in archs
        for seed in seeds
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


def plan_on_clock(
    problem_id: str, out: str | Path, *, threads: int | None, progress: bool = True, **kwargs
) -> tuple[dict, list[PlannedRun]]:
    """`plan`, and where the preset's budget is in CPU seconds, each architecture's step
    probed (or read from the folder's compare.json, so that a re-run plans the same runs)
    and the runs planned again with those costs."""
    meta, runs = plan(problem_id, out, **kwargs)
    seconds = meta["config"]["time_limit"]
    if meta["preset"]["budget"].get("cpu_seconds") is None:
        return meta, runs
    saved_file = Path(out) / COMPARISON_META
    saved = json.loads(saved_file.read_text()).get("costs", {}) if saved_file.is_file() else {}
    costs = {}
    for run in runs:
        arch = run.config.arch
        if arch in costs:
            continue
        if arch in saved:
            costs[arch] = saved[arch]
            continue
        if progress:
            print(f"{meta['problem']}: probing a step of {arch} ({seconds:g} CPU s a run)", file=sys.stderr, flush=True)
        fields = {k: v for k, v in asdict(run.config).items() if k not in ("problem", "arch", "device", "seed")}
        costs[arch] = probe_costs(meta["problem"], arch, fields, threads or 1, "cpu", rounds=PROBE_ROUNDS_PLAN, limit=PROBE_SHARE * seconds)
    return plan(problem_id, out, **kwargs, costs=costs)


def _check_existing(run: PlannedRun) -> None:
    """A run folder already there is resumed or reused only if it is of the same budget."""
    if not has_config(run.path):
        return
    saved = read_config(run.path)
    wanted = asdict(run.config)
    diff = [k for k in _PLANNED_FIELDS if k in saved and saved[k] != wanted[k]]
    if diff:
        raise UserError(
            f"{run.path} holds a run of another config (differs in {', '.join(diff)}); "
            "use another --out, or remove that folder to train it again"
        )


# ----------------------------------------------------------------------------- running


def _run_one(cfg_dict: dict, out: str, threads: int | None, module: str = "sidechannel.problems") -> dict:
    """Train (or resume) one run; executed in a fresh process by either executor."""
    importlib.import_module(module)
    if threads:
        torch.set_num_threads(threads)
    out_path = Path(out)
    clear_failure(out_path)
    cfg = config_from_dict(cfg_dict)
    resume = has_checkpoint(out_path)
    return train(cfg, out_path, resume=resume, progress=False)


def _message(err: BaseException) -> str:
    """One line for the table: a UserError's own message, else the type and message."""
    text = str(err) if isinstance(err, UserError) else f"{type(err).__name__}: {err}"
    return " ".join(text.split()) or type(err).__name__


class _Board:
    """Rich progress over the runs: each run's state (waiting, running, done, reused,
    failed), its last logged step and smoothed error, and a line for the whole set."""

    def __init__(self, runs: list[PlannedRun], enabled: bool):
        self.runs = runs
        self.enabled = enabled
        self.state = {r.path: "waiting" for r in runs}
        if not enabled:
            return
        self.progress = Progress(
            TextColumn("{task.fields[state]:>8}"),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[err]}"),
            TimeElapsedColumn(),
            # Not a terminal (a log file): wide enough that names and states are not cut.
            console=Console(stderr=True) if sys.stderr.isatty() else Console(stderr=True, width=160),
        )
        self.total = self.progress.add_task("all runs", total=len(runs), state="", err="")
        self.tasks = {r.path: self.progress.add_task(r.name, total=r.config.steps, state="waiting", err="", start=False) for r in runs}
        self.progress.start()

    def set(self, run: PlannedRun, state: str, note: str = "") -> None:
        self.state[run.path] = state
        if not self.enabled:
            return
        task = self.tasks[run.path]
        if state == "running":
            self.progress.start_task(task)
        fields = {"state": state}
        if state in ("done", "reused"):
            fields["completed"] = run.config.steps
        if state == "failed":
            fields["err"] = note[:80]
            self.progress.console.log(f"{run.name} failed: {note}")
        if state in ("done", "reused", "failed"):
            self.progress.stop_task(task)
        self.progress.update(task, **fields)

    def refresh(self) -> None:
        if not self.enabled:
            return
        for run in self.runs:
            if self.state[run.path] == "running":
                step = last_step(run.path)
                err = _last_error(run.path)
                self.progress.update(self.tasks[run.path], completed=step, err="" if err is None else f"err {err:.4g}")
        counts = {s: list(self.state.values()).count(s) for s in ("done", "reused", "failed", "running")}
        finished = counts["done"] + counts["reused"] + counts["failed"]
        left = len(self.runs) - finished - counts["running"]
        self.progress.update(
            self.total,
            completed=finished,
            state="",
            err=f"{counts['running']} going, {counts['done'] + counts['reused']} done, {counts['failed']} failed, {left} left",
        )

    def close(self) -> None:
        if self.enabled:
            self.refresh()
            self.progress.stop()


def _last_error(run_dir: Path) -> float | None:
    row = last_row(run_dir)
    return None if row is None else row.get("smoothed_error")


def execute(
    runs: list[PlannedRun],
    *,
    jobs: int = 1,
    threads: int | None = None,
    executor: str = "local",
    progress: bool = True,
    isolate: bool = True,
) -> dict[Path, dict]:
    """Run every planned run that has no summary.json yet, `jobs` at once; returns per run
    folder {"state": "done" | "reused" | "failed", "summary": ..., "error": ...}.

    Each run trains in a fresh process (local: a spawned process per run; ray: a task in a
    worker that exits after it), with `threads` torch threads (default: the cores split
    over the jobs). A run that fails is recorded in its folder's failed.json and does not
    stop the others. An interrupted comparison resumes when run again."""
    threads = threads or max(1, cpu_cores() // jobs)
    board = _Board(runs, progress)
    outcomes: dict[Path, dict] = {}
    pending = []
    for run in runs:
        summary = read_summary(run.path)
        if summary is not None:
            outcomes[run.path] = {"state": "reused", "summary": summary}
            board.set(run, "reused")
        else:
            pending.append(run)
    board.refresh()
    try:
        if executor == "ray":
            _execute_ray(pending, threads, board, outcomes)
        else:
            _execute_local(pending, jobs, threads, isolate, board, outcomes)
    finally:
        board.close()
    return outcomes


def _record(run: PlannedRun, board: _Board, outcomes: dict, summary: dict | None, error: BaseException | None) -> None:
    if error is None:
        outcomes[run.path] = {"state": "done", "summary": summary}
        board.set(run, "done")
    else:
        message = _message(error)
        write_failure(run.path, message)
        outcomes[run.path] = {"state": "failed", "error": message}
        board.set(run, "failed", message)


_INTERRUPTED = "interrupted; finished runs are kept and unfinished ones resume from their checkpoints: run the same command again"


def _execute_local(pending, jobs, threads, isolate, board, outcomes) -> None:
    if not isolate:
        _execute_inline(pending, threads, board, outcomes)
        return
    ctx = multiprocessing.get_context("spawn")
    stop = threading.Event()

    def one(run: PlannedRun):
        if stop.is_set():
            return None
        board.set(run, "running")
        # A fresh process per run: its peak memory is its own, and a crash is contained.
        # It ends with this process however this one ends (kill -9 included), so that no
        # orphan trains on holding the run's lock.
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            return pool.submit(_run_one, asdict(run.config), str(run.path), threads, run.module).result()

    with cf.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(one, run): run for run in pending}
        waiting = set(futures)
        try:
            while waiting:
                done, waiting = cf.wait(waiting, timeout=1.0, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    err = fut.exception()
                    _record(futures[fut], board, outcomes, None if err else fut.result(), err)
                board.refresh()
        except KeyboardInterrupt:
            # The runs going get the same Ctrl-C and stop at a checkpoint; start no others.
            stop.set()
            cf.wait(waiting)
            raise UserError(_INTERRUPTED) from None


def _execute_inline(pending, threads, board, outcomes) -> None:
    """One run after another in this process and thread (tests, notebooks): Ctrl-C
    reaches the training loop, which stops at a checkpoint; then the comparison stops."""
    for run in pending:
        board.set(run, "running")
        try:
            _record(run, board, outcomes, _run_one(asdict(run.config), str(run.path), threads, run.module), None)
        except KeyboardInterrupt:
            raise UserError(_INTERRUPTED) from None
        except Exception as err:
            _record(run, board, outcomes, None, err)
            if isinstance(err, UserError) and str(err).startswith("interrupted"):  # train's answer to Ctrl-C
                raise UserError(_INTERRUPTED) from None


def _execute_ray(pending, threads, board, outcomes) -> None:
    ray = _ray_module()
    own = not ray.is_initialized()
    if own:
        # RAY_ADDRESS (or a running `ray start`) points at a cluster; else a local instance.
        ray.init(include_dashboard=False, log_to_driver=False)
    try:
        cuda = any(pick_device(r.config.device).type == "cuda" for r in pending) or (
            any(r.config.device == "auto" for r in pending) and ray.cluster_resources().get("GPU", 0) > 0
        )
        # max_calls=1: the worker exits after its run, as a fresh local process would.
        task = ray.remote(num_cpus=threads, num_gpus=1 if cuda else 0, max_calls=1)(_run_one)
        refs = {}
        submitted = time.time() - 1  # file times are coarse on some file systems
        for run in pending:
            refs[task.remote(asdict(run.config), str(run.path), threads, run.module)] = run
            board.set(run, "queued")
        waiting = list(refs)
        try:
            while waiting:
                done, waiting = ray.wait(waiting, num_returns=len(waiting), timeout=1.0)
                for ref in done:
                    try:
                        _record(refs[ref], board, outcomes, ray.get(ref), None)
                    except Exception as err:  # the task's exception, wrapped by Ray
                        _record(refs[ref], board, outcomes, None, getattr(err, "cause", None) or err)
                for ref in waiting:
                    run = refs[ref]
                    # Ray does not say when a task starts; train writes config.json when it does.
                    if board.state[run.path] == "queued" and started_since(run.path, submitted):
                        board.set(run, "running")
                board.refresh()
        except KeyboardInterrupt:
            for ref in waiting:
                ray.cancel(ref)
            raise UserError(_INTERRUPTED) from None
    finally:
        if own:
            ray.shutdown()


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


@locks_folder("out", "comparison folder")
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
) -> list[dict]:
    """Train each architecture on `problem_id` under `preset` for each seed, write the
    report in `out`; returns each run's summary (or {"status": "failed", "error": ...}).

    overrides: TrainConfig fields that replace the preset's (e.g. {"steps": 300}).
    isolate: train each run in a fresh process (measures its own peak memory)."""
    check_run_options(preset=preset, jobs=jobs, threads=threads, executor=executor, device=device)
    meta, runs = plan_on_clock(
        problem_id,
        out,
        threads=threads or max(1, cpu_cores() // jobs),
        progress=progress,
        preset=preset,
        archs=archs,
        seeds=[seed] if seeds is None else seeds,
        data=data,
        overrides=overrides,
        device=device,
    )
    check_comparison_files(out)  # before the runs: a link in place of report.md is refused, not found after hours
    _write_meta(Path(out), meta)
    outcomes = execute(runs, jobs=jobs, threads=threads, executor=executor, progress=progress, isolate=isolate)
    write_report(Path(out))
    return _results(runs, outcomes)


def reproduce(
    problem_ids: list[str],
    out: str | Path,
    *,
    preset: str = "quick",
    seeds: list[int] = (0,),
    overrides: dict | None = None,
    device: str = "auto",
    progress: bool = True,
    threads: int | None = None,
    jobs: int = 1,
    executor: str = "local",
    isolate: bool = True,
) -> Path:
    """`compare` on each problem (one comparison folder per problem in `out`), all runs
    sharing one pool of `jobs`; then Table II over them in out/table2.md."""
    check_run_options(preset=preset, jobs=jobs, threads=threads, executor=executor, device=device)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder; a reproduction folder is a folder")
    problem_ids = parse_problems(",".join(problem_ids))  # registered ids with their version: the folders' names
    plans = [
        plan_on_clock(
            pid,
            out / pid,
            threads=threads or max(1, cpu_cores() // jobs),
            progress=progress,
            preset=preset,
            seeds=list(seeds),
            overrides=overrides,
            device=device,
        )
        for pid in problem_ids
    ]
    check_file_target(out / "table2.md")
    for meta, _ in plans:
        check_comparison_files(out / meta["problem"])
    for meta, _ in plans:
        _write_meta(out / meta["problem"], meta)
    every = [run for _, runs in plans for run in runs]
    execute(every, jobs=jobs, threads=threads, executor=executor, progress=progress, isolate=isolate)
    folders = [out / meta["problem"] for meta, _ in plans]
    for folder in folders:
        write_report(folder)
    return write_table2(folders, out / "table2.md", sections=[_equal_time(folders, jobs, threads, executor, progress, isolate, device)])


def _equal_time(folders: list[Path], jobs, threads, executor, progress, isolate, device) -> list[str]:
    """Where a comparison ran on an efficient network, its best architecture on the Table I
    network at equal CPU time (`sidechannel.experiments.equal_time`); the lines of Table II's section on it."""
    from sidechannel.experiments.equal_time import equal_time_section, plan_table1

    planned = [(folder, t) for folder in folders if (t := plan_table1(folder, threads=threads or 1, device=device)) is not None]
    if not planned:
        return []
    for _, (meta, runs) in planned:
        _write_meta(runs[0].path.parent, meta)
    execute(
        [r for _, (_, runs) in planned for r in runs], jobs=jobs, threads=threads, executor=executor, progress=progress, isolate=isolate
    )
    pairs = [(folder, runs[0].path.parent) for folder, (_, runs) in planned]
    for _, t_folder in pairs:
        write_report(t_folder)
    return equal_time_section(pairs)


def failed_runs(folders: list[Path]) -> tuple[list[str], int]:
    """The runs of these comparison folders (their compare.json) that have no summary.json,
    each as `name: error` (the error from its failed.json); and how many runs they hold.
    A folder without compare.json holds none."""
    failed, total = [], 0
    for folder in map(Path, folders):
        meta = folder / "compare.json"
        for entry in json.loads(meta.read_text())["runs"] if meta.exists() else []:
            total += 1
            if read_summary(folder / entry["run"]) is None:
                failure = read_failure(folder / entry["run"])
                failed.append(f"{entry['run']}: {failure['error'] if failure else 'not run'}")
    return failed, total


def _write_meta(folder: Path, meta: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_text(folder / COMPARISON_META, json.dumps(meta, indent=2) + "\n")
