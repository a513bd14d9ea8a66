"""Training and evaluation as in the paper (Sections III-F and V-A), and beyond it.

Mini-batch Adam on a problem's examples; every `eval_every` steps the error on a random
subset of a held-out validation set, smoothed by a moving average whose window is much
shorter than the run (the paper measured this curve on its test pool; we keep the test
set for one evaluation, so that nothing chosen from the curve has seen it); at the end
the error on the whole validation set, on the whole test set (its only use), and on an
equal-size subset of the training set (the overfitting gap). Beyond the paper, all off by default
so that the reproduction is the paper's recipe: bf16 autocast where the hardware has it
(`precision`, default `auto`), fresh examples every step (`online`), random symmetries
of the problem (`augment`), a warm-up + cosine learning-rate schedule and AdamW.

Everything random is a pure function of (seed, step), each draw from its own stream
(sidechannel.streams): the training, validation and test sets, the data order of step t
(or its fresh examples), its augmentation, the eval subset of step t, the model
initialization.
A run can therefore stop at any checkpoint and resume to exactly the weights of an
uninterrupted run (on the CPU).

A run folder holds:
    config.json     the TrainConfig
    source.json     on dataset files: the problem description (imported data) and each
                    file's absolute path and sha256, so the run is usable without them
    metrics.jsonl   one line per evaluation (validation error, smoothed; wall and CPU time)
    checkpoint.pt   model, optimizer, step, config and source (tensors and plain data only)
    summary.json    final errors and measured costs, written when the run ends
    predictions.npz the full test set's targets and predictions
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from sidechannel import __version__, heap, runs
from sidechannel.batches import EpochBatches, Examples, OnlineBatches
from sidechannel.config import TrainConfig
from sidechannel.data import check_memory, config_problem, open_dataset
from sidechannel.errors import UserError
from sidechannel.fsio import folder_lock
from sidechannel.limits import MAX_STEPS
from sidechannel.machine import cpu_features, machine_description
from sidechannel.models import arch_family, build_model
from sidechannel.models.registry import warn_flat_grid
from sidechannel.normalize import Normalizer, predict
from sidechannel.options import check_error_levels
from sidechannel.outputs import check_folder_kind
from sidechannel.precision import autocast, grad_scaler, memory_format, pick_device, resolve_precision, to_memory_format
from sidechannel.problems import Batch, problem_spec
from sidechannel.processes import Interrupted
from sidechannel.runs import load_checkpoint, save_checkpoint
from sidechannel.streams import STREAM_AUGMENT, STREAM_EVAL, STREAM_TEST_SET, STREAM_TRAIN_SET, STREAM_VAL_SET, seeded


def _rss_mb() -> float:
    """Current resident memory of this process in MB (Linux /proc; else the peak)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# --------------------------------------------------------------------------- the run


class TrainingDiverged(UserError):
    """The loss became NaN or inf."""


class RunInterrupted(Interrupted):
    """A run that SIGINT or SIGTERM stopped at a step boundary, its checkpoint saved: one
    line saying how to continue it, and `exit_code` 130 or 143 (`Interrupted`). A comparison
    or a study tells a stopped run from a failed one by this class (the run resumes when the
    command is run again)."""

    def __init__(self, out: str | Path, step: int, signum: int = signal.SIGINT):
        super().__init__(f"interrupted at step {step:,}; checkpoint saved, continue with: sidechannel train --out {out} --resume", signum)
        self.out, self.step = str(out), step

    def __reduce__(self):  # sent back from a worker process whole, its fields included
        return type(self), (self.out, self.step, self.signum)


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def lr_at(cfg: TrainConfig, step: int, total: int, time_used: float = 0.0) -> float:
    """The learning rate of step `step`: linear warm-up, then constant or cosine to 0.

    time_used: seconds of `cfg.time_limit` spent on its clock; `cosine-time` decays over
    whichever of the step and the time budget is further along."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    if cfg.schedule == "constant":
        return cfg.lr
    progress = (step - cfg.warmup) / max(1, total - cfg.warmup)
    if cfg.schedule == "cosine-time":
        progress = max(progress, time_used / cfg.time_limit)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


@dataclass
class RunState:
    """What a checkpoint carries besides the weights: the step, the evaluation history
    and the clocks (wall time of the run, time spent in training steps, CPU time of the
    process in the run)."""

    step: int = 0
    history: list[dict] = field(default_factory=list)
    elapsed: float = 0.0
    train_seconds: float = 0.0
    cpu_elapsed: float = 0.0

    def save(self, path: Path, cfg: TrainConfig, model, opt, scaler, source: dict | None) -> None:
        clock = {"elapsed": self.elapsed, "train_seconds": self.train_seconds, "cpu_elapsed": self.cpu_elapsed}
        extra = {"history": self.history, "clock": clock}
        if scaler.is_enabled():
            extra["scaler"] = scaler.state_dict()
        save_checkpoint(path, cfg, self.step, model, opt, extra, source)

    @classmethod
    def load(cls, ckpt: dict, path: Path, cfg: TrainConfig, model, opt, scaler) -> RunState:
        runs.load_weights(model, ckpt["model"], path, cfg)
        opt.load_state_dict(ckpt["optim"])
        extra = ckpt["extra"]
        if "scaler" in extra:
            scaler.load_state_dict(extra["scaler"])
        clock = extra["clock"]
        return cls(ckpt["step"], extra["history"], clock["elapsed"], clock["train_seconds"], clock.get("cpu_elapsed", 0.0))


class Run:
    """Everything one training run holds, prepared and checked before any file is written."""

    def __init__(self, cfg: TrainConfig, out: Path, *, resume: bool):
        cfg.validate()
        heap.apply()  # every user of the trainer's step (train, the probes, the benchmarks) steps as a run does
        self.rank, self.world = _dist_info()
        self.out, self.ckpt_path = out, runs.checkpoint_path(out)
        if out.exists() and not out.is_dir():
            raise UserError(f"{out} exists and is not a folder; give a run folder")
        ckpt = self._checkpoint(resume)
        # A resumed run must read the files it was trained on: checked before anything reads them.
        prints = runs.data_fingerprints(cfg, ckpt.get("source") if ckpt else None, out)
        problem = config_problem(cfg)
        self.cfg = cfg = dataclasses.replace(cfg, problem=problem.id, spec=problem_spec(problem, cfg.spec))
        self.problem, self.task = problem, problem.task
        check_error_levels(cfg.error_levels, problem.task.classification)
        self.source = runs.data_source(prints, problem)
        if ckpt is not None:
            self._check_resumed_config(runs.checkpoint_config(ckpt, self.ckpt_path), "its checkpoint")
        elif resume:
            self._check_resumed_config(runs.load_config(out), "its config.json")
        if cfg.batch_size % self.world:
            raise UserError(f"batch_size={cfg.batch_size} does not split over {self.world} processes")
        if cfg.augment:
            problem.require_symmetries()
        self.device = pick_device(cfg.device)
        self.precision = resolve_precision(cfg.precision, self.device)
        self.layout = memory_format(cfg.memory_format, len(problem.grid_shape), self.precision)

        torch.manual_seed(cfg.seed)
        self.model = build_model(cfg.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=cfg.spec)
        if self.rank == 0:
            warn_flat_grid(problem.main_shape, cfg.spec)
        to_memory_format(self.model.to(self.device), self.layout)
        opt_class = torch.optim.AdamW if cfg.weight_decay > 0 else torch.optim.Adam
        self.opt = opt_class(self.model.parameters(), lr=cfg.lr, **({"weight_decay": cfg.weight_decay} if cfg.weight_decay > 0 else {}))
        self.scaler = grad_scaler(self.precision, self.device)
        self.state = RunState.load(ckpt, self.ckpt_path, cfg, self.model, self.opt, self.scaler) if ckpt is not None else RunState()
        self.net = self.model
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids)

        self.train_source, self.val_set = self._data()
        self._test_set: Examples | None = None
        self.norm = Normalizer(problem, self.device, self.layout, cfg.target_transform)
        self.criterion = self.task.loss(cfg.loss, cfg.huber_delta)
        self.total = cfg.total_steps(self.train_source.epoch_size)
        self.levels = cfg.error_levels or self.task.default_levels(problem.target_range)
        self.params = sum(p.numel() for p in self.model.parameters())
        self.label = f"{problem.id} {cfg.arch} [{self.precision}]"

    def _checkpoint(self, resume: bool) -> dict | None:
        """The checkpoint to resume from, or None: a new run, or one resumed that stopped
        before its first checkpoint (its config.json is there, no checkpoint.pt), which
        starts again from step 0. Without `resume`, a folder that holds a run (either file)
        is refused, so that a run is never replaced by accident; with it, a folder that
        holds none is refused, so that a mistyped --out is not a new run."""
        started = runs.has_config(self.out)
        if not resume:
            if self.rank == 0 and self.ckpt_path.exists():
                raise UserError(f"{self.out} already holds a run; pass --resume to continue it or choose another folder")
            if self.rank == 0 and started:
                raise UserError(
                    f"{self.out} holds a run that stopped before its first checkpoint; "
                    "pass --resume to start it again from step 0, or choose another folder"
                )
            return None
        if not self.ckpt_path.exists() and started:
            return None
        return load_checkpoint(self.ckpt_path)

    def _check_resumed_config(self, saved: TrainConfig, what: str) -> None:
        saved, cfg = asdict(saved), asdict(self.cfg)
        if saved != cfg:
            diff = [k for k in cfg if cfg[k] != saved[k]]
            raise UserError(f"cannot resume {self.out}: {what} is of another config (differs in {', '.join(diff)})")

    def _data(self) -> tuple[EpochBatches | OnlineBatches, Examples]:
        """The training batches and the validation set named by the config (the test set
        is `test_set`, made when first asked for: training never touches it).

        Generated: each set from its own stream, so none depends on another's size. A data
        file: its rows split by `TrainConfig.file_parts` (training, then `val_size`
        validation rows, then `test_size` test rows; or the test file, and the validation
        rows last)."""
        cfg, problem = self.cfg, self.problem
        if cfg.data is None:
            check_memory(problem, (0 if cfg.online else cfg.train_size) + cfg.val_size + cfg.test_size, "train_size + val_size + test_size")
            val = Examples(problem.generate(cfg.val_size, seeded(cfg.seed, STREAM_VAL_SET)))
            if cfg.online:
                return OnlineBatches(problem, cfg.seed, cfg.batch_size), val
            train = Examples(problem.generate(cfg.train_size, seeded(cfg.seed, STREAM_TRAIN_SET)))
            return EpochBatches(train, cfg.seed, cfg.batch_size), val
        self._train_file = open_dataset(cfg.data, problem.id, validate=True)  # every value checked before training
        n = len(self._train_file)
        parts = cfg.file_parts(n)
        cut = parts["training"].stop
        if cut <= 0:
            what = f"val_size={cfg.val_size}" + ("" if cfg.test_data is not None else f" + test_size={cfg.test_size}")
            raise UserError(f"{cfg.data} holds {n} examples, not more than the {what} held out; give a smaller --val-size or --test-size")
        if cfg.test_data is not None:
            open_dataset(cfg.test_data, problem.id, validate=True).close()  # checked now, read at the end
        if cfg.batch_size > cut:
            raise UserError(
                f"batch_size {cfg.batch_size:,} is larger than the training set ({cut:,} rows of {cfg.data} before the {n - cut:,} "
                f"held out): a mini-batch draws from it; give a --batch-size of at most {cut:,}, or a smaller --val-size or --test-size"
            )
        if cfg.total_steps(cut) > MAX_STEPS:
            raise UserError(
                f"epochs {cfg.epochs:g} of {cut:,} rows are {cfg.total_steps(cut):,} steps, more than {MAX_STEPS:,}; give fewer epochs"
            )
        val = Examples(self._train_file, np.asarray(parts["validation"]))
        return EpochBatches(Examples(self._train_file, np.asarray(parts["training"])), cfg.seed, cfg.batch_size), val

    @property
    def test_set(self) -> Examples:
        """The held-out test set: its own stream, the test file, or the data file's last rows."""
        if self._test_set is None:
            cfg = self.cfg
            if cfg.data is None:
                self._test_set = Examples(self.problem.generate(cfg.test_size, seeded(cfg.seed, STREAM_TEST_SET)))
            elif cfg.test_data is not None:
                self._test_set = Examples(open_dataset(cfg.test_data, self.problem.id))
            else:
                self._test_set = Examples(self._train_file, np.asarray(cfg.file_parts(len(self._train_file))["test"]))
        return self._test_set

    def train_step(self, step: int, time_used: float = 0.0) -> torch.Tensor:
        """One optimizer step on step `step`'s mini-batch (this rank's share); the loss, detached.
        time_used: seconds of the time budget spent (what `cosine-time` decays over)."""
        batch = self.train_source.batch(step)
        if self.cfg.augment:
            batch = self.problem.augment(batch, seeded(self.cfg.seed, STREAM_AUGMENT, step))
        rows = slice(self.rank, None, self.world)
        batch = Batch(batch.main[rows], batch.side[rows], batch.target[rows])
        for group in self.opt.param_groups:
            group["lr"] = lr_at(self.cfg, step, self.total, time_used)
        main, side = self.norm.inputs(batch)
        with autocast(self.precision, self.device):
            out = self.net(main, side)
        loss = self.criterion(out.float(), self.norm.target(batch))  # the loss in fp32
        if self.device.type == "cpu" and not torch.isfinite(loss):  # free on a CPU; a GPU checks at evaluations
            self.diverged(loss.item(), step)
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.step(self.opt)
        self.scaler.update()
        return loss.detach()

    def diverged(self, value: float, step: int):
        last = (
            f"its last good checkpoint (step {_ckpt_step(self.ckpt_path)}) is kept in {self.ckpt_path}"
            if self.ckpt_path.exists()
            else "no checkpoint was written yet"
        )
        raise TrainingDiverged(f"loss became {value} at step {step} of {self.cfg.arch} on {self.problem.id}; {last}. Try a smaller --lr.")

    def predict(self, examples: Examples, idx: np.ndarray) -> np.ndarray:
        return predict(self.model, examples, idx, self.norm, self.precision)

    def evaluate(self, state: RunState, loss: float) -> dict:
        """The error on this step's random validation subset, and the metrics row of the log."""
        cfg = self.cfg
        sub = seeded(cfg.seed, STREAM_EVAL, state.step).choice(len(self.val_set), min(cfg.eval_subset, len(self.val_set)), replace=False)
        err = self.task.error(self.predict(self.val_set, sub), self.val_set.get(sub).target)
        recent = [h["val_error"] for h in state.history[-(cfg.smooth - 1) :]] + [err] if cfg.smooth > 1 else [err]
        return {
            "step": state.step,
            "examples": state.step * cfg.batch_size,
            "time": state.elapsed,
            "cpu_time": state.cpu_elapsed,
            "loss": loss,
            "val_error": err,
            "smoothed_error": float(np.mean(recent)),
        }


class _LossMeter:
    """Sums the step losses on the device, so a step never waits for the GPU; read at evaluations."""

    def __init__(self, device: torch.device):
        self.total, self.count = torch.zeros((), device=device), 0

    def add(self, loss: torch.Tensor) -> None:
        self.total += loss
        self.count += 1

    def mean(self) -> float:
        value = self.total.item() / max(self.count, 1)
        self.total.zero_()
        self.count = 0
        return value


def train(
    cfg: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    on_evaluation: Callable[[dict], None] | None = None,
    test: bool = True,
) -> dict:
    """Run `cfg`, writing the run folder `out`; returns the summary.

    on_evaluation(row) sees every metrics row as it is logged (a tuner's pruner; an
    exception it raises ends the run, its checkpoint kept). test=False leaves the test set
    untouched (summary test_error None): `evaluate_test` evaluates it once, later.

    Under torchrun (WORLD_SIZE > 1) the process group is initialized here and each rank
    trains on its share of every global mini-batch; rank 0 writes the files and holds
    the run folder's lock (one writer per folder; a second process is refused). A folder
    that holds another command's work (a comparison, a study) is refused."""
    out = Path(out)
    heap.setting()  # a SIDECHANNEL_HEAP that names no setting is refused before any folder (Run takes it)
    check_folder_kind(out, "run")
    own_group = False
    if int(os.environ.get("WORLD_SIZE", 1)) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        own_group = True
    finished = False
    try:
        with folder_lock(out) if _dist_info()[0] == 0 else contextlib.nullcontext():
            summary = _train(cfg, out, resume=resume, progress=progress, on_evaluation=on_evaluation, test=test)
        finished = True
        return summary
    finally:
        if own_group:
            # Rank 0 finishes alone (final checkpoint, test predictions) long after the
            # others. A rank that tore down its group and exited meanwhile, with its
            # peer's connections still open, died now and then with SIGABRT; so every
            # rank waits here for all, and all tear down together. After a failure
            # there is no waiting: the peers may be gone.
            if finished:
                dist.barrier()
            dist.destroy_process_group()


def _train(cfg: TrainConfig, out: Path, *, resume: bool, progress: bool, on_evaluation=None, test: bool = True) -> dict:
    runs.check_run_files(out)  # a link where summary.json goes is refused now, not after the training
    run = Run(cfg, out, resume=resume)
    cfg, state, writer = run.cfg, run.state, run.rank == 0
    log = _Log(run, enabled=writer, progress=progress, on_evaluation=on_evaluation)
    losses, stop, status = _LossMeter(run.device), _StopFlag(), "done"
    t_start = time.perf_counter() - state.elapsed
    c_start = time.process_time() - state.cpu_elapsed
    try:
        while state.step < run.total:
            used = _time_used(cfg, t_start, c_start, run.world)
            if stop.requested or (cfg.time_limit is not None and used >= cfg.time_limit):
                status = "interrupted" if stop.requested else "time limit"
                break
            t_step = time.perf_counter()
            losses.add(run.train_step(state.step, used))
            state.step += 1
            state.train_seconds += time.perf_counter() - t_step
            state.elapsed = time.perf_counter() - t_start
            state.cpu_elapsed = time.process_time() - c_start
            if writer and (state.step % cfg.eval_every == 0 or state.step == run.total):
                log.evaluation(state, losses.mean())
            log.progress(state.step)
            if writer and state.step % cfg.checkpoint_every == 0:
                log.checkpoint(state)
        if writer and status == "time limit" and losses.count:
            log.evaluation(state, losses.mean())  # steps since the last row: the curve ends where the run stopped
    finally:
        stop.restore()
        log.close()
        run.train_source.close()
    state.elapsed = time.perf_counter() - t_start
    state.cpu_elapsed = time.process_time() - c_start
    if writer:
        log.checkpoint(state)
    if status == "interrupted":
        raise RunInterrupted(out, state.step, stop.signum)
    return _finish(run, state, status, log.peak_memory(), test=test) if writer else {}


class _Log:
    """Where a run writes as it goes (rank 0): the folder, metrics.jsonl, TensorBoard,
    the progress bar and checkpoints. Creating it creates the run folder."""

    def __init__(self, run: Run, *, enabled: bool, progress: bool, on_evaluation=None):
        self.run, self.enabled, self.on_evaluation = run, enabled, on_evaluation
        if enabled:
            runs.write_config(run.out, run.cfg, run.source)
            runs.truncate_metrics(run.out, run.state.step)
        if run.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(run.device)
        self.peak_rss = _rss_mb()
        self.board = _tensorboard(run.out) if run.cfg.tensorboard and enabled else None
        self.bar = _Progress(
            run.total, run.state.step, enabled=progress and enabled, label=run.label, note=lambda row: progress_note(row, run.cfg, run.task)
        )

    def evaluation(self, state: RunState, loss: float) -> None:
        if not math.isfinite(loss):  # a GPU run's NaN shows here, before it reaches a checkpoint
            self.bar.close()
            self.run.diverged(loss, state.step)
        row = self.run.evaluate(state, loss)
        self.peak_rss = max(self.peak_rss, _rss_mb())
        state.history.append(row)
        runs.append_metrics(self.run.out, row)
        if self.board is not None:
            for key in ("loss", "val_error", "smoothed_error"):
                self.board.add_scalar(key, row[key], state.step)
        self.bar.update(state.step, row)
        if self.on_evaluation is not None:
            try:
                self.on_evaluation(row)
            except BaseException:
                self.checkpoint(state)  # the run stops here, resumable
                raise

    def progress(self, step: int) -> None:
        self.bar.update(step)

    def checkpoint(self, state: RunState) -> None:
        state.save(self.run.ckpt_path, self.run.cfg, self.run.model, self.run.opt, self.run.scaler, self.run.source)

    def peak_memory(self) -> float:
        if self.run.device.type == "cuda":
            return torch.cuda.max_memory_allocated(self.run.device) / 2**20
        return max(self.peak_rss, _rss_mb())

    def close(self) -> None:
        self.bar.close()
        if self.board is not None:
            self.board.close()
            self.board = None


def _time_used(cfg: TrainConfig, t_start: float, c_start: float, world: int) -> float:
    """Seconds of the time budget spent, on the config's clock (0 without a time_limit);
    under DDP rank 0's reading, so every rank stops at the same step with the same rate."""
    if cfg.time_limit is None:
        return 0.0
    used = time.perf_counter() - t_start if cfg.clock == "wall" else time.process_time() - c_start
    if world > 1:
        reading = torch.tensor([used], dtype=torch.float64)
        dist.broadcast(reading, src=0)
        used = float(reading.item())
    return used


def _finish(run: Run, state: RunState, status: str, peak_memory_mb: float, test: bool = True) -> dict:
    """Final errors on the whole validation set, the whole test set (its one evaluation;
    skipped with test=False) and a training subset; predictions.npz (the test set's) and
    summary.json."""
    cfg, problem, task, out = run.cfg, run.problem, run.task, run.out
    all_val = np.arange(len(run.val_set))
    val_err = task.error(run.predict(run.val_set, all_val), run.val_set.get(all_val).target)
    train_part = Examples(run.train_source.sample(cfg.test_size, state.step))
    train_err = task.error(run.predict(train_part, np.arange(len(train_part))), train_part.get(np.arange(len(train_part))).target)
    test_err = _evaluate_test_set(run) if test else None
    reach = {}
    for level in run.levels:
        hit = next((h for h in state.history if h["smoothed_error"] <= level), None)
        reach[f"{level:g}"] = None if hit is None else hit["time"]
    summary = {
        "problem": problem.id,
        "arch": cfg.arch,
        "task": problem.task.name,
        "target_range": list(problem.target_range),
        "status": status,
        "steps": state.step,
        "examples_seen": state.step * cfg.batch_size,
        "smoothed_val_error": state.history[-1]["smoothed_error"] if state.history else None,
        "val_error": val_err,
        "test_error": test_err,
        "val_size": len(run.val_set),
        "test_size": len(run.test_set) if test else None,
        "train_error": train_err,
        "params": run.params,
        "seconds": state.elapsed,
        "cpu_seconds": state.cpu_elapsed,
        "train_seconds": state.train_seconds,
        "seconds_per_step": state.train_seconds / max(state.step, 1),
        "examples_per_second": state.step * cfg.batch_size / max(state.train_seconds, 1e-9),
        "time_to_error": reach,
        "peak_memory_mb": peak_memory_mb,
        "memory_kind": "cuda max allocated" if run.device.type == "cuda" else "process RSS",
        "device": str(run.device),
        "precision": run.precision,
        "memory_format": "channels_last" if run.layout is not torch.contiguous_format else "contiguous",
        "threads": torch.get_num_threads(),
        "heap": heap.in_force(),
        "machine": f"{machine_description()} ({cpu_features()})",
        "recipe": {k: getattr(cfg, k) for k in ("online", "augment", "schedule", "warmup", "weight_decay")},
        "paper_error": problem.paper_errors.get(arch_family(cfg.arch)),
        "version": __version__,
    }
    runs.write_summary(out, summary)
    return summary


def _evaluate_test_set(run: Run) -> float:
    """The run's one evaluation of the test set: predictions.npz and the error."""
    all_test = np.arange(len(run.test_set))
    pred, truth = run.predict(run.test_set, all_test), run.test_set.get(all_test).target
    runs.write_predictions(run.out, pred, truth)
    return run.task.error(pred, truth)


def evaluate_test(out: str | Path) -> dict:
    """Evaluate the final weights of a run trained with test=False on its test set, once:
    writes predictions.npz and the summary's test_error; returns the summary."""
    out = Path(out)
    summary = runs.finished_summary(out)
    if summary.get("test_error") is not None:
        raise UserError(f"{out}: the test set was already evaluated (test_error {summary['test_error']:g}); it is evaluated once")
    with folder_lock(out):
        run = Run(runs.load_config(out), out, resume=True)  # loads the checkpoint once, and checks it against the config
        try:
            summary.update(test_error=_evaluate_test_set(run), test_size=len(run.test_set))
        finally:
            run.train_source.close()
        runs.write_summary(out, summary)
    return summary


def _ckpt_step(path: Path) -> int:
    return load_checkpoint(path)["step"]


class _StopFlag:
    """The first Ctrl-C asks the loop to stop at the next step boundary, where the
    checkpoint is consistent; a second one interrupts at once. SIGTERM is taken the same
    way where nothing else handles it (`sidechannel train`, a comparison's worker), so that
    a run stopped by `kill`, a scheduler or a container's stop keeps its last steps; where a
    command handles it (`sidechannel.processes.interruptible`, which passes it on to this
    handler), it is left to the command, which also reports which signal stopped it."""

    def __init__(self):
        self.requested, self.signum = False, signal.SIGINT
        self._previous: dict[int, object] = {}
        if threading.current_thread() is threading.main_thread():
            self._previous[signal.SIGINT] = signal.signal(signal.SIGINT, self._handle)
            if signal.getsignal(signal.SIGTERM) == signal.SIG_DFL:
                self._previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested, self.signum = True, signum

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise UserError("tensorboard=True needs the tensorboard package: pip install tensorboard") from None
    return SummaryWriter(str(out / "tensorboard"))


PLAIN_EVERY = 30.0  # seconds, at least, between two plain progress lines of a run (a log file, not a terminal)


def progress_note(row: dict, cfg: TrainConfig, task) -> str:
    """A metrics row in a few words, for a progress line: "val 12.4%  412 CPU s of 1,800"
    (the smoothed validation error; the time on the run's clock, and its limit)."""
    cpu = cfg.time_limit is not None and cfg.clock == "cpu"
    used = f"{row['cpu_time']:,.0f} CPU s" if cpu else f"{row['time']:,.0f} s"
    limit = "" if cfg.time_limit is None else f" of {cfg.time_limit:,g}"
    return f"val {task.format(row['smoothed_error'])}  {used}{limit}"


def live_display(console, stream) -> bool:
    """Whether progress on `stream` is drawn live by rich `console`: the stream itself is a
    terminal, or the console is a notebook's. Not rich's `console.is_terminal`, which
    FORCE_COLOR (set by CI services to keep colours in their logs) makes true on a log file
    or a pipe, where a live display writes frame after frame instead of plain lines."""
    try:
        tty = stream is not None and stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        tty = False
    return tty or console.is_jupyter


class _Progress:
    """The run's progress: a rich bar (steps, loss, smoothed error, time left) where stdout
    is a terminal; elsewhere (a log file, a pipe) a plain line on stderr at an evaluation, at
    most every PLAIN_EVERY seconds, and the last one held back at the end, so that the log of
    a long run shows it going and where it stopped."""

    def __init__(self, total: int, done: int, *, enabled: bool, label: str, note: Callable[[dict], str]):
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        console = Console() if enabled else None
        self.live = console is not None and live_display(console, sys.stdout)
        self.plain = enabled and not self.live and sys.stderr is not None
        self.total, self.label, self.note = total, label, note
        self.held: str | None = None  # the last evaluation's line, not yet said
        self.said_at = -math.inf
        if not self.live:
            return
        self.bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]} err {task.fields[err]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            transient=False,
            console=console,
        )
        self.task = self.bar.add_task(label, total=total, completed=done, loss="-", err="-")
        self.bar.start()

    def update(self, step: int, row: dict | None = None) -> None:
        if self.live:
            fields = {} if row is None else {"loss": f"{row['loss']:.4g}", "err": f"{row['smoothed_error']:.4g}"}
            self.bar.update(self.task, completed=step, **fields)
        elif self.plain and row is not None:
            self.held = f"[{self.label}] {step:,}/{self.total:,} steps  loss {row['loss']:.4g}  {self.note(row)}"
            if time.monotonic() - self.said_at >= PLAIN_EVERY:
                self._say()

    def _say(self) -> None:
        print(self.held, file=sys.stderr, flush=True)
        self.held, self.said_at = None, time.monotonic()

    def close(self) -> None:
        if self.live:
            self.bar.stop()
        elif self.plain and self.held is not None:
            self._say()
        self.live = self.plain = False
