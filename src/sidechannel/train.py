"""Training and evaluation as in the paper (Sections III-F and V-A).

Mini-batch Adam on a problem's examples; every `eval_every` steps the error on a random
subset of a held-out test pool, smoothed by a moving average whose window is much
shorter than the run; at the end the error on the whole test set and on an equal-size
subset of the training set (the overfitting gap).

Everything random is a pure function of (seed, step): the data order of step t, the
eval subset of step t, the model initialization. A run can therefore stop at any
checkpoint and resume to exactly the weights of an uninterrupted run (on the CPU).

A run folder holds:
    config.json     the TrainConfig
    metrics.jsonl   one line per evaluation
    checkpoint.pt   model, optimizer, step and config (tensors and plain data only)
    summary.json    final errors and measured costs, written when the run ends
    predictions.npz the full test set's targets and predictions
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from sidechannel import __version__, checkpoints
from sidechannel.errors import UserError
from sidechannel.fsio import atomic_write, folder_lock
from sidechannel.problems import Batch, Problem, get_problem


@dataclass
class TrainConfig:
    """One training run. Saved as config.json and inside every checkpoint."""

    problem: str = "2d-block-v1"
    """Problem id (see `sidechannel problems`); the latest version if given without one."""
    arch: str = "mixin"
    """Architecture with options, e.g. `activation:hidden=1000`."""
    spec: str | None = None
    """Layer spec in the paper's notation; default: the problem's Table I network."""
    data: str | None = None
    """Training dataset file; default: generate `train_size` examples from the seed."""
    test_data: str | None = None
    """Test dataset file; default: the last `test_size` rows of `data`, or generated."""
    train_size: int = 100_000
    """Examples in the training set when generating."""
    test_size: int = 5_000
    """Examples in the held-out test pool."""
    problem_params: dict[str, Any] = field(default_factory=dict)
    """Generator parameters of the problem, when generating (key=value, repeatable)."""
    batch_size: int = 100
    """Mini-batch size (the paper: 5 to 200)."""
    lr: float = 1e-3
    """Adam learning rate."""
    steps: int = 2_000
    """Budget in optimizer steps."""
    epochs: float | None = None
    """Budget in passes over the training set; overrides `steps` when given."""
    time_limit: float | None = None
    """Budget in seconds of training; the run stops at whichever budget comes first."""
    eval_every: int = 50
    """Steps between evaluations on a test subset."""
    eval_subset: int = 500
    """Test examples drawn at random for each evaluation (Section V-A)."""
    smooth: int = 10
    """Evaluations in the moving average of the test error."""
    checkpoint_every: int = 500
    """Steps between checkpoints (one is always written at the end)."""
    seed: int = 0
    """Seeds data generation, data order, evaluation subsets and initialization."""
    device: str = "auto"
    """`auto` (CUDA, then MPS, then CPU), or a torch device such as `cpu`, `cuda:1`."""
    error_levels: tuple[float, ...] = ()
    """Error levels for time-to-reach; default: the problem's (see `default_levels`)."""
    tensorboard: bool = False
    """Also log the metrics for TensorBoard (needs the tensorboard package)."""

    def total_steps(self, train_len: int) -> int:
        if self.epochs is not None:
            return max(1, math.ceil(self.epochs * train_len / self.batch_size))
        return self.steps


def pick_device(name: str) -> torch.device:
    if name != "auto":
        try:
            return torch.device(name)
        except RuntimeError as err:
            raise UserError(f"unknown device {name!r}: {err}") from None
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def default_levels(problem: Problem) -> tuple[float, ...]:
    """Error levels for time-to-reach: error rates, or fractions of the target range."""
    if problem.task == "classification":
        return (0.3, 0.2, 0.1, 0.05)
    lo, hi = problem.target_range
    return tuple((hi - lo) * f for f in (0.2, 0.1, 0.05))


# --------------------------------------------------------------------------- data


class Examples:
    """A set of examples readable by index: an in-memory Batch or a dataset file."""

    def __init__(self, source: Any, rows: np.ndarray | None = None):
        self.source = source
        self.rows = np.arange(len(source)) if rows is None else rows

    def __len__(self) -> int:
        return len(self.rows)

    def get(self, idx: np.ndarray) -> Batch:
        rows = self.rows[idx]
        if isinstance(self.source, Batch):
            return Batch(self.source.main[rows], self.source.side[rows], self.source.target[rows])
        order = np.argsort(rows)  # h5py reads increasing indices
        batch = self.source.read_indices(rows[order])
        back = np.argsort(order)
        return Batch(batch.main[back], batch.side[back], batch.target[back])


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *key]))


def load_examples(cfg: TrainConfig, problem: Problem) -> tuple[Examples, Examples]:
    """The training set and the test pool named by the config."""
    if cfg.data is None:
        if cfg.test_data is not None:
            raise UserError("test_data given without data; give both files or neither")
        from sidechannel.data import check_memory

        check_memory(problem, cfg.train_size + cfg.test_size, "train_size + test_size")
        # Separate streams so the test pool does not depend on the train size.
        train = problem.generate(cfg.train_size, _rng(cfg.seed, 1))
        test = problem.generate(cfg.test_size, _rng(cfg.seed, 2))
        return Examples(train), Examples(test)
    from sidechannel.data import open_dataset

    train_file = open_dataset(cfg.data, problem.id, validate=True)  # every value checked before training
    if cfg.test_data is not None:
        return Examples(train_file), Examples(open_dataset(cfg.test_data, problem.id, validate=True))
    n = len(train_file)
    if n <= cfg.test_size:
        raise UserError(f"{cfg.data} holds {n} examples, not more than test_size={cfg.test_size}")
    return Examples(train_file, np.arange(n - cfg.test_size)), Examples(train_file, np.arange(n - cfg.test_size, n))


class Normalizer:
    """Problem units <-> network units: occupancy as 0/1 floats, side channel to
    [-1, 1] by the problem's side range, regression targets to [0, 1] by its range."""

    def __init__(self, problem: Problem, device: torch.device):
        low, high = (np.asarray(v, dtype=np.float32) for v in problem.side_range())
        self.side_low = torch.as_tensor(low, device=device)
        self.side_scale = torch.as_tensor(2.0 / np.maximum(high - low, 1e-12), device=device)
        self.regression = problem.task == "regression"
        self.t_low, t_high = problem.target_range
        self.t_scale = t_high - self.t_low
        self.device = device

    def inputs(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        main = torch.as_tensor(batch.main, device=self.device).unsqueeze(1).float()  # (B, 1, *grid)
        side = torch.as_tensor(batch.side, device=self.device)
        return main, (side - self.side_low) * self.side_scale - 1

    def target(self, batch: Batch) -> torch.Tensor:
        t = torch.as_tensor(batch.target, device=self.device)
        return ((t.float() - self.t_low) / self.t_scale).unsqueeze(1) if self.regression else t.long()

    def prediction(self, out: torch.Tensor) -> torch.Tensor:
        """Network output -> prediction in problem units (class index or value)."""
        return out[:, 0] * self.t_scale + self.t_low if self.regression else out.argmax(1)


def loss_fn(task: str):
    """The paper's losses: softmax cross-entropy, or mean squared error."""
    return torch.nn.CrossEntropyLoss() if task == "classification" else torch.nn.MSELoss()


def error(task: str, pred: np.ndarray, target: np.ndarray) -> float:
    """Error rate (classification) or RMSE in problem units (regression)."""
    if task == "classification":
        return float(np.mean(pred != target))
    return float(np.sqrt(np.mean((pred.astype(np.float64) - target) ** 2)))


@torch.no_grad()
def predict(model, examples: Examples, idx: np.ndarray, norm: Normalizer, batch_size: int = 500) -> np.ndarray:
    model.eval()
    preds = []
    for start in range(0, len(idx), batch_size):
        main, side = norm.inputs(examples.get(idx[start : start + batch_size]))
        preds.append(norm.prediction(model(main, side)).cpu().numpy())
    model.train()
    return np.concatenate(preds) if preds else np.zeros(0)


def evaluate(model, examples: Examples, idx: np.ndarray, norm: Normalizer, task: str) -> float:
    return error(task, predict(model, examples, idx, norm), examples.get(idx).target)


# --------------------------------------------------------------------------- files


def _atomic_write(path: Path, write) -> None:
    """Replace `path` by what `write(f)` writes into a file object, safely
    (sidechannel.fsio.atomic_write: no partial file, a full disk is one line)."""
    atomic_write(path, write)


def save_checkpoint(path: Path, cfg: TrainConfig, step: int, model, opt, extra: dict) -> None:
    """Write the checkpoint with its checksum; the one it replaces is kept as
    checkpoint.prev.pt (sidechannel.checkpoints)."""
    state = {
        "format": 2,
        "config": asdict(cfg),
        "step": step,
        "model": model.state_dict(),
        "optim": opt.state_dict(),
        "extra": extra,
        "version": __version__,
    }
    checkpoints.save(path, state)


def load_checkpoint(path: Path) -> dict:
    """Load without executing code (weights_only) and verify the checksum; a bad file
    is a one-line UserError naming the last good alternative, if any."""
    return checkpoints.load(path)


def config_from_dict(data: dict) -> TrainConfig:
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"unknown config keys {', '.join(unknown)}")
    data = dict(data)
    if "error_levels" in data:
        data["error_levels"] = tuple(data["error_levels"])
    return TrainConfig(**data)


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


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def batch_indices(seed: int, step: int, n: int, batch_size: int) -> np.ndarray:
    """Indices of step `step`'s mini-batch: epoch-wise permutations, a pure function of
    (seed, step), so a resumed run sees the same batches."""
    per_epoch = max(1, n // batch_size)
    epoch, pos = divmod(step, per_epoch)
    perm = _rng(seed, 3, epoch).permutation(n)
    return perm[pos * batch_size : (pos + 1) * batch_size]


def train(cfg: TrainConfig, out: str | Path, *, resume: bool = False, progress: bool = True) -> dict:
    """Run `cfg`, writing the run folder `out`; returns the summary.

    Under torchrun (WORLD_SIZE > 1) the process group is initialized here and each rank
    trains on its share of every global mini-batch; rank 0 writes the files and holds
    the run folder's lock (one writer per folder; a second process is refused)."""
    out = Path(out)
    own_group = False
    if int(os.environ.get("WORLD_SIZE", 1)) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        own_group = True
    finished = False
    try:
        with folder_lock(out) if _dist_info()[0] == 0 else contextlib.nullcontext():
            summary = _train(cfg, out, resume=resume, progress=progress)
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


def _train(cfg: TrainConfig, out: Path, *, resume: bool, progress: bool) -> dict:
    from sidechannel.models import build_model

    rank, world = _dist_info()
    problem = get_problem(cfg.problem, **cfg.problem_params)
    cfg = dataclasses.replace(cfg, problem=problem.id, spec=cfg.spec or problem.spec)
    if cfg.batch_size % world:
        raise UserError(f"batch_size={cfg.batch_size} does not split over {world} processes")
    device = pick_device(cfg.device)
    ckpt_path = out / "checkpoint.pt"
    state = None
    if resume:
        state = load_checkpoint(ckpt_path)
        saved = config_from_dict(state["config"])
        if asdict(saved) != asdict(cfg):
            diff = [k for k in asdict(cfg) if asdict(cfg)[k] != asdict(saved)[k]]
            raise UserError(f"cannot resume {out}: its checkpoint is of another config (differs in {', '.join(diff)})")
    elif rank == 0 and ckpt_path.exists():
        raise UserError(f"{out} already holds a run; pass --resume to continue it or choose another folder")

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=cfg.spec)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step, history, clock = 0, [], {"elapsed": 0.0, "train_seconds": 0.0}
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        step, history, clock = state["step"], state["extra"]["history"], state["extra"]["clock"]
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    train_set, test_set = load_examples(cfg, problem)
    norm = Normalizer(problem, device)
    criterion = loss_fn(problem.task)
    total = cfg.total_steps(len(train_set))
    levels = cfg.error_levels or default_levels(problem)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
        _truncate_log(out / "metrics.jsonl", step)
    params = sum(p.numel() for p in model.parameters())
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    peak_rss = _rss_mb()
    board = _tensorboard(out) if cfg.tensorboard and rank == 0 else None
    bar = _Progress(total, step, enabled=progress and rank == 0, label=f"{problem.id} {cfg.arch}")
    losses: list[float] = []
    t_start = time.perf_counter() - clock["elapsed"]
    status = "done"
    stop = _StopFlag()
    try:
        while step < total:
            if stop.requested:
                bar.close()
                clock["elapsed"] = time.perf_counter() - t_start
                if rank == 0:
                    save_checkpoint(ckpt_path, cfg, step, model, opt, {"history": history, "clock": clock})
                raise UserError(f"interrupted at step {step}; checkpoint saved, continue with: sidechannel train ... --out {out} --resume")
            if _out_of_time(cfg, t_start, world):
                status = "time limit"
                break
            t_step = time.perf_counter()
            idx = batch_indices(cfg.seed, step, len(train_set), cfg.batch_size)[rank::world]
            batch = train_set.get(idx)
            main, side = norm.inputs(batch)
            loss = criterion(net(main, side), norm.target(batch))
            if not torch.isfinite(loss):
                bar.close()
                last = f"its last good checkpoint (step {_ckpt_step(ckpt_path)}) is kept in {ckpt_path}" if ckpt_path.exists() else "no checkpoint was written yet"
                raise TrainingDiverged(f"loss became {loss.item()} at step {step} of {cfg.arch} on {problem.id}; {last}. Try a smaller --lr.")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            losses.append(loss.item())
            clock["train_seconds"] += time.perf_counter() - t_step
            if rank == 0 and (step % cfg.eval_every == 0 or step == total):
                sub = _rng(cfg.seed, 4, step).choice(len(test_set), min(cfg.eval_subset, len(test_set)), replace=False)
                err = evaluate(model, test_set, sub, norm, problem.task)
                recent = [h["test_error"] for h in history[-(cfg.smooth - 1) :]] + [err] if cfg.smooth > 1 else [err]
                peak_rss = max(peak_rss, _rss_mb())
                row = {
                    "step": step,
                    "examples": step * cfg.batch_size,
                    "time": time.perf_counter() - t_start,
                    "loss": float(np.mean(losses)),
                    "test_error": err,
                    "smoothed_error": float(np.mean(recent)),
                }
                losses = []
                history.append(row)
                with open(out / "metrics.jsonl", "a") as f:
                    f.write(json.dumps(row) + "\n")
                if board is not None:
                    for key in ("loss", "test_error", "smoothed_error"):
                        board.add_scalar(key, row[key], step)
                bar.update(step, row)
            else:
                bar.update(step)
            if rank == 0 and step % cfg.checkpoint_every == 0:
                clock["elapsed"] = time.perf_counter() - t_start
                save_checkpoint(ckpt_path, cfg, step, model, opt, {"history": history, "clock": clock})
        bar.close()
    finally:
        stop.restore()
    if board is not None:
        board.close()
    if rank != 0:
        return {}
    clock["elapsed"] = time.perf_counter() - t_start
    save_checkpoint(ckpt_path, cfg, step, model, opt, {"history": history, "clock": clock})
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else max(peak_rss, _rss_mb())
    return _finish(cfg, out, model, problem, train_set, test_set, norm, history, step, clock, params, levels, device, peak, status)


def _out_of_time(cfg: TrainConfig, t_start: float, world: int) -> bool:
    """Whether the time budget is spent; under DDP rank 0 decides for every rank."""
    if cfg.time_limit is None:
        return False
    flag = torch.tensor([float(time.perf_counter() - t_start >= cfg.time_limit)])
    if world > 1:
        dist.broadcast(flag, src=0)
    return bool(flag.item())


def _finish(cfg, out, model, problem, train_set, test_set, norm, history, step, clock, params, levels, device, peak, status) -> dict:
    all_test = np.arange(len(test_set))
    pred = predict(model, test_set, all_test, norm)
    truth = test_set.get(all_test).target
    sub = _rng(cfg.seed, 5).choice(len(train_set), min(len(test_set), len(train_set)), replace=False)
    train_err = evaluate(model, train_set, sub, norm, problem.task)
    np.savez_compressed(out / "predictions.npz", prediction=pred, target=truth)
    reach = {}
    for level in levels:
        hit = next((h for h in history if h["smoothed_error"] <= level), None)
        reach[f"{level:g}"] = None if hit is None else hit["time"]
    summary = {
        "problem": problem.id,
        "arch": cfg.arch,
        "task": problem.task,
        "target_range": list(problem.target_range),
        "status": status,
        "steps": step,
        "examples_seen": step * cfg.batch_size,
        "smoothed_test_error": history[-1]["smoothed_error"] if history else None,
        "test_error": error(problem.task, pred, truth),
        "train_error": train_err,
        "params": params,
        "seconds": clock["elapsed"],
        "train_seconds": clock["train_seconds"],
        "seconds_per_step": clock["train_seconds"] / max(step, 1),
        "examples_per_second": step * cfg.batch_size / max(clock["train_seconds"], 1e-9),
        "time_to_error": reach,
        "peak_memory_mb": peak,
        "memory_kind": "cuda max allocated" if device.type == "cuda" else "process RSS",
        "device": str(device),
        "paper_error": problem.paper_errors.get(cfg.arch.partition(":")[0]),
        "version": __version__,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def load_run(run_dir: str | Path, device: str = "cpu"):
    """Rebuild a finished or checkpointed run: (model in eval mode, problem, config, normalizer)."""
    from sidechannel.models import build_model

    state = load_checkpoint(Path(run_dir) / "checkpoint.pt")
    cfg = config_from_dict(state["config"])
    problem = get_problem(cfg.problem, **cfg.problem_params)
    model = build_model(cfg.arch, main_shape=problem.main_shape, side_dim=problem.side_dim, out_dim=problem.out_dim, spec=cfg.spec)
    model.load_state_dict(state["model"])
    dev = torch.device(device)
    return model.to(dev).eval(), problem, cfg, Normalizer(problem, dev)


def _ckpt_step(path: Path) -> int:
    return load_checkpoint(path)["step"]


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines past `step`: a resumed run rewrites them exactly."""
    if not path.exists():
        return
    rows = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
    path.write_text("".join(r + "\n" for r in rows))


class _StopFlag:
    """The first Ctrl-C asks the loop to stop at the next step boundary, where the
    checkpoint is consistent; a second one interrupts at once."""

    def __init__(self):
        import signal
        import threading

        self.requested = False
        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise UserError("tensorboard=True needs the tensorboard package: pip install tensorboard") from None
    return SummaryWriter(str(out / "tensorboard"))


class _Progress:
    """A rich progress bar: steps, loss, smoothed error, time left."""

    def __init__(self, total: int, done: int, *, enabled: bool, label: str):
        self.enabled = enabled
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        self.bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]} err {task.fields[err]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            transient=False,
        )
        self.task = self.bar.add_task(label, total=total, completed=done, loss="-", err="-")
        self.bar.start()

    def update(self, step: int, row: dict | None = None) -> None:
        if not self.enabled:
            return
        fields = {} if row is None else {"loss": f"{row['loss']:.4g}", "err": f"{row['smoothed_error']:.4g}"}
        self.bar.update(self.task, completed=step, **fields)

    def close(self) -> None:
        if self.enabled:
            self.bar.stop()
            self.enabled = False
