"""A training run's settings (paper Section III-F's training recipe and Section V-A's
measurements, and the extensions beyond them): one `TrainConfig` dataclass whose every
field has a one-line docstring (the command line is generated from them), and its checks. Saved as a run's config.json and inside every checkpoint.

Plain data, imported by the command line to generate its options without loading torch."""

from __future__ import annotations

import dataclasses
import math
import shlex
from dataclasses import dataclass, field
from typing import Any

from sidechannel.errors import UserError

SEED_MAX = 2**63 - 1  # torch.manual_seed and numpy SeedSequence both take it

PRECISIONS = ("auto", "fp32", "bf16", "fp16")  # sidechannel.precision says what each means
MEMORY_FORMATS = ("auto", "channels_last", "contiguous")
# The precisions a trained model predicts in (sidechannel.deploy.predict; export and plan go through it).
INFERENCE_PRECISIONS = ("fp32", "bf16")
SCHEDULES = ("constant", "cosine", "cosine-time")
CLOCKS = ("wall", "cpu")


@dataclass
class TrainConfig:
    """One training run. Saved as config.json and inside every checkpoint."""

    problem: str = "2d-block-v1"
    """Problem id (see `sidechannel problems`); the latest version if given without one."""
    arch: str = "mixin"
    """Architecture with options, e.g. `activation:hidden=1000`."""
    spec: str | None = None
    """Layer spec in the paper's notation, or the name of one of the problem's networks (`efficient`); default: the problem's Table I network. A run saves the layer string."""
    data: str | None = None
    """Training dataset file; default: generate `train_size` examples from the seed."""
    test_data: str | None = None
    """Test dataset file; default: the last `test_size` rows of `data`, or generated."""
    train_size: int = 100_000
    """Examples in the training set when generating (unused with `online`)."""
    val_size: int = 2_000
    """Examples in the validation set (its own stream, or the `data` rows before the test rows): the curve, time-to-error and every choice read it."""
    test_size: int = 5_000
    """Examples in the held-out test set, evaluated once, on the final weights."""
    problem_params: dict[str, Any] = field(default_factory=dict)
    """Generator parameters of the problem, when generating (key=value, repeatable)."""
    batch_size: int = 100
    """Mini-batch size (the paper: 5 to 200)."""
    lr: float = 1e-3
    """Adam learning rate (the peak rate under a schedule)."""
    steps: int = 2_000
    """Budget in optimizer steps."""
    epochs: float | None = None
    """Budget in passes over the training set; overrides `steps` when given."""
    time_limit: float | None = None
    """Budget in seconds of training; the run stops at whichever budget comes first."""
    clock: str = "wall"
    """What `time_limit` counts: `wall` seconds, or `cpu` seconds of this process (all its threads; independent of other load)."""
    eval_every: int = 50
    """Steps between evaluations on `eval_subset` random validation examples."""
    eval_subset: int = 500
    """Validation examples drawn at random for each evaluation (Section V-A's test subset)."""
    smooth: int = 10
    """Evaluations in the moving average of the validation error."""
    checkpoint_every: int = 500
    """Steps between checkpoints (one is always written at the end)."""
    seed: int = 0
    """Seeds data generation, data order, evaluation subsets and initialization."""
    device: str = "auto"
    """`auto` (CUDA, then MPS, then CPU), or a torch device such as `cpu`, `cuda:1`."""
    precision: str = "auto"
    """`auto` (bf16 where the device computes it natively, else fp32), `fp32`, `bf16`, or `fp16` (CUDA only)."""
    memory_format: str = "auto"
    """Layout of the conv stages: `auto` (the measured faster one), `channels_last` or `contiguous`."""
    online: bool = False
    """Draw fresh training examples from the generator every step instead of a fixed training set."""
    augment: bool = False
    """Apply a random symmetry of the problem (rotation, mirror) to each training example."""
    schedule: str = "constant"
    """Learning-rate schedule: `constant` (the paper's), `cosine` (decay to 0 over the step budget) or
    `cosine-time` (decay to 0 over whichever budget runs out first: its progress is the larger of
    the steps done and the `time_limit` used on `clock`, so a run the clock stops ends annealed)."""
    warmup: int = 0
    """Steps of linear learning-rate warm-up from 0 (any schedule)."""
    weight_decay: float = 0.0
    """Decoupled weight decay (AdamW); 0 keeps the paper's Adam."""
    error_levels: tuple[float, ...] = ()
    """Error levels for time-to-reach; default: the problem's task's (see `Task.default_levels`)."""
    tensorboard: bool = False
    """Also log the metrics for TensorBoard (needs the tensorboard package)."""

    def total_steps(self, epoch_size: int | None) -> int:
        if self.epochs is not None and epoch_size is not None:
            return max(1, math.ceil(self.epochs * epoch_size / self.batch_size))
        return self.steps

    def validate(self) -> None:
        """Check every value on its own (before any work): one UserError naming the first bad one."""
        positive_ints = (
            "train_size",
            "val_size",
            "test_size",
            "batch_size",
            "steps",
            "eval_every",
            "eval_subset",
            "smooth",
            "checkpoint_every",
        )
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise UserError(f"{name} must be a whole number >= 1, got {value!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed <= SEED_MAX:
            raise UserError(f"seed must be a whole number >= 0 and <= 2**63 - 1, got {self.seed!r}")
        if not isinstance(self.warmup, int) or isinstance(self.warmup, bool) or self.warmup < 0:
            raise UserError(f"warmup must be a whole number of steps >= 0, got {self.warmup!r}")
        for name, value, low in (("lr", self.lr, 0.0), ("epochs", self.epochs, 0.0), ("time_limit", self.time_limit, 0.0)):
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > low):
                raise UserError(f"{name} must be a finite number > 0, got {value!r}")
        if not (isinstance(self.weight_decay, (int, float)) and math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise UserError(f"weight_decay must be a finite number >= 0, got {self.weight_decay!r}")
        if any(not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) for v in self.error_levels):
            raise UserError(f"error_levels must be finite numbers >= 0, got {list(self.error_levels)}")
        for name, allowed in (("precision", PRECISIONS), ("memory_format", MEMORY_FORMATS), ("schedule", SCHEDULES), ("clock", CLOCKS)):
            if getattr(self, name) not in allowed:
                raise UserError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if self.schedule == "cosine-time" and self.time_limit is None:
            raise UserError("schedule cosine-time decays over the time budget; give a time_limit too")
        if self.online and (self.data is not None or self.test_data is not None):
            raise UserError(
                "online draws fresh examples from the problem's generator; it cannot be combined with a dataset file (--data/--test-data)"
            )
        if self.online and self.epochs is not None:
            raise UserError("epochs counts passes over a fixed training set; an online run has none: give steps instead")
        if self.test_data is not None and self.data is None:
            raise UserError("test_data given without data; give both files or neither")


def config_from_dict(data: dict) -> TrainConfig:
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UserError(f"unknown config keys {', '.join(unknown)}")
    data = dict(data)
    if "error_levels" in data:
        data["error_levels"] = tuple(data["error_levels"])
    return TrainConfig(**data)


def train_command(cfg: TrainConfig) -> str:
    """The `sidechannel train` line that trains `cfg` (the fields that differ from the defaults)."""
    default = TrainConfig()
    parts = ["sidechannel train"]
    for f in dataclasses.fields(TrainConfig):
        value, base = getattr(cfg, f.name), getattr(default, f.name)
        if f.name == "device" or (value == base and f.name not in ("problem", "arch")):
            continue
        flag = "--" + ("param" if f.name == "problem_params" else f.name).replace("_", "-")
        if isinstance(value, bool):
            parts.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, dict):
            parts += [f"{flag} {k}={v}" for k, v in value.items()]
        elif isinstance(value, (tuple, list)):
            parts += [f"{flag} {v}" for v in value]
        else:
            parts.append(f"{flag} {shlex.quote(str(value))}")
    return " ".join(parts)
