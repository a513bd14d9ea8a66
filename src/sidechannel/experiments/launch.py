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

Stopping: the commands run under `sidechannel.processes.interruptible`, so SIGINT and
SIGTERM both reach an executor as a KeyboardInterrupt. The local executor's workers sit in
process groups of their own (a Ctrl-C at the terminal reaches this process alone); it
starts no further call, sends each running worker one SIGINT (its trainer stops at the
next step and saves its checkpoint), waits up to STOP_GRACE seconds for them, kills what
is left, and raises the KeyboardInterrupt again. The command then ends with one line
saying how to resume (`Interrupted`, exit status 130 or 143), and the same command run
again resumes every unfinished run from its checkpoint.
"""

from __future__ import annotations

import contextlib
import functools
import importlib
import math
import multiprocessing
import multiprocessing.connection
import os
import re
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from sidechannel import heap
from sidechannel.config import SEED_MAX, TrainConfig, config_from_dict
from sidechannel.data import config_problem
from sidechannel.errors import UserError
from sidechannel.experiments.presets import PRESETS
from sidechannel.limits import MAX_JOBS, MAX_THREADS
from sidechannel.machine import check_threads, cpu_cores, omp_threads, torch_threads
from sidechannel.models.registry import warn_flat_grid
from sidechannel.precision import pick_device
from sidechannel.problems import get_problem, problem_spec
from sidechannel.processes import Interrupted, die_with_parent, own_signals, received_signal, signals_blocked
from sidechannel.runs import clear_failure, has_checkpoint, has_config, last_row, read_summary, started_since, write_failure
from sidechannel.train import PLAIN_EVERY, RunInterrupted, live_display, progress_note, train

EXECUTORS = ("local", "ray")
SEEDS_MAX = 1000  # seeds in one comparison; each is a run of every architecture
JOBS_MAX = MAX_JOBS  # runs at once; 0.3's name here of the bound in sidechannel.limits
THREADS_MAX = MAX_THREADS  # torch threads per run; likewise
RAY_CONNECT_TIMEOUT = 10.0  # seconds for RAY_ADDRESS to answer; Ray itself retries for minutes
STOP_GRACE = 10.0  # seconds a stopped worker has to reach its next step and save its checkpoint before it is killed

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
    check_threads(threads)  # 1 to THREADS_MAX
    if threads is None:
        omp_threads()  # an OMP_NUM_THREADS that is no number of threads is refused before any work
    heap.setting()  # so is a SIDECHANNEL_HEAP that names no setting (each run takes it, `heap.apply`)
    if executor not in EXECUTORS:
        raise UserError(f"--executor {executor!r}: known executors are {', '.join(EXECUTORS)}")
    if executor == "ray" and not ray_module().is_initialized():
        check_ray_address()
    dev = pick_device(device)
    if dev.type == "cuda" and executor == "local" and not torch.cuda.is_available():
        raise UserError(f"--device {device}: CUDA is not available on this machine")


def threads_per_run(threads: int | None, jobs: int) -> int:
    """Torch threads for each of `jobs` runs at once, chosen as torch and OpenMP programs
    choose them: `threads` (--threads) as given; else OMP_NUM_THREADS; else this machine's
    cores split over the jobs, so that jobs x threads <= cores, and no more than this
    process's own torch threads, so that a Python caller's `torch.set_num_threads(n)` holds
    for its runs too. (A run on more threads than its share of the cores waits for them: on
    a loaded 2-core machine, stacking's step took 410 ms on two threads, 37 ms on one.)"""
    if threads:
        return threads
    return omp_threads() or max(1, min(cpu_cores() // jobs, torch.get_num_threads()))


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


class WorkerDied(RuntimeError):
    """A worker process that ended without an answer (killed, or crashed below Python)."""


class RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker process, kept as its cause."""

    def __str__(self) -> str:
        return self.args[0]


def _child(conn, parent: int, fn: Callable, args: tuple) -> None:
    """The body of a local worker process: end with the parent, take the stop signals as
    `own_signals` says, tell the parent it runs, and send back `fn(*args)`'s outcome:
    ("done", result) or ("error", exception, traceback text; empty for a UserError)."""
    die_with_parent(parent)
    own_signals()
    try:
        conn.send(("started",))
        outcome = ("done", fn(*args))
    except BaseException as err:  # KeyboardInterrupt included: a stop before the trainer took SIGINT over
        outcome = ("error", err, "" if isinstance(err, UserError) else "".join(traceback.format_exception(err)))
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # answered: a late stop request changes nothing
    try:
        conn.send(outcome)
    except Exception as err:  # a result or exception that does not pickle
        conn.send(("error", RuntimeError(f"{_message(outcome[1])} (not sent back: {type(err).__name__})"), ""))
    conn.close()
    # Everything the call kept is on disk (written atomically) and its answer is in the pipe:
    # the interpreter's teardown (torch's included) took seconds on a loaded machine, which
    # a stopped comparison would spend waiting.
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(0)


def _exit_text(code: int | None) -> str:
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit status {code}"


class _Worker:
    """One call in a fresh spawned process (`_child`), as its parent sees it."""

    def __init__(self, ctx, call: Call):
        self.call, self.started = call, False
        self.conn, child_end = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_child, args=(child_end, os.getpid(), call.fn, call.args), name="sidechannel-worker")
        with signals_blocked():  # inherited: no stop signal reaches it before `own_signals`
            self.process.start()
        child_end.close()

    def read(self) -> tuple[Any, BaseException | None] | None:
        """The next message, once `conn` is ready: None for "started", else (result, error)."""
        try:
            message = self.conn.recv()
        except EOFError:
            self.process.join()
            message = ("error", WorkerDied(f"its process ended without an answer ({_exit_text(self.process.exitcode)})"), "")
        if message[0] == "started":
            self.started = True
            return None
        self.process.join()
        self.conn.close()
        if message[0] == "done":
            return message[1], None
        error, text = message[1], message[2]
        if text:
            error.__cause__ = RemoteTraceback(text)
        return None, error

    def stop(self) -> None:
        """SIGINT once the call runs (a trainer stops at its next step and checkpoints);
        before, there is nothing to keep: SIGKILL."""
        if not self.started:
            self.process.kill()
        elif self.process.exitcode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.process.pid, signal.SIGINT)


def _stop_workers(workers: list[_Worker]) -> None:
    """Stop each worker once (`_Worker.stop`), wait up to STOP_GRACE seconds for them to
    end (a second stop signal: not at all), then kill and reap any left."""
    for w in workers:
        w.stop()
    deadline = time.monotonic() + STOP_GRACE
    try:
        while (left := [w.process.sentinel for w in workers if w.process.exitcode is None]) and time.monotonic() < deadline:
            multiprocessing.connection.wait(left, timeout=min(0.5, max(0.0, deadline - time.monotonic())))
            for w in workers:
                w.process.join(0)  # sets exitcode of one that ended
    except KeyboardInterrupt:
        pass
    finally:
        for w in workers:
            w.process.kill()
        for w in workers:
            w.process.join()
            w.conn.close()


def run_local(
    calls: Iterable[Call], *, jobs: int, on_start: Callable[[Any], Any] | None = None, on_end: OnEnd, tick: Callable[[], Any] | None = None
) -> None:
    """Each call in a fresh spawned process, `jobs` at once; `tick` about once a second.
    A KeyboardInterrupt (Ctrl-C, or SIGTERM under `interruptible`; or one raised by
    `on_end`), or any other exception here, starts no further call, stops the workers
    going (`_stop_workers`: each trainer stops at its next step with a checkpoint) and is
    raised again once they ended: no worker outlives the call."""
    ctx = multiprocessing.get_context("spawn")
    todo = iter(calls)
    live: dict[Any, _Worker] = {}
    try:
        while True:
            while len(live) < jobs and (call := next(todo, None)) is not None:
                if on_start is not None:
                    on_start(call.key)
                worker = _Worker(ctx, call)
                live[worker.conn] = worker
            if not live:
                return
            for conn in multiprocessing.connection.wait(list(live), timeout=1.0):
                outcome = live[conn].read()
                if outcome is not None:
                    on_end(live.pop(conn).call.key, *outcome)
            if tick is not None:
                tick()
    except BaseException:
        _stop_workers(list(live.values()))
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
    """Progress on stderr, a row per task: its state, name, bar, count, a note and the time
    taken. Live (rich) where stderr itself is a terminal (FORCE_COLOR or not: `live_display`) or in
    a notebook; elsewhere (a log file, a pipe, or
    `live=False`: --no-progress) plain lines, so that a log shows what is running: a row's
    line when it moved, at most every PLAIN_EVERY seconds, and each line given to `log`.
    Nothing where there is no stderr. Subclasses read their rows' progress in `refresh`,
    which may run in another thread (`ticking`)."""

    def __init__(self, live: bool):
        self.stream = sys.stderr
        console = Console(stderr=True) if self.stream is not None else None
        self.enabled = live and console is not None and live_display(console, self.stream)  # live
        self.plain = self.stream is not None and not self.enabled
        self.lock = threading.RLock()
        self.plain_rows: dict[Any, dict] = {}  # each plain row's fields, and what its last line said, when
        if self.enabled:
            self.progress = Progress(
                TextColumn("{task.fields[state]:>8}"),
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[note]}"),
                TimeElapsedColumn(),
                console=console,
            )
            self.progress.start()

    def add(self, name: str, total: int | None, state: str = "", start: bool = True, unit: str = "steps"):
        """A new row (`total` None: not known); returns its id for `update`."""
        if self.enabled:
            return self.progress.add_task(name, total=total, state=state, note="", start=start)
        row = len(self.plain_rows)
        self.plain_rows[row] = {"name": name, "total": total, "completed": 0, "note": "", "unit": unit, "said": None, "at": -math.inf}
        return row

    def update(self, row, *, now: bool = False, **fields) -> None:
        """Set a row's fields (completed, total, note, state); plain: its line, where it moved
        since the last one and that one is PLAIN_EVERY seconds old (`now`: however recent)."""
        with self.lock:
            if self.enabled:
                self.progress.update(row, **fields)
            elif self.plain:
                r = self.plain_rows[row]
                r.update({k: v for k, v in fields.items() if k in ("completed", "total", "note")})
                if (r["completed"], r["note"]) != r["said"] and (now or time.monotonic() - r["at"] >= PLAIN_EVERY):
                    r["said"], r["at"] = (r["completed"], r["note"]), time.monotonic()
                    self.log(self.line(row))

    def settle(self, row) -> None:
        """Take a plain row's fields as said: a row whose end another line told."""
        if self.plain:
            r = self.plain_rows[row]
            r["said"] = (r["completed"], r["note"])

    def line(self, row) -> str:
        """A plain row's line: `[name] 1,200/4,000 steps  note`."""
        r = self.plain_rows[row]
        count = f"{r['completed']:,}" + ("" if r["total"] is None else f"/{r['total']:,}")
        return f"[{r['name']}] {count} {r['unit']}" + (f"  {r['note']}" if r["note"] else "")

    def log(self, text: str) -> None:
        """One line on stderr (above a live display)."""
        with self.lock:
            if self.enabled:
                self.progress.console.print(text, markup=False, highlight=False)
            elif self.plain:
                print(text, file=self.stream, flush=True)

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        """The last refresh, and in a log each row's last state not yet said."""
        with self.lock:
            self.refresh()
            if self.enabled:
                self.progress.stop()
            for row in self.plain_rows:
                self.update(row, now=True)


@contextlib.contextmanager
def ticking(tick: Callable[[], Any], every: float = 1.0) -> Iterator[None]:
    """`tick()` about every `every` seconds in a thread while the block runs: the progress of
    runs trained in this thread (the inline executor), which has no loop of its own to call it."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(every):
            tick()

    thread = threading.Thread(target=loop, name="progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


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


def stops_at(configs: list[TrainConfig]) -> str:
    """Where runs of these configs stop, in words: "500 steps", "1,500 steps or 150 s of wall
    time, whichever comes first", "2,400-9,600 steps or 1,800 CPU s, ..." (the epochs and time
    of the first config; a range where the steps differ)."""
    c, steps = configs[0], sorted({c.steps for c in configs})
    if c.epochs is not None:
        budget = f"{c.epochs:g} epochs"
    else:
        budget = (f"{steps[0]:,}" if len(steps) == 1 else f"{steps[0]:,}-{steps[-1]:,}") + " steps"
    if c.time_limit is None:
        return budget
    return f"{budget} or {c.time_limit:,g} {'CPU s' if c.clock == 'cpu' else 's of wall time'}, whichever comes first"


def budget_line(runs: list[PlannedRun]) -> str:
    """What each run stops at, for the line a command prints before its runs start ("each run
    stops at 500 steps"); per problem where they differ."""
    groups: dict[tuple, list[TrainConfig]] = {}
    for run in runs:
        c = run.config
        groups.setdefault((c.problem, c.epochs, c.time_limit, c.clock if c.time_limit else None), []).append(c)
    texts: dict[str, list[str]] = {}
    for (problem, *_), configs in groups.items():
        texts.setdefault(stops_at(configs), []).append(problem)
    if len(texts) == 1:
        return f"each run stops at {next(iter(texts))}"
    return "each run stops at " + "; ".join(f"{text} ({', '.join(dict.fromkeys(problems))})" for text, problems in texts.items())


def run_labels(runs: list[PlannedRun]) -> dict[Path, str]:
    """Each run's name on the board: its folder below the one all of them share
    (`2d-block-v1__mixin__0`; `paper/mixin/2d-block-v1__mixin__0` for a recipe's arm), so
    that runs of one architecture and seed in two comparisons are told apart."""
    if not runs:
        return {}
    root = Path(os.path.commonpath([r.path.absolute().parent for r in runs]))
    return {r.path: r.path.absolute().relative_to(root).as_posix() for r in runs}


class RunBoard(Board):
    """A row per planned run (waiting, queued, running, done, reused or failed; its last
    logged step, smoothed validation error and time on its clock; once it ended, the step it
    stopped at and why, where that was not its budget: `168/500 time limit`) and a row for
    the whole set. Plain: a run's line at its evaluations, at most every PLAIN_EVERY seconds,
    and one line when it starts and when it ends (its status and final errors)."""

    def __init__(self, runs: list[PlannedRun], live: bool):
        super().__init__(live)
        self.runs = runs
        self.state = {r.path: "waiting" for r in runs}
        self.since = time.time() - 1  # file times are coarse on some file systems
        self.labels = run_labels(runs)
        tasks: dict[tuple, Any] = {}  # how a problem's errors are written, asked of it once, before any run starts
        for r in runs:
            key = (r.config.problem, r.config.data, r.config.test_data)
            if key not in tasks:
                tasks[key] = config_problem(r.config).task
        self.tasks = {r.path: tasks[(r.config.problem, r.config.data, r.config.test_data)] for r in runs}
        self.total = self.add("all runs", len(runs), unit="runs")
        self.rows = {r.path: self.add(self.labels[r.path], _total(r.config), "waiting", start=False) for r in runs}

    def set(self, run: PlannedRun, state: str, note: str = "", summary: dict | None = None) -> None:
        """A run's new state; `summary` (done, reused): the step it stopped at and its status."""
        with self.lock:
            self.state[run.path] = state
            row = self.rows[run.path]
            fields = {"state": state}
            if summary is not None:
                fields.update(completed=summary["steps"], note="" if summary["status"] == "done" else summary["status"])
            if state == "failed":
                fields["note"] = note[:80]
            if self.enabled:
                if state == "running":
                    self.progress.start_task(row)
                if state == "failed":
                    self.log(f"{self.labels[run.path]} failed: {note}")
                if state in ("done", "reused", "failed"):
                    self.progress.stop_task(row)
                self.progress.update(row, **fields)
            elif self.plain and state in ("running", "done", "reused", "failed"):
                self.log(self._line(run, state, note, summary))
                if state != "running":
                    self.settle(row)

    def _line(self, run: PlannedRun, state: str, note: str, summary: dict | None) -> str:
        """A plain line for a run that started or ended: `[name] done at 168/500 steps (time
        limit) in 151 s; validation 12.4%, test 13.0%`."""
        label = f"[{self.labels[run.path]}]"
        if state == "running":
            return f"{label} running"
        if state == "failed":
            return f"{label} failed: {note}"
        task, total = self.tasks[run.path], _total(run.config)
        steps = f"{summary['steps']:,}" + ("" if total is None else f"/{total:,}")
        why = "" if summary["status"] == "done" else f" ({summary['status']})"  # e.g. the time limit stopped it
        return (
            f"{label} {state} at {steps} steps{why} in {summary['seconds']:,.0f} s; "
            f"validation {task.format(summary.get('val_error'))}, test {task.format(summary.get('test_error'))}"
        )

    def refresh(self) -> None:
        with self.lock:
            for run in self.runs:
                # Ray does not say when a task starts; train writes config.json when it does.
                if self.state[run.path] == "queued" and started_since(run.path, self.since):
                    self.set(run, "running")
            for run in self.runs:
                if self.state[run.path] == "running":
                    row = last_row(run.path)
                    if row is not None:
                        self.update(self.rows[run.path], completed=row["step"], note=progress_note(row, run.config, self.tasks[run.path]))
            counts = {s: list(self.state.values()).count(s) for s in ("done", "reused", "failed", "running")}
            finished = counts["done"] + counts["reused"] + counts["failed"]
            left = len(self.runs) - finished - counts["running"]
            note = f"{counts['running']} going, {counts['done'] + counts['reused']} done, {counts['failed']} failed, {left} left"
            self.update(self.total, completed=finished, note=note)


def _total(cfg: TrainConfig) -> int | None:
    """A run's steps, where its config says them (a budget in epochs counts its training set's rows)."""
    return cfg.steps if cfg.epochs is None else None


def _run_one(cfg_dict: dict, out: str, threads: int | None, module: str = "sidechannel.problems") -> dict:
    """Train (or resume) one run on `threads` torch threads; executed in a fresh process by
    either executor, or in this one by the inline executor, whose caller gets its own
    thread count back."""
    importlib.import_module(module)
    out_path = Path(out)
    clear_failure(out_path)
    cfg = config_from_dict(cfg_dict)
    with torch_threads(threads):
        return train(cfg, out_path, resume=resumable(out_path), progress=False)


def resumable(run_dir: Path) -> bool:
    """Whether a planned run's folder holds a start of it (config.json; a checkpoint, if it
    got to one): `train` resumes it then, from step 0 where it stopped before its first
    checkpoint, and refuses to start one anew over it."""
    return has_config(run_dir) or has_checkpoint(run_dir)


def _message(err: BaseException) -> str:
    """One line for the table: a UserError's own message, else the type and message."""
    text = str(err) if isinstance(err, UserError) else f"{type(err).__name__}: {err}"
    return " ".join(text.split()) or type(err).__name__


INTERRUPTED = "interrupted; finished runs are kept and unfinished ones resume from their checkpoints: run the same command again"


def interrupted_run(error: BaseException | None) -> bool:
    """Whether a run's error is train's answer to a stop request (it stopped at a step
    boundary and saved its checkpoint): the command was stopped, the run did not fail."""
    return isinstance(error, RunInterrupted)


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
    process with `isolate=False`), with `threads` torch threads (`threads_per_run`). Before
    they start, one line on stderr says what each run stops at and its threads; the progress
    follows (`RunBoard`: live on a terminal, else plain lines, with progress=False too). A run that fails is recorded in its folder's failed.json and does not
    stop the others. A stop (SIGINT, SIGTERM, or a run stopped by one) stops every run at
    its next step with a checkpoint and raises `Interrupted`: run again, the comparison
    resumes."""
    threads = threads_per_run(threads, jobs)
    _warn_flat_grids(runs)
    board = RunBoard(runs, progress)
    board.log(f"{budget_line(runs)}; {threads} torch thread{'s' if threads > 1 else ''} per run, {jobs} at once")
    outcomes: dict[Path, dict] = {}
    pending = []
    for run in runs:
        summary = read_summary(run.path)
        if summary is not None:
            outcomes[run.path] = {"state": "reused", "summary": summary}
            board.set(run, "reused", summary=summary)
        else:
            pending.append(run)
    board.refresh()

    def record(run: PlannedRun, summary: dict | None, error: BaseException | None) -> None:
        if interrupted_run(error) or isinstance(error, KeyboardInterrupt):
            raise KeyboardInterrupt  # the run was stopped, not failed: so is the command
        if error is None:
            outcomes[run.path] = {"state": "done", "summary": summary}
            board.set(run, "done", summary=summary)
        else:
            message = _message(error)
            write_failure(run.path, message)
            outcomes[run.path] = {"state": "failed", "error": message}
            board.set(run, "failed", message)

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
            with ticking(board.refresh):
                run_inline(calls, on_start=running, on_end=record)
    except KeyboardInterrupt:
        raise Interrupted(INTERRUPTED, received_signal()) from None
    finally:
        board.close()
    return outcomes


def _warn_flat_grids(runs: list[PlannedRun]) -> None:
    """Say here, once for each problem and spec, that a network without a convolution reads
    a grid as a flat vector (`warn_flat_grid`): the runs' own processes, started after it,
    then stay silent. A problem that does not resolve is left to its run to report."""
    seen = set()
    for run in runs:
        c = run.config
        key = (c.problem, repr(c.problem_params), c.data, c.spec)
        if key in seen:
            continue
        seen.add(key)
        try:
            problem = config_problem(c)
            warn_flat_grid(problem.main_shape, problem_spec(problem, c.spec))
        except UserError:
            pass


def _wants_gpu(runs: list[PlannedRun], ray) -> bool:
    """Whether the Ray tasks of these runs take a GPU: a run on cuda, or on auto where the cluster has one."""
    return any(pick_device(r.config.device).type == "cuda" for r in runs) or (
        any(r.config.device == "auto" for r in runs) and ray.cluster_resources().get("GPU", 0) > 0
    )
