"""Choosing the architecture for your data (beyond the paper): an Optuna study over the
fusion families, their options and the training settings, on the validation split.

The paper chose its activation width by hand and notes that the activation map is
"sensitive to the tuning of the number of neurons per layer" (Section VI). `tune` makes
that choice a search: TPE sampling (seeded per trial), a pruner that stops hopeless
trials from their validation curves, and a study in a database that outlives the process.

A study folder holds:
    study.db          the Optuna studies (SQLite), unless --storage names another database
    tune.json         what the study was started with: problem, budget, space, seed
    trials/NNNN/run/  trial NNNN's run folder (sidechannel.train); trials/NNNN/.lock is
                      held by the process running it
    report.md, best.json, tune_trials.json and the figures, written at the end
    studies/NAME/     each further study given this folder (another --study, or the same
                      name in another --storage): its own tune.json, trials/ and report,
                      so that no study's trial folders or report are another's

The objective is the full validation error of the trial's final weights; every
evaluation reports its smoothed validation error to the pruner. The test set is read
once, at the end, for the best trial. `trials` is the total the study should reach:
finished, pruned and failed trials count, so the same command run again after an
interruption (kill -9 included) finishes the study. A trial whose process died is found
by its lock (free: its holder is gone), marked failed as interrupted (not counted) and
queued again with the same parameters and run folder, so that it resumes from its last
checkpoint, and claimed before the trials still queued at the start; SIGINT or SIGTERM
stops each trial at its next step with a checkpoint and queues it the same way. Several processes (--jobs, a second `tune`, Ray tasks) claim
trials one at a time under a lock beside the database, so the total is exact.
`--storage sqlite://` (in memory) is refused: every trial process would open its own.
"""

from __future__ import annotations

import functools
import importlib
import itertools
import json
import math
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from sidechannel.config import config_from_dict, train_command  # noqa: F401  (train_command: tune's public name)
from sidechannel.data import dataset_rows, resolve_problem
from sidechannel.errors import UserError
from sidechannel.experiments.launch import (
    Board,
    Call,
    check_run_options,
    interrupted_run,
    ray_session,
    resumable,
    run_local,
    run_ray,
    short,
    stops_at,
    threads_per_run,
)
from sidechannel.experiments.presets import PRESETS
from sidechannel.experiments.tune_report import counted, steps_spent, write_tune_report
from sidechannel.experiments.tune_space import Space, parse_space, read_space, start_archs
from sidechannel.fsio import check_folder_target, folder_lock, lock_is_held, waiting_lock, write_text
from sidechannel.machine import machine_description, torch_threads
from sidechannel.models import model_options, parse_arch
from sidechannel.models.registry import warn_flat_grid
from sidechannel.options import check_error_levels
from sidechannel.outputs import STUDY_DB, TUNE_JSON, check_folder_kind
from sidechannel.problems import problem_spec
from sidechannel.processes import stops_on_signals
from sidechannel.runs import finished_summary, load_config
from sidechannel.train import evaluate_test, train

PRUNERS = ("median", "halving", "none")


def _optuna():
    try:
        import optuna
    except ImportError:
        raise UserError("tune needs Optuna, the optional extra: pip install 'sidechannel[tune]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


# ----------------------------------------------------------------------------- the study


@dataclass(frozen=True)
class Setup:
    """What every trial of a study shares; saved as tune.json and in the study's attributes."""

    problem: str
    data: str | None
    base: dict  # TrainConfig fields every trial starts from (the budget)
    space: dict  # the space file's form
    seed: int
    pruner: str
    out: str
    storage: str
    study: str
    threads: int
    total_steps: int | None = None  # training steps the study may spend in all (beside --trials)
    start_from: str = "none"  # the architectures queued first (`tune_space.start_archs`); "none" in studies made before the option
    folder: str = ""  # the study's own folder (`study_home`): `out`, or out/studies/NAME; "" is `out`

    @property
    def home(self) -> Path:
        """Where this study's tune.json, trials and report live."""
        return Path(self.folder or self.out)

    def trial_dir(self, number: int) -> Path:
        return self.home / "trials" / f"{number:04d}"

    def run_path(self, trial) -> str:
        """The run folder of `trial` (an Optuna trial) relative to `home`: its own, or for a
        trial queued again after an interruption, the interrupted trial's (`_requeue`)."""
        return trial.user_attrs.get("run") or f"trials/{trial.number:04d}/run"

    def run_dir(self, trial) -> Path:
        return self.home / self.run_path(trial)

    def space_obj(self, problem) -> Space:
        return parse_space(self.space, problem, self.data, "the study's space")


@functools.lru_cache(maxsize=8)
def _storage(url: str):
    """An Optuna storage for `url`, one per process (every claim and progress refresh asks
    for it; a new one would build an engine and check the schema each time); one that
    cannot be opened is a UserError (not cached)."""
    optuna = _optuna()
    kwargs = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {}
    try:
        return optuna.storages.RDBStorage(url, engine_kwargs=kwargs)
    except Exception as err:  # SQLAlchemy's many errors: a bad URL, a missing driver, no server
        raise UserError(f"--storage {url}: cannot be opened ({type(err).__name__}: {' '.join(str(err).split())[:200]})") from None


def _pruner(name: str, steps: int, eval_every: int):
    optuna = _optuna()
    if name == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=steps // 4, interval_steps=eval_every)
    if name == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=max(eval_every, steps // 8), reduction_factor=3)
    return optuna.pruners.NopPruner()


def _sampler(seed: int, number: int, trials: int):
    """TPE seeded per trial, so that parallel processes do not draw the same values and a
    study is the same whichever process ran which trial."""
    optuna = _optuna()
    return optuna.samplers.TPESampler(seed=(seed * 1_000_003 + number) % 2**32, n_startup_trials=max(3, min(10, trials // 4)))


def _open_study(setup: Setup, trials: int, number: int = 0):
    optuna = _optuna()
    return optuna.load_study(
        study_name=setup.study,
        storage=_storage(setup.storage),
        sampler=_sampler(setup.seed, number, trials),
        pruner=_pruner(setup.pruner, setup.base["steps"], setup.base["eval_every"]),
    )


def _trial_dir(setup: Setup, number: int) -> Path:
    return setup.trial_dir(number)


def _requeue(study, trial, setup: Setup, why: str) -> None:
    """Fail `trial` as interrupted (not counted toward --trials) and queue its parameters
    again with its run folder, so that the rerun resumes from its last checkpoint."""
    optuna = _optuna()
    storage = study._storage  # the study's own storage object (Optuna's storage API is public)
    storage.set_trial_user_attr(trial._trial_id, "interrupted", True)
    storage.set_trial_user_attr(trial._trial_id, "error", why)
    study.tell(trial.number, state=optuna.trial.TrialState.FAIL)
    study.enqueue_trial(trial.params, user_attrs={"rerun_of": trial.number, "run": setup.run_path(trial)})


def _recover(study, setup: Setup) -> None:
    """Trials left RUNNING by a process that died: failed as interrupted, queued again."""
    optuna = _optuna()
    storage = study._storage
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        if lock_is_held(_trial_dir(setup, t.number)):
            continue
        # The list above may be stale: its process may have told the trial's end and let go
        # of the lock since. It tells before it lets go, so a fresh read after the lock was
        # seen free is the truth (a running trial is never served from Optuna's cache).
        if storage.get_trial(t._trial_id).state == optuna.trial.TrialState.RUNNING:
            _requeue(study, t, setup, "interrupted: its process ended before the trial finished")


START_FROM = ("none", "paper", "known-good")  # tune_space.start_archs; the last is the default


def paper_start(space: Space, problem, base: dict, preset: str, start_from: str = "paper") -> list[dict]:
    """The start's trials (`tune_space.start_archs`: for "paper", those `compare` would run
    at this budget) at their default options and the budget's training settings, as fixed
    parameters to queue first. A family the space lacks is left out (the baseline always:
    the default space has no grid-only family); a value the space cannot hold (an option's
    default outside its range, say) is left to the sampler."""
    settings = asdict(config_from_dict(base))  # the budget's fields over TrainConfig's defaults, as compare's runs
    queued = []
    for arch in start_archs(problem, PRESETS[preset], start_from):
        family, options = parse_arch(arch)
        if family not in space.families:
            continue
        values = {**model_options(family), **options}
        params = {"arch": family} if len(space.families) > 1 else {}
        for p in space.families[family]:
            value = values.get(p.name.split(".", 1)[1])
            if p.accepts(value):
                params[p.name] = value
        for p in space.train:
            if p.accepts(settings[p.name]):
                params[p.name] = settings[p.name]
        if params not in queued:
            queued.append(params)
    return queued


def _over_budget(setup: Setup, everything, live) -> bool:
    """Whether one more trial (its full steps) would take the study past --total-steps;
    a running trial holds its full steps until it ends."""
    if setup.total_steps is None:
        return False
    spent = sum(steps_spent(t) for t in everything if counted(t)) + setup.base["steps"] * len(live)
    return spent + setup.base["steps"] > setup.total_steps


def _claim(setup: Setup, trials: int, deadline: float | None):
    """Under the study's lock: recover dead trials, and ask for a new one if the study is
    short of `trials`; returns (study, trial, the trial's lock) or None. The trial's lock
    is taken before the study's is released, so no other process sees it unheld."""
    if deadline is not None and time.time() > deadline:
        return None
    with waiting_lock(Path(setup.out) / ".claim.lock"):
        study = _open_study(setup, trials)
        _recover(study, setup)
        everything = study.get_trials(deepcopy=False)
        live = [t for t in everything if t.state.name == "RUNNING"]
        if sum(counted(t) for t in everything) + len(live) >= trials or _over_budget(setup, everything, live):
            return None
        study.sampler = _sampler(setup.seed, len(everything), trials)
        trial = _rerun_first(study, everything) or study.ask()
        lock = folder_lock(_trial_dir(setup, trial.number), "trial folder")
        lock.__enter__()
        return study, trial, lock


def _rerun_first(study, everything):
    """The oldest waiting rerun of an interrupted trial (`_requeue`), claimed as `ask` claims
    a waiting trial, or None. `ask` takes the oldest waiting trial, and a rerun is queued
    behind the start's trials: with --trials short of that queue it would never run, and
    its checkpoint's steps would be lost; so a rerun goes first."""
    optuna = _optuna()
    for t in everything:
        if t.state == optuna.trial.TrialState.WAITING and "rerun_of" in t.user_attrs:
            if study._storage.set_trial_state_values(t._trial_id, state=optuna.trial.TrialState.RUNNING):
                return optuna.trial.Trial(study, t._trial_id)
    return None


def _objective(setup: Setup, trial, problem) -> float:
    optuna = _optuna()
    space = setup.space_obj(problem)
    arch, fields = space.sample(trial)
    cfg_fields = {**setup.base, **fields, "arch": arch}
    if cfg_fields.get("schedule") == "cosine" and "warmup" not in fields:
        cfg_fields["warmup"] = max(1, cfg_fields["steps"] // 50)
    cfg = config_from_dict(cfg_fields)
    trial.set_user_attr("config", asdict(cfg))

    def report(row: dict) -> None:
        trial.report(row["smoothed_error"], row["step"])
        if trial.should_prune():
            raise optuna.TrialPruned(f"pruned at step {row['step']} (smoothed validation error {row['smoothed_error']:.4g})")

    run = setup.run_dir(trial)
    # A rerun of an interrupted trial continues its run (from step 0 if it stopped before a checkpoint).
    summary = train(cfg, run, resume=resumable(run), progress=False, on_evaluation=report, test=False)
    trial.set_user_attr("steps", summary["steps"])
    trial.set_user_attr("ms_per_step", 1000 * summary["seconds_per_step"])
    trial.set_user_attr("params", summary["params"])
    return float(summary["val_error"])


def run_trials(
    setup: Setup,
    trials: int,
    deadline: float | None,
    threads: int | None,
    module: str = "sidechannel.problems",
    max_trials: int | None = None,
) -> int:
    """Claim and run trials until the study has `trials` (or `max_trials` ran here, or the
    deadline passed); returns how many ran here. Used by every executor."""
    importlib.import_module(module)
    optuna = _optuna()
    if threads:
        torch.set_num_threads(threads)
    problem = resolve_problem(setup.problem, None, setup.data)
    ran = 0
    while max_trials is None or ran < max_trials:
        claimed = _claim(setup, trials, deadline)
        if claimed is None:
            break
        study, trial, lock = claimed
        try:
            value = _objective(setup, trial, problem)
        except optuna.TrialPruned as err:
            trial.set_user_attr("pruned", str(err))
            study.tell(trial, state=optuna.trial.TrialState.PRUNED)
        except KeyboardInterrupt:
            raise  # the trial stays RUNNING; its free lock tells the next claim to queue it again
        except Exception as err:  # the trial's failure is recorded; the study goes on
            if interrupted_run(err):  # SIGINT (or SIGTERM) stopped it at a step, with a checkpoint
                _requeue(study, trial, setup, "interrupted: stopped before the trial finished")
                raise KeyboardInterrupt from None
            text = str(err) if isinstance(err, UserError) else f"{type(err).__name__}: {err}"
            trial.set_user_attr("error", " ".join(text.split())[:500])
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
        else:
            study.tell(trial, value)
        finally:
            lock.__exit__(None, None, None)
        ran += 1
    return ran


def _process_main(setup_dict: dict, trials: int, deadline: float | None, threads: int | None, module: str) -> int:
    return run_trials(Setup(**setup_dict), trials, deadline, threads, module)


def _ray_trial(setup_dict: dict, trials: int, deadline: float | None, threads: int | None, module: str) -> int:
    return run_trials(Setup(**setup_dict), trials, deadline, threads, module, max_trials=1)


TUNE_INTERRUPTED = (
    "interrupted; finished trials are kept in the study and an interrupted one resumes from its checkpoint: "
    "run the same command again to finish it"
)


def _in_memory(url: str) -> bool:
    """Whether a storage URL names an in-memory SQLite database (`sqlite://`, `sqlite:///:memory:`)."""
    return re.fullmatch(r"sqlite(\+\w+)?://(/(:memory:)?)?(\?.*)?", url.strip()) is not None


def _tune_json(folder: Path) -> dict | None:
    path = folder / TUNE_JSON
    return json.loads(path.read_text()) if path.is_file() else None


def _same_study(saved: dict, name: str, url: str, out: Path) -> bool:
    """Whether the tune.json `saved` is of study `name` in storage `url`. A folder's default
    database counts as the same wherever the folder has moved since."""

    def default(storage: str, folder: str | Path) -> bool:
        return storage == f"sqlite:///{(Path(folder) / STUDY_DB).resolve()}"

    storage = saved.get("storage", "")
    return saved.get("study") == name and (storage == url or (default(storage, saved.get("out", "")) and default(url, out)))


def study_home(out: Path, name: str, url: str) -> Path:
    """The folder of study `name` (in storage `url`) in the study folder `out`: `out` for
    the study whose tune.json it holds, or for the first study of a folder that holds none;
    out/studies/NAME for any other, so that several studies in one folder (and storage)
    keep their trial folders and reports apart. A studies/NAME folder of another study
    (two names that make one folder name) is refused."""
    own = _tune_json(out)
    if own is None or _same_study(own, name, url, out):
        return out
    home = out / "studies" / (re.sub(r"[^A-Za-z0-9=._-]+", "_", name).strip(".") or "_")
    other = _tune_json(home)
    if other is not None and not _same_study(other, name, url, out):
        raise UserError(f"{home} holds the study {other.get('study')!r} of {other.get('storage')}; give another --study or --out")
    return home


@stops_on_signals(TUNE_INTERRUPTED)
def tune(
    problem_id: str | None,
    out: str | Path,
    *,
    trials: int,
    data: str | None = None,
    steps: int | None = None,
    timeout: float | None = None,
    jobs: int = 1,
    threads: int | None = None,
    executor: str = "local",
    storage: str | None = None,
    study: str | None = None,
    space: str | Path | dict | None = None,
    pruner: str = "median",
    seed: int = 0,
    preset: str = "quick",
    overrides: dict | None = None,
    progress: bool = True,
    isolate: bool = True,
    total_steps: int | None = None,
    start_from: str = "known-good",
) -> Path:
    """Run (or continue) the study until it holds `trials` trials, then evaluate the best on
    the test set once and write the report; returns report.md.

    overrides: TrainConfig fields every trial takes instead of the preset's (e.g. train_size).
    total_steps: the training steps the study may spend in all; no trial starts that would
    go past it (a pruned trial spends only the steps it ran, so pruning buys more trials).
    start_from: the trials queued before sampling (`tune_space.start_archs`): "known-good"
    the project's best for the task and compare's paper set, "paper" compare's set as it
    runs it, "none" nothing."""
    optuna = _optuna()
    for name, value in (("trials", trials), ("jobs", jobs)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise UserError(f"--{name} {value}: must be an integer >= 1")
    if steps is not None and (not isinstance(steps, int) or steps < 1):
        raise UserError(f"--steps {steps}: must be an integer >= 1")
    if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
        raise UserError(f"--timeout {timeout}: must be a number of seconds > 0")
    if total_steps is not None and (not isinstance(total_steps, int) or isinstance(total_steps, bool) or total_steps < 1):
        raise UserError(f"--total-steps {total_steps}: must be an integer >= 1")
    if start_from not in START_FROM:
        raise UserError(f"--start-from {start_from!r}: one of {', '.join(START_FROM)}")
    if pruner not in PRUNERS:
        raise UserError(f"--pruner {pruner!r}: known pruners are {', '.join(PRUNERS)}")
    check_run_options(preset=preset, jobs=jobs, threads=threads, executor=executor, device="cpu")
    problem = resolve_problem(problem_id, None, data)
    out = check_folder_target(out)
    check_folder_kind(out, "tune")
    raw_space = read_space(space, problem, data)
    space_obj = parse_space(
        raw_space, problem, data, "the default space" if space is None else "the space" if isinstance(space, dict) else str(space)
    )
    budget = PRESETS[preset].budget(problem.id).config_fields()
    if data is not None:
        fifth = max(1, min(budget["test_size"], dataset_rows(data) // 5))
        budget.update(test_size=fifth, val_size=fifth)
    if steps is not None:
        budget.update(steps=steps, checkpoint_every=max(budget["eval_every"], steps // 10))
    base = {**budget, "problem": problem.id, "data": data, "seed": seed, "device": "cpu", "time_limit": None, **(overrides or {})}
    config_from_dict(base).validate()  # an override that is not a field, or a bad value, fails here
    check_error_levels(base.get("error_levels", ()), problem.task.classification)
    if base.get("spec"):
        base["spec"] = problem_spec(problem, base["spec"])  # a network name the problem lacks fails here, not in every trial
    warn_flat_grid(problem.main_shape, problem_spec(problem, base.get("spec")))  # once for the study; its trials inherit it said
    if total_steps is not None and total_steps < base["steps"]:
        raise UserError(f"--total-steps {total_steps:,}: less than one trial's {base['steps']:,} steps")
    queue = paper_start(space_obj, problem, base, preset, start_from)
    study_name = study or f"{problem.id}"
    if storage is not None and _in_memory(storage):
        raise UserError(
            f"--storage {storage}: an in-memory database lives in one process, and every trial runs in a process of "
            "its own; give a database file (sqlite:///path/study.db, the default in --out) or a database server"
        )
    url = storage or f"sqlite:///{(out / STUDY_DB).resolve()}"
    threads = threads_per_run(threads, jobs)
    data = None if data is None else str(Path(data).resolve())
    base["data"] = data
    study_home(out, study_name, url)  # a study folder of another study is refused before any folder exists
    if storage is not None:
        _storage(url)  # a URL that cannot be opened is refused before any folder exists
    out.mkdir(parents=True, exist_ok=True)
    attrs = {"problem": problem.id, "data": data, "base": base, "space": raw_space, "seed": seed, "pruner": pruner}
    if start_from != "none":  # absent for "none", as in studies made before the option
        attrs["start_from"] = start_from
    with waiting_lock(out / ".claim.lock"):  # one process at a time decides whose folder `out` is
        home = study_home(out, study_name, url)
        setup = Setup(
            problem.id,
            data,
            base,
            raw_space,
            seed,
            pruner,
            str(out.resolve()),
            url,
            study_name,
            threads,
            total_steps,
            start_from,
            folder=str(home.resolve()),
        )
        opened = optuna.create_study(study_name=study_name, storage=_storage(url), direction="minimize", load_if_exists=True)
        saved = opened.user_attrs.get("setup")
        if saved is None:
            opened.set_user_attr("setup", attrs)
            for params in queue:  # once, when the study is made: a rerun finds them queued or run
                opened.enqueue_trial(params, user_attrs={"start": start_from})
        else:
            _check_same(saved, attrs, study_name)
        write_text(home / TUNE_JSON, json.dumps({**asdict(setup), "trials": trials, "machine": machine_description()}, indent=2) + "\n")
    deadline = None if timeout is None else time.time() + timeout
    module = type(problem).__module__
    board = _StudyBoard(setup, trials, progress)
    pruned = "" if pruner == "none" else f" (or earlier, where the {pruner} pruner stops it)"
    board.log(f"each trial stops at {stops_at([config_from_dict(base)])}{pruned}; {threads} torch thread{'s' * (threads > 1)} per trial")
    try:
        if executor == "ray":
            _execute_ray(setup, trials, deadline, module, board)
        elif jobs == 1 and not isolate:
            with torch_threads(threads):  # trials in this process: the caller's count back after them
                run_trials(setup, trials, deadline, threads, module)
        else:
            _execute_local(setup, trials, deadline, jobs, module, board)
    finally:
        board.close()
    return finish(setup, trials)


def _check_same(saved: dict, wanted: dict, name: str) -> None:
    for key, label in (
        ("problem", "problem"),
        ("data", "data file"),
        ("base", "budget"),
        ("space", "search space"),
        ("pruner", "pruner"),
        ("seed", "seed"),
        ("start_from", "start (--start-from)"),
    ):
        default = "none" if key == "start_from" else None  # studies made before --start-from have no entry
        was, now = saved.get(key, default), wanted.get(key, default)
        if was != now:
            raise UserError(
                f"study {name!r} was started with another {label} ({short(json.dumps(was), 80)}, not {short(json.dumps(now), 80)}); "
                "use another --study or --out"
            )


def _execute_local(setup: Setup, trials: int, deadline, jobs: int, module: str, board: Board) -> None:
    """`jobs` fresh processes, each claiming and running trials until the study is full; the
    first error of one (not of a trial: a trial's is recorded in the study) is raised after."""
    errors = []
    calls = [Call(n, _process_main, (asdict(setup), trials, deadline, setup.threads, module)) for n in range(jobs)]
    run_local(calls, jobs=jobs, on_end=lambda _, ran, error: errors.append(error), tick=board.refresh)
    for error in errors:
        if error is not None:
            raise error


def _execute_ray(setup: Setup, trials: int, deadline, module: str, board: Board) -> None:
    """One Ray task per trial (num_cpus = threads), as many in flight as the cluster has CPUs
    for, until a task finds nothing left to claim. A task whose worker died ran one trial,
    which the next claim finds unheld and queues again."""
    with ray_session() as ray:
        width = max(1, int(ray.cluster_resources().get("CPU", 1) // setup.threads))
        calls = itertools.repeat(Call(None, _ray_trial, (asdict(setup), trials, deadline, setup.threads, module)))
        run_ray(calls, num_cpus=setup.threads, width=width, on_end=lambda _, ran, error: error is None and ran == 0, tick=board.refresh)


class _StudyBoard(Board):
    """A row for the study: the trials counted toward --trials, by state, and the best so far."""

    def __init__(self, setup: Setup, trials: int, enabled: bool):
        super().__init__(enabled)
        self.setup, self.trials = setup, trials
        self.row = self.add(setup.study, trials, state="study", unit="trials")

    def refresh(self) -> None:
        if not (self.enabled or self.plain):
            return
        try:
            ts = _open_study(self.setup, self.trials).get_trials(deepcopy=False)
        except Exception:  # a database busy for a moment: the next refresh reads it
            return
        states = [t.state.name for t in ts if not t.user_attrs.get("interrupted")]
        values = [t.value for t in ts if t.state.name == "COMPLETE"]
        note = (
            f"{states.count('COMPLETE')} complete, {states.count('PRUNED')} pruned, {states.count('FAIL')} failed, "
            f"{states.count('RUNNING')} running" + (f"; best validation {min(values):.4g}" if values else "")
        )
        self.update(self.row, completed=sum(counted(t) for t in ts), note=note)


# ----------------------------------------------------------------------------- the end


def finish(setup: Setup, trials: int) -> Path:
    """Evaluate the best trial on the test set (once) and write best.json and the report."""
    study = _open_study(setup, trials)
    complete = [t for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    best = min(complete, key=lambda t: (t.value, t.number)) if complete else None
    run = None
    if best is not None:
        run = setup.run_dir(best)
        with waiting_lock(Path(setup.out) / ".claim.lock"):  # a second process finishing too evaluates nothing twice
            if finished_summary(run).get("test_error") is None:
                evaluate_test(run)
        cfg = load_config(run)
        write_text(setup.home / "best.json", json.dumps(asdict(cfg), indent=2) + "\n")
    return write_tune_report(setup, study, best, run)
