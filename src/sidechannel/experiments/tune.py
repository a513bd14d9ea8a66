"""Choosing the architecture for your data (beyond the paper): an Optuna study over the
fusion families, their options and the training settings, on the validation split.

The paper chose its activation width by hand and notes that the activation map is
"sensitive to the tuning of the number of neurons per layer" (Section VI). `tune` makes
that choice a search: TPE sampling (seeded per trial), a pruner that stops hopeless
trials from their validation curves, and a study in a database that outlives the process.

A study folder holds:
    study.db          the Optuna study (SQLite), unless --storage names another database
    tune.json         what the study was started with: problem, budget, space, seed
    trials/NNNN/run/  trial NNNN's run folder (sidechannel.train); trials/NNNN/.lock is
                      held by the process running it
    report.md, best.json, and the figures, written at the end

The objective is the full validation error of the trial's final weights; every
evaluation reports its smoothed validation error to the pruner. The test set is read
once, at the end, for the best trial. `trials` is the total the study should reach:
finished, pruned and failed trials count, so the same command run again after an
interruption (kill -9 included) finishes the study. A trial whose process died is found
by its lock (free: its holder is gone), marked failed as interrupted (not counted) and
queued again with the same parameters. Several processes (--jobs, a second `tune`, Ray
tasks) claim trials one at a time under a lock beside the database, so the total is
exact.
"""

from __future__ import annotations

import functools
import json
import math
import multiprocessing
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sidechannel.config import TrainConfig, config_from_dict, train_command  # noqa: F401  (train_command: tune's public name)
from sidechannel.data import dataset_rows, resolve_problem
from sidechannel.errors import UserError
from sidechannel.experiments.compare import check_run_options, cpu_cores, machine_description
from sidechannel.experiments.presets import PRESETS
from sidechannel.experiments.tune_report import counted, steps_spent, write_tune_report
from sidechannel.fsio import check_folder_target, folder_lock, lock_is_held, waiting_lock, write_text
from sidechannel.models import list_models, model_options, parse_arch
from sidechannel.problems import problem_spec
from sidechannel.processes import die_with_parent
from sidechannel.runs import finished_summary, has_checkpoint, load_config
from sidechannel.train import evaluate_test, train

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

PRUNERS = ("median", "halving", "none")
TRAIN_FIELDS = ("lr", "batch_size", "weight_decay", "online", "augment", "schedule", "warmup", "precision", "epochs")


def _optuna():
    try:
        import optuna
    except ImportError:
        raise UserError("tune needs Optuna, the optional extra: pip install 'sidechannel[tune]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


# ----------------------------------------------------------------------------- the space


@dataclass(frozen=True)
class Param:
    """One dimension: a fixed value, a list of choices, or a range (int or float, log or not)."""

    name: str
    choices: tuple | None = None
    low: float | None = None
    high: float | None = None
    log: bool = False
    integer: bool = False

    def suggest(self, trial) -> Any:
        if self.choices is not None:
            return self.choices[0] if len(self.choices) == 1 else trial.suggest_categorical(self.name, list(self.choices))
        if self.integer:
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)

    def extremes(self) -> list:
        return list(self.choices) if self.choices is not None else [self.low, self.high]


@dataclass(frozen=True)
class Space:
    """The families with their option dimensions, and the training dimensions."""

    families: dict[str, tuple[Param, ...]]
    train: tuple[Param, ...]

    def sample(self, trial) -> tuple[str, dict]:
        """(architecture string, TrainConfig fields) of a trial."""
        family = trial.suggest_categorical("arch", list(self.families)) if len(self.families) > 1 else next(iter(self.families))
        options = {p.name.split(".", 1)[1]: p.suggest(trial) for p in self.families[family]}
        arch = family + (":" + ",".join(f"{k}={v}" for k, v in options.items()) if options else "")
        return arch, {p.name: p.suggest(trial) for p in self.train}


def _param(name: str, value: Any, where: str) -> Param:
    """A Param from its TOML form: a scalar (fixed), a list (choices), {low, high, log}."""
    if isinstance(value, list):
        if not value:
            raise UserError(f"{where}: {name} is an empty list; give at least one value")
        return Param(name, choices=tuple(value))
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"low", "high", "log"})
        if unknown or "low" not in value or "high" not in value:
            raise UserError(f"{where}: {name} must be a list of values or {{low = ..., high = ..., log = true|false}}, got {value}")
        low, high, log = value["low"], value["high"], value.get("log", False)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (low, high)):
            raise UserError(f"{where}: {name} low and high must be finite numbers, got {low!r} and {high!r}")
        if not isinstance(log, bool):
            raise UserError(f"{where}: {name} log must be true or false, got {log!r}")
        if low >= high:
            raise UserError(f"{where}: {name} needs low < high, got {low} and {high}")
        if log and low <= 0:
            raise UserError(f"{where}: {name} on a log scale needs low > 0, got {low}")
        return Param(name, low=low, high=high, log=log, integer=isinstance(low, int) and isinstance(high, int))
    return Param(name, choices=(value,))


# The default ranges of the registered families' options; an option not named here (a
# plugin's, say) stays at its declared default unless a space file gives it a range.
_DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "activation": {"hidden": {"low": 10, "high": 2000, "log": True}, "depth": [1, 2, 3]},
    "activation-deconv": {"hidden": {"low": 16, "high": 256, "log": True}, "depth": [1, 2], "width": [8, 16, 32, 64]},
    "hybrid": {"hidden": {"low": 10, "high": 2000, "log": True}, "depth": [1, 2]},
    "stack": {"at": [0, 1]},
    "kernel": {"hidden": [8, 16, 32, 64]},
    "compact-stack": {"channels": [1, 2, 4, 8], "hidden": [16, 32, 64]},
    "film": {"hidden": [0, 16, 64, 128]},
}
_NOT_BY_DEFAULT = ("baseline",)  # sees the grid only: the reference of compare, never the answer of a search


def default_space_dict(problem, data: str | None) -> dict:
    """The default space for a problem, in the space file's form."""
    families = {f: _DEFAULT_OPTIONS.get(f, {}) for f in list_models() if f not in _NOT_BY_DEFAULT}
    train = {
        "lr": {"low": 1e-4, "high": 3e-3, "log": True},
        "batch_size": [50, 100, 200],
        "weight_decay": [0.0, 1e-5, 1e-4, 1e-3],
        "schedule": ["constant", "cosine"],
    }
    if data is None:
        train["online"] = [False, True]  # fresh examples need the problem's generator
    if problem.symmetries:
        train["augment"] = [False, True]
    return {"arch": families, "train": train}


def read_space(path: str | Path | dict | None, problem, data: str | None) -> dict:
    """The raw space of a TOML file (or a dict of its form), or the default one (checked
    by `parse_space`)."""
    if path is None:
        return default_space_dict(problem, data)
    if isinstance(path, dict):
        return path
    path = Path(path)
    if not path.is_file():
        raise UserError(f"--space {path}: no such file")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise UserError(f"--space {path}: not a TOML file ({' '.join(str(err).split())})") from None


def parse_space(raw: dict, problem, data: str | None, where: str = "the space") -> Space:
    """The Space of a raw space (a TOML file's tables): every family, option and training
    field is checked here, before any trial."""
    unknown = sorted(set(raw) - {"arch", "train"})
    if unknown:
        raise UserError(f"{where}: unknown section {', '.join(unknown)}; a space has [arch.FAMILY] tables and a [train] table")
    arch, train_raw = raw.get("arch", {}), raw.get("train", {})
    if not isinstance(arch, dict) or not arch:
        raise UserError(f"{where}: no architecture; give at least one [arch.FAMILY] table (families: {', '.join(list_models())})")
    families = {}
    for family, options in arch.items():
        if family not in list_models():
            raise UserError(f"{where}: unknown architecture {family!r}; known: {', '.join(list_models())}")
        if not isinstance(options, dict):
            raise UserError(f"{where}: [arch.{family}] must be a table of options")
        declared = model_options(family)
        bad = sorted(set(options) - set(declared))
        if bad:
            raise UserError(f"{where}: {family} has no option {', '.join(bad)}; its options: {', '.join(declared) or '(none)'}")
        params = tuple(_param(f"{family}.{k}", v, where) for k, v in options.items())
        for p in params:
            for value in p.extremes():
                parse_arch(f"{family}:{p.name.split('.', 1)[1]}={value}")  # each value parses as the option's type
        families[family] = params
    if not isinstance(train_raw, dict):
        raise UserError(f"{where}: [train] must be a table of TrainConfig fields")
    bad = sorted(set(train_raw) - set(TRAIN_FIELDS))
    if bad:
        raise UserError(f"{where}: [train] cannot search {', '.join(bad)}; it searches {', '.join(TRAIN_FIELDS)}")
    train_params = tuple(_param(k, v, where) for k, v in train_raw.items())
    for p in train_params:
        for value in p.extremes():
            try:
                TrainConfig(**{p.name: value}).validate()
            except (UserError, TypeError) as err:
                raise UserError(f"{where}: [train] {p.name} = {value!r}: {err}") from None
        if p.name == "online" and data is not None and True in p.extremes():
            raise UserError(f"{where}: [train] online draws from a problem's generator; a --data file has none")
        if p.name == "augment" and True in p.extremes() and not problem.symmetries:
            raise UserError(f"{where}: [train] augment needs a problem with symmetries; {problem.id} has none")
    return Space(families, train_params)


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
    start_from: str = "none"  # "paper": compare's set queued first (see `paper_start`)

    def trial_dir(self, number: int) -> Path:
        return Path(self.out) / "trials" / f"{number:04d}"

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


def _recover(study, setup: Setup) -> None:
    """Trials left RUNNING by a process that died: failed as interrupted, queued again."""
    optuna = _optuna()
    storage = study._storage  # the study's own storage object (Optuna's storage API is public)
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        if lock_is_held(_trial_dir(setup, t.number)):
            continue
        # The list above may be stale: its process may have told the trial's end and let go
        # of the lock since. It tells before it lets go, so a fresh read after the lock was
        # seen free is the truth (a running trial is never served from Optuna's cache).
        if storage.get_trial(t._trial_id).state == optuna.trial.TrialState.RUNNING:
            storage.set_trial_user_attr(t._trial_id, "interrupted", True)
            storage.set_trial_user_attr(t._trial_id, "error", "interrupted: its process ended before the trial finished")
            study.tell(t.number, state=optuna.trial.TrialState.FAIL)
            study.enqueue_trial(t.params, user_attrs={"rerun_of": t.number})


START_FROM = ("none", "paper")


def _accepts(param: Param, value: Any) -> bool:
    """Whether a dimension can hold `value` (Optuna refuses a fixed value outside a
    categorical's choices)."""
    if param.choices is not None:
        return value in param.choices
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    return param.low <= value <= param.high and (not param.integer or float(value).is_integer())


def paper_start(space: Space, problem, base: dict, preset: str) -> list[dict]:
    """The trials that `compare` would run at this budget (the paper's set of the preset,
    at its widths, default options and the budget's training settings), as fixed
    parameters to queue first. A family the space lacks is left out (the baseline always:
    the default space has no grid-only family); a value the space cannot hold (an option's
    default outside its range, say) is left to the sampler."""
    from sidechannel.experiments.compare import default_archs

    settings = asdict(config_from_dict(base))  # the budget's fields over TrainConfig's defaults, as compare's runs
    queued = []
    for arch in default_archs(problem, PRESETS[preset]):
        family, options = parse_arch(arch)
        if family not in space.families:
            continue
        values = {**model_options(family), **options}
        params = {"arch": family} if len(space.families) > 1 else {}
        for p in space.families[family]:
            value = values.get(p.name.split(".", 1)[1])
            if _accepts(p, value):
                params[p.name] = value
        for p in space.train:
            if _accepts(p, settings[p.name]):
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
        trial = study.ask()
        lock = folder_lock(_trial_dir(setup, trial.number), "trial folder")
        lock.__enter__()
        return study, trial, lock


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

    run = _trial_dir(setup, trial.number) / "run"
    resume = has_checkpoint(run)
    summary = train(cfg, run, resume=resume, progress=False, on_evaluation=report, test=False)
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
    import importlib

    import torch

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
            raise
        except Exception as err:  # the trial's failure is recorded; the study goes on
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
    start_from: str = "none",
) -> Path:
    """Run (or continue) the study until it holds `trials` trials, then evaluate the best on
    the test set once and write the report; returns report.md.

    overrides: TrainConfig fields every trial takes instead of the preset's (e.g. train_size).
    total_steps: the training steps the study may spend in all; no trial starts that would
    go past it (a pruned trial spends only the steps it ran, so pruning buys more trials).
    start_from: "paper" queues compare's paper set (`paper_start`) as the first trials."""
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
    if base.get("spec"):
        base["spec"] = problem_spec(problem, base["spec"])  # a network name the problem lacks fails here, not in every trial
    if total_steps is not None and total_steps < base["steps"]:
        raise UserError(f"--total-steps {total_steps:,}: less than one trial's {base['steps']:,} steps")
    queue = paper_start(space_obj, problem, base, preset) if start_from == "paper" else []
    study_name = study or f"{problem.id}"
    url = storage or f"sqlite:///{(out / 'study.db').resolve()}"
    threads = threads or max(1, cpu_cores() // jobs)
    data = None if data is None else str(Path(data).resolve())
    base["data"] = data
    setup = Setup(problem.id, data, base, raw_space, seed, pruner, str(out.resolve()), url, study_name, threads, total_steps, start_from)
    if storage is not None:
        _storage(url)  # a URL that cannot be opened is refused before any folder exists
    out.mkdir(parents=True, exist_ok=True)
    attrs = {"problem": problem.id, "data": data, "base": base, "space": setup.space, "seed": seed, "pruner": pruner}
    if start_from != "none":  # absent for "none", as in studies made before the option
        attrs["start_from"] = start_from
    with waiting_lock(out / ".claim.lock"):
        opened = optuna.create_study(study_name=study_name, storage=_storage(url), direction="minimize", load_if_exists=True)
        saved = opened.user_attrs.get("setup")
        if saved is None:
            opened.set_user_attr("setup", attrs)
            for params in queue:  # once, when the study is made: a rerun finds them queued or run
                opened.enqueue_trial(params, user_attrs={"start": start_from})
        else:
            _check_same(saved, attrs, study_name)
    write_text(out / "tune.json", json.dumps({**asdict(setup), "trials": trials, "machine": machine_description()}, indent=2) + "\n")
    deadline = None if timeout is None else time.time() + timeout
    module = type(problem).__module__
    board = _Board(setup, trials, progress)
    try:
        if executor == "ray":
            _execute_ray(setup, trials, deadline, module, board)
        elif jobs == 1 and not isolate:
            run_trials(setup, trials, deadline, threads, module)
        else:
            _execute_local(setup, trials, deadline, jobs, module, board)
    except KeyboardInterrupt:
        raise UserError("interrupted; finished trials are kept in the study: run the same command again to finish it") from None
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
                f"study {name!r} was started with another {label} ({_short(was)}, not {_short(now)}); use another --study or --out"
            )


def _short(value) -> str:
    text = json.dumps(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _execute_local(setup: Setup, trials: int, deadline, jobs: int, module: str, board) -> None:
    """`jobs` spawned processes, each claiming and running trials until the study is full."""
    import concurrent.futures as cf

    ctx = multiprocessing.get_context("spawn")
    # The trial processes end with this one, kill -9 included (their claims are then free).
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
        futures = [pool.submit(_process_main, asdict(setup), trials, deadline, setup.threads, module) for _ in range(jobs)]
        while not all(f.done() for f in futures):
            cf.wait(futures, timeout=1.0)
            board.refresh()
        for f in futures:
            f.result()


def _execute_ray(setup: Setup, trials: int, deadline, module: str, board) -> None:
    """One Ray task per trial (num_cpus = threads), as many in flight as the cluster has CPUs for."""
    from sidechannel.experiments.compare import _ray_module

    ray = _ray_module()
    own = not ray.is_initialized()
    if own:
        ray.init(include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=setup.threads, max_calls=1)(_ray_trial)
        width = max(1, int(ray.cluster_resources().get("CPU", 1) // setup.threads))
        pending: list = []
        while True:
            while len(pending) < width:
                pending.append(task.remote(asdict(setup), trials, deadline, setup.threads, module))
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            board.refresh()
            if any(_ran(ray, ref) == 0 for ref in done):  # a task found nothing left to claim
                for ref in pending:
                    _ran(ray, ref)
                break
    finally:
        if own:
            ray.shutdown()


def _ran(ray, ref) -> int:
    """Trials a Ray task ran; a task whose worker died ran one, which the next claim finds
    unheld and queues again."""
    try:
        return ray.get(ref)
    except Exception:  # a lost worker, an out-of-memory kill: Ray's errors for a dead task
        return 1


class _Board:
    """A rich line per state: trials complete, pruned, failed, running, and the best so far."""

    def __init__(self, setup: Setup, trials: int, enabled: bool):
        self.setup, self.trials, self.enabled = setup, trials, enabled and sys.stderr is not None
        if not self.enabled:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(
            TextColumn("study {task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[note]}"),
            TimeElapsedColumn(),
            console=Console(stderr=True),
        )
        self.task = self.progress.add_task(setup.study, total=trials, note="")
        self.progress.start()

    def refresh(self) -> None:
        if not self.enabled:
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
        self.progress.update(self.task, completed=sum(counted(t) for t in ts), note=note)

    def close(self) -> None:
        if self.enabled:
            self.refresh()
            self.progress.stop()


# ----------------------------------------------------------------------------- the end


def finish(setup: Setup, trials: int) -> Path:
    """Evaluate the best trial on the test set (once) and write best.json and the report."""
    study = _open_study(setup, trials)
    complete = [t for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"]
    best = min(complete, key=lambda t: (t.value, t.number)) if complete else None
    run = None
    if best is not None:
        run = _trial_dir(setup, best.number) / "run"
        with waiting_lock(Path(setup.out) / ".claim.lock"):  # a second process finishing too evaluates nothing twice
            if finished_summary(run).get("test_error") is None:
                evaluate_test(run)
        cfg = load_config(run)
        write_text(Path(setup.out) / "best.json", json.dumps(asdict(cfg), indent=2) + "\n")
    return write_tune_report(setup, study, best, run)
