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
from sidechannel.limits import MAX_STEPS, SEED_MAX  # noqa: F401  (SEED_MAX: the commands' bound on a seed)
from sidechannel.options import CLOCKS, INFERENCE_PRECISIONS, LOSSES, MEMORY_FORMATS, PRECISIONS, SCHEDULES, TARGET_TRANSFORMS, check_option  # noqa: F401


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
    target_transform: str = "linear"
    """How a regression target reaches the network: `linear` (the paper's: [0, 1] over the problem's
    target range), `sqrt` or `log` (the square root, or log(1 + 1000 u) / log(1001), of that u: for a
    heavy-tailed target, so the many small values are not squeezed next to 0); predictions are mapped
    back, and the error is in problem units either way. Classification ignores it."""
    loss: str = "mse"
    """Regression loss on the transformed target: `mse` (the paper's) or `huber` (quadratic within
    `huber_delta` of the target, linear beyond, so rare large errors pull less). Classification ignores it."""
    huber_delta: float = 0.05
    """Where `huber` turns from quadratic to linear, in the network's units (a fraction of the transformed target's [0, 1])."""
    error_levels: tuple[float, ...] = ()
    """Error levels for time-to-reach; default: the problem's task's (see `Task.default_levels`)."""
    tensorboard: bool = False
    """Also log the metrics for TensorBoard (needs the tensorboard package)."""

    def total_steps(self, epoch_size: int | None) -> int:
        if self.epochs is not None and epoch_size is not None:
            return max(1, math.ceil(self.epochs * epoch_size / self.batch_size))
        return self.steps

    def file_parts(self, n: int) -> dict[str, range]:
        """The rows of the training file (`data`, n rows) by their use, the one split the
        trainer and `evaluate`/`predict` share: in order, the training rows, then `val_size`
        validation rows, then `test_size` test rows; with a test file (`test_data`) the test
        set is that file's and the validation rows are the training file's last. Where the
        held-out rows take the whole file, "training" is empty (its stop is 0 or below),
        which the trainer refuses."""
        cut = n - self.val_size - (0 if self.test_data is not None else self.test_size)
        parts = {"training": range(0, cut), "validation": range(cut, cut + self.val_size)}
        if self.test_data is None:
            parts["test"] = range(n - self.test_size, n)
        return parts

    def validate(self) -> None:
        """Check every value before any work: each field against its row of the table in
        `sidechannel.options` (the command line's rules), then the fields together; one
        UserError naming the first bad one."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None and f.default is not None:
                raise UserError(f"{f.name} must be given (its default is {f.default!r}), got None")
            check_option(None, f.name, f.name, value)
        if not (self.online or self.data is not None):
            if self.batch_size > self.train_size:
                raise UserError(
                    f"batch_size {self.batch_size:,} is larger than the training set (train_size {self.train_size:,}): a "
                    f"mini-batch draws from it; give a batch_size of at most {self.train_size:,}, a larger train_size, or online"
                )
            if self.total_steps(self.train_size) > MAX_STEPS:
                raise UserError(
                    f"epochs {self.epochs:g} of {self.train_size:,} examples at batch_size {self.batch_size:,} are "
                    f"{self.total_steps(self.train_size):,} steps, more than {MAX_STEPS:,}; give fewer epochs"
                )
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
