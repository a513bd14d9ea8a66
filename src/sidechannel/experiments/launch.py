"""How the experiments' runs are launched (beyond the paper): the option checks that
compare, reproduce, recipes and tune share, the executors, the progress board, and
`execute`, which trains a list of planned runs and records each one's outcome.

The executors run calls (a module-level function and its arguments):

    local   each call in a fresh spawned process, `jobs` at once; a process ends with
            this one however this one ends (kill -9 included), so that no orphan trains
            on holding a run's lock (`sidechannel.processes.die_with_parent`)
    ray     each call a Ray task in a worker that exits after it, as a fresh local
            process would; on RAY_ADDRESS's cluster, `ray start`'s, or a local instance
    inline  one call after another in this process and thread (tests, notebooks)

A fresh process per run gives each run its own peak memory and contains a crash.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import functools
import importlib
import multiprocessing
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from sidechannel.config import SEED_MAX, TrainConfig, config_from_dict
from sidechannel.errors import UserError
from sidechannel.experiments.presets import PRESETS
from sidechannel.machine import cpu_cores
from sidechannel.precision import pick_device
from sidechannel.problems import get_problem
from sidechannel.processes import die_with_parent
from sidechannel.runs import clear_failure, has_checkpoint, last_row, last_step, read_summary, started_since, write_failure
from sidechannel.train import train

EXECUTORS = ("local", "ray")
SEEDS_MAX = 1000  # seeds in one comparison; each is a run of every architecture
JOBS_MAX = 256  # runs at once
THREADS_MAX = 256  # torch threads per run (a Ray task's node may have more cores than this machine)
RAY_CONNECT_TIMEOUT = 10.0  # seconds for RAY_ADDRESS to answer; Ray itself retries for minutes

# ----------------------------------------------------------------------------- checks


def short(text: str, width: int = 40) -> str:
    """`text` for a message, cut to `width` characters."""
    text = str(text)
    return text if len(text) <= width else text[: width - 3] + "..."


def parse_seeds(text: str | list[int] | tuple[int, ...]) -> list[int]:
    """`"0,1,2"` -> [0, 1, 2]: at most SEEDS_MAX distinct integers from 0 to SEED_MAX (2**63 - 1)."""
    items = [str(t).strip() for t in text] if isinstance(text, (list, tuple)) else str(text).split(",")
    given = short(text if isinstance(text, str) else ",".join(items))
    if len(items) > SEEDS_MAX:
        raise UserError(f"--seeds {given}: {len(items):,} seeds; a comparison takes at most {SEEDS_MAX:,}")
    seeds = []
    for item in items:
        item = item.strip()
        if not re.fullmatch(r"\d+", item):
            raise UserError(f"--seeds {given}: {short(item)!r} is not a seed; give integers >= 0 separated by commas, e.g. 0,1,2")
        # The length first: int() refuses strings of more than 4,300 digits.
        if len(item) > len(str(SEED_MAX)) or int(item) > SEED_MAX:
            raise UserError(f"--seeds {given}: {short(item)} is too large; a seed is at most 2**63 - 1 = {SEED_MAX}")
        seeds.append(int(item))
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {given}: a seed is repeated; give each seed once")
    return seeds


def parse_jobs(text: str) -> int:
    """`--jobs` as given: a whole number from 1 to JOBS_MAX."""
    if not re.fullmatch(r"\s*\d{1,9}\s*", text) or not 1 <= int(text) <= JOBS_MAX:
        raise UserError(f"--jobs {short(text)}: runs at once must be an integer >= 1 and <= {JOBS_MAX}")
    return int(text)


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
    """Every option of compare/reproduce/recipes/tune that is not a training field, before any work."""
    if preset not in PRESETS:
        raise UserError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    if not isinstance(jobs, int) or isinstance(jobs, bool) or not 1 <= jobs <= JOBS_MAX:
        raise UserError(f"--jobs {jobs}: runs at once must be an integer >= 1 and <= {JOBS_MAX}")
    if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or not 1 <= threads <= THREADS_MAX):
        raise UserError(f"--threads {threads}: threads per run must be an integer >= 1 and <= {THREADS_MAX}")
    if executor not in EXECUTORS:
        raise UserError(f"--executor {executor!r}: known executors are {', '.join(EXECUTORS)}")
    if executor == "ray" and not ray_module().is_initialized():
        check_ray_address()
    dev = pick_device(device)
    if dev.type == "cuda" and executor == "local" and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine")


def threads_per_run(threads: int | None, jobs: int) -> int:
    """`--threads` as given, else this machine's cores split over the jobs."""
    return threads or max(1, cpu_cores() // jobs)


def ray_module():
    """Ray, the optional extra; a UserError naming it where it is not installed."""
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
        raise UserError(f"RAY_ADDRESS={short(address)!r}: not an address; give host:port, ray://host:port, auto or local")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as err:
        reason = f"no answer in {timeout:g} s" if isinstance(err, TimeoutError) else (err.strerror or str(err) or type(err).__name__)
        raise UserError(
            f"RAY_ADDRESS={address}: no Ray cluster reachable there ({reason}); "
            "start one (ray start --head), or unset RAY_ADDRESS for a local Ray instance"
        ) from None


# ----------------------------------------------------------------------------- executors


@dataclass(frozen=True)
class Call:
    """What an executor runs: `fn(*args)`, with `key` handed back to the caller's callbacks.
    `fn` is a module-level function, so that a fresh process or a Ray worker imports it."""

    key: Any
    fn: Callable
    args: tuple = ()


# on_end(key, result, error): error is None, or what the call raised (result is then None).
OnEnd = Callable[[Any, Any, BaseException | None], Any]


def run_inline(calls: Iterable[Call], *, on_start: Callable[[Any], Any], on_end: OnEnd) -> None:
    """Each call in this process and thread, in order; Ctrl-C reaches the call itself."""
    for call in calls:
        on_start(call.key)
        try:
            result = call.fn(*call.args)
        except Exception as err:
            on_end(call.key, None, err)
        else:
            on_end(call.key, result, None)


def run_local(
    calls: Iterable[Call], *, jobs: int, on_start: Callable[[Any], Any] | None = None, on_end: OnEnd, tick: Callable[[], Any] | None = None
) -> None:
    """Each call in a fresh spawned process, `jobs` at once; `tick` about once a second.
    Ctrl-C: the processes going get it too (they stop at a checkpoint), none other starts,
    and the KeyboardInterrupt is raised once they have ended."""
    ctx = multiprocessing.get_context("spawn")
    stop = threading.Event()

    def one(call: Call):
        if stop.is_set():
            return None
        if on_start is not None:
            on_start(call.key)
        with cf.ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            return pool.submit(call.fn, *call.args).result()

    with cf.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(one, call): call for call in calls}
        waiting = set(futures)
        try:
            while waiting:
                done, waiting = cf.wait(waiting, timeout=1.0, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    err = fut.exception()
                    on_end(futures[fut].key, None if err else fut.result(), err)
                if tick is not None:
                    tick()
        except KeyboardInterrupt:
            stop.set()
            cf.wait(waiting)
            raise


@contextlib.contextmanager
def ray_session() -> Iterator[Any]:
    """The `ray` module, connected: to the instance already initialized, else, for the
    block, to RAY_ADDRESS's cluster (or `ray start`'s), else to a local instance."""
    ray = ray_module()
    own = not ray.is_initialized()
    if own:
        ray.init(include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        if own:
            ray.shutdown()


def run_ray(
    calls: Iterable[Call],
    *,
    num_cpus: int,
    num_gpus: int = 0,
    width: int | None = None,
    on_submit: Callable[[Any], Any] | None = None,
    on_end: OnEnd,
    tick: Callable[[], Any] | None = None,
) -> None:
    """Each call a Ray task of `num_cpus` CPUs and `num_gpus` GPUs, at most `width` in flight
    (None: every call at once, queued by Ray); `tick` about once a second. `calls` may be
    endless: once `on_end` returns True no further call is submitted, and those in flight
    are waited for. Ctrl-C cancels the tasks in flight and is raised again."""
    calls = iter(calls)
    with ray_session() as ray:
        tasks: dict[Callable, Any] = {}
        refs: dict[Any, Call] = {}
        more = True
        try:
            while True:
                while more and (width is None or len(refs) < width):
                    call = next(calls, None)
                    if call is None:
                        more = False
                        break
                    if call.fn not in tasks:  # max_calls=1: the worker exits after its task
                        tasks[call.fn] = ray.remote(num_cpus=num_cpus, num_gpus=num_gpus, max_calls=1)(call.fn)
                    refs[tasks[call.fn].remote(*call.args)] = call
                    if on_submit is not None:
                        on_submit(call.key)
                if not refs:
                    return
                done, _ = ray.wait(list(refs), num_returns=len(refs), timeout=1.0)
                for ref in done:
                    call = refs.pop(ref)
                    try:
                        result, error = ray.get(ref), None
                    except Exception as err:  # the task's exception, wrapped by Ray; or its worker's death
                        result, error = None, getattr(err, "cause", None) or err
                    if on_end(call.key, result, error):
                        more = False
                if tick is not None:
                    tick()
        except KeyboardInterrupt:
            for ref in refs:
                ray.cancel(ref)
            raise


# ----------------------------------------------------------------------------- progress


class Board:
    """Rich progress on stderr, a row per task: its state, name, bar, count, a note and the
    time taken. Nothing is drawn when disabled (--no-progress, or no stderr); subclasses
    read their rows' progress in `refresh`."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr is not None
        if not self.enabled:
            return
        self.progress = Progress(
            TextColumn("{task.fields[state]:>8}"),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[note]}"),
            TimeElapsedColumn(),
            # Not a terminal (a log file): wide enough that names and states are not cut.
            console=Console(stderr=True) if sys.stderr.isatty() else Console(stderr=True, width=160),
        )
        self.progress.start()

    def add(self, name: str, total: int, state: str = "", start: bool = True):
        """A new row; returns its id for `progress.update`."""
        return self.progress.add_task(name, total=total, state=state, note="", start=start)

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        if self.enabled:
            self.refresh()
            self.progress.stop()


# ----------------------------------------------------------------------------- planned runs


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


class RunBoard(Board):
    """A row per planned run (waiting, queued, running, done, reused or failed; its last
    logged step and smoothed validation error) and a row for the whole set."""

    def __init__(self, runs: list[PlannedRun], enabled: bool):
        super().__init__(enabled)
        self.runs = runs
        self.state = {r.path: "waiting" for r in runs}
        self.since = time.time() - 1  # file times are coarse on some file systems
        if self.enabled:
            self.total = self.add("all runs", len(runs))
            self.rows = {r.path: self.add(r.name, r.config.steps, "waiting", start=False) for r in runs}

    def set(self, run: PlannedRun, state: str, note: str = "") -> None:
        self.state[run.path] = state
        if not self.enabled:
            return
        row = self.rows[run.path]
        if state == "running":
            self.progress.start_task(row)
        fields = {"state": state}
        if state in ("done", "reused"):
            fields["completed"] = run.config.steps
        if state == "failed":
            fields["note"] = note[:80]
            self.progress.console.log(f"{run.name} failed: {note}")
        if state in ("done", "reused", "failed"):
            self.progress.stop_task(row)
        self.progress.update(row, **fields)

    def refresh(self) -> None:
        for run in self.runs:
            # Ray does not say when a task starts; train writes config.json when it does.
            if self.state[run.path] == "queued" and started_since(run.path, self.since):
                self.set(run, "running")
        if not self.enabled:
            return
        for run in self.runs:
            if self.state[run.path] == "running":
                row = last_row(run.path)
                err = None if row is None else row.get("smoothed_error")
                self.progress.update(self.rows[run.path], completed=last_step(run.path), note="" if err is None else f"err {err:.4g}")
        counts = {s: list(self.state.values()).count(s) for s in ("done", "reused", "failed", "running")}
        finished = counts["done"] + counts["reused"] + counts["failed"]
        left = len(self.runs) - finished - counts["running"]
        note = f"{counts['running']} going, {counts['done'] + counts['reused']} done, {counts['failed']} failed, {left} left"
        self.progress.update(self.total, completed=finished, note=note)


def _run_one(cfg_dict: dict, out: str, threads: int | None, module: str = "sidechannel.problems") -> dict:
    """Train (or resume) one run; executed in a fresh process by either executor."""
    importlib.import_module(module)
    if threads:
        torch.set_num_threads(threads)
    out_path = Path(out)
    clear_failure(out_path)
    cfg = config_from_dict(cfg_dict)
    return train(cfg, out_path, resume=has_checkpoint(out_path), progress=False)


def _message(err: BaseException) -> str:
    """One line for the table: a UserError's own message, else the type and message."""
    text = str(err) if isinstance(err, UserError) else f"{type(err).__name__}: {err}"
    return " ".join(text.split()) or type(err).__name__


_INTERRUPTED = "interrupted; finished runs are kept and unfinished ones resume from their checkpoints: run the same command again"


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

    Each run trains in a fresh process (local, or a Ray task with `executor="ray"`; in this
    process with `isolate=False`), with `threads` torch threads (default: the cores split
    over the jobs). A run that fails is recorded in its folder's failed.json and does not
    stop the others. An interrupted comparison resumes when run again."""
    threads = threads_per_run(threads, jobs)
    board = RunBoard(runs, progress)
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

    def record(run: PlannedRun, summary: dict | None, error: BaseException | None) -> None:
        if error is None:
            outcomes[run.path] = {"state": "done", "summary": summary}
            board.set(run, "done")
        else:
            message = _message(error)
            write_failure(run.path, message)
            outcomes[run.path] = {"state": "failed", "error": message}
            board.set(run, "failed", message)

    def record_inline(run: PlannedRun, summary: dict | None, error: BaseException | None) -> None:
        record(run, summary, error)
        if isinstance(error, UserError) and str(error).startswith("interrupted"):  # train's answer to Ctrl-C
            raise UserError(_INTERRUPTED) from None

    calls = [Call(run, _run_one, (asdict(run.config), str(run.path), threads, run.module)) for run in pending]
    running = functools.partial(board.set, state="running")
    try:
        if executor == "ray":
            with ray_session() as ray:
                gpus = 1 if _wants_gpu(pending, ray) else 0
                queued = functools.partial(board.set, state="queued")
                run_ray(calls, num_cpus=threads, num_gpus=gpus, on_submit=queued, on_end=record, tick=board.refresh)
        elif isolate:
            run_local(calls, jobs=jobs, on_start=running, on_end=record, tick=board.refresh)
        else:
            run_inline(calls, on_start=running, on_end=record_inline)
    except KeyboardInterrupt:
        raise UserError(_INTERRUPTED) from None
    finally:
        board.close()
    return outcomes


def _wants_gpu(runs: list[PlannedRun], ray) -> bool:
    """Whether the Ray tasks of these runs take a GPU: a run on cuda, or on auto where the cluster has one."""
    return any(pick_device(r.config.device).type == "cuda" for r in runs) or (
        any(r.config.device == "auto" for r in runs) and ray.cluster_resources().get("GPU", 0) > 0
    )
