"""Faults a user or the machine can cause (issue 10): output paths, full and read-only
disks, two writers on one folder, orphaned workers, rotted or hostile checkpoints, bad
values in a user's dataset, arguments out of range, and the TrainConfig options."""

from __future__ import annotations

import dataclasses
import errno
import os
import re
import signal
import stat
import subprocess
import sys
import textwrap
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import h5py
import numpy as np
import pytest
import torch
import typer
from cli_batch import run_many
from runners import alive, children, fresh_env, in_process, one_line_error, start_process, wait_until
from toy_problem import tiny_config  # also registers the toy problems
from typer.testing import CliRunner

from sidechannel import checkpoints, fsio
from sidechannel.cli import app
from sidechannel.cli.config_options import config_parameters, with_parameters
from sidechannel.config import TrainConfig
from sidechannel.data import open_dataset, save_batch, write_dataset
from sidechannel.errors import UserError
from sidechannel.problems import get_problem
from sidechannel.runs import load_checkpoint
from sidechannel.train import train

BLOCK = get_problem("2d-block-v1")
TOY = tiny_config(train_size=600, val_size=2_000, test_size=100, batch_size=32, steps=20, eval_every=10, smooth=2, checkpoint_every=10)


# --- output paths ----------------------------------------------------------------------


def test_a_device_or_folder_is_never_replaced(tmp_path):
    with pytest.raises(UserError, match=r"^/dev/null exists and is not a regular file .*refusing to replace it$"):
        write_dataset("/dev/null", BLOCK, 10, 0, workers=1, progress=False)
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(UserError, match="is not a regular file"):
        write_dataset(fifo, BLOCK, 10, 0, workers=1, progress=False)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    with pytest.raises(UserError, match="is a folder; give a file path"):
        write_dataset(tmp_path, BLOCK, 10, 0, workers=1, progress=False)
    # A run folder that is a file, and a checkpoint path that is a folder.
    (tmp_path / "file").write_text("keep")
    with pytest.raises(UserError, match="exists and is not a folder"):
        train(TOY, tmp_path / "file", progress=False)
    assert (tmp_path / "file").read_text() == "keep"
    with pytest.raises(UserError, match="is a folder"):
        checkpoints.save(tmp_path, {"model": {}})


def test_a_symlink_output_is_refused_not_written_through(tmp_path):
    # Issue 21: following the link replaced a file elsewhere (and gave it mode 0600).
    (tmp_path / "real.h5").write_text("old")
    (tmp_path / "link.h5").symlink_to(tmp_path / "real.h5")
    with pytest.raises(UserError, match=r"link\.h5 is a symbolic link to .*real\.h5; refusing to write through it"):
        write_dataset(tmp_path / "link.h5", BLOCK, 10, 0, workers=1, progress=False)
    assert (tmp_path / "link.h5").is_symlink() and (tmp_path / "real.h5").read_text() == "old"


_FULL_DISK = textwrap.dedent(
    """
    import resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), int(sys.argv[1])))
    sys.argv = ["sidechannel", *sys.argv[2:]]
    from sidechannel.cli import main
    main()
    """
)


@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_full_disk_is_one_line_and_keeps_the_old_file(tmp_path, workers):
    """RLIMIT_FSIZE makes every write past 300 kB fail as on a full disk (EFBIG rather
    than ENOSPC, no root needed). h5py used to segfault here."""
    out = tmp_path / "d.h5"
    out.write_bytes(b"the old file")
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            _FULL_DISK,
            "300000",
            "generate",
            "2d-block",
            "--n",
            "100000",
            "--out",
            str(out),
            "--workers",
            workers,
            "--chunk",
            "4096",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        env=fresh_env(),
    )
    assert one_line_error(result) == f"error: cannot write {out}: File too large (errno 27)"
    assert out.read_bytes() == b"the old file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5"]  # no temporary file left


class _FailingFile:
    """A file whose writes fail with `code` once `budget` bytes are written."""

    def __init__(self, path, mode, code, budget):
        self._f, self.code, self.budget = open(path, mode), code, budget

    def write(self, data):
        self.budget -= len(memoryview(data).cast("B"))
        if self.budget < 0:
            raise OSError(self.code, os.strerror(self.code))
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_no_space_while_writing_a_checkpoint_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    checkpoints.save(path, {"model": {"w": torch.ones(3)}, "step": 1})
    before = path.read_bytes()
    monkeypatch.setattr(fsio, "open", lambda p, mode: _FailingFile(p, mode, errno.ENOSPC, 1000), raising=False)
    with pytest.raises(UserError) as err:
        checkpoints.save(path, {"model": {"w": torch.zeros(10_000)}, "step": 2})
    assert str(err.value) == f"cannot write {path}: No space left on device (errno 28)"
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.prev.pt", "checkpoint.pt"]


def test_a_read_only_folder_is_one_line(tmp_path, monkeypatch):
    # Tests run as root, where chmod does not stop writes: a read-only mount is
    # simulated by the OS error itself at the temporary file's creation...
    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(fsio.tempfile, "mkstemp", read_only)
    with pytest.raises(UserError, match=r"^cannot write .*d\.h5: Read-only file system \(errno 30\)$"):
        write_dataset(tmp_path / "d.h5", BLOCK, 10, 0, workers=1, progress=False)
    monkeypatch.undo()
    assert not list(tmp_path.iterdir())
    # ... and for real by sysfs, which refuses new files even to root.
    if Path("/sys/kernel").is_dir() and _sysfs_refuses():
        with pytest.raises(
            UserError, match=r"^cannot write /sys/kernel/d\.h5: (Permission denied \(errno 13\)|Read-only file system \(errno 30\))$"
        ):
            write_dataset("/sys/kernel/d.h5", BLOCK, 10, 0, workers=1, progress=False)


def _sysfs_refuses() -> bool:
    try:
        fd = os.open("/sys/kernel/.sidechannel-probe", os.O_CREAT | os.O_WRONLY)
    except OSError:
        return True
    os.close(fd)
    os.unlink("/sys/kernel/.sidechannel-probe")
    return False


# --- one writer per folder ---------------------------------------------------------------

_HOLD = textwrap.dedent(
    """
    import sys, time
    from sidechannel.fsio import folder_lock
    with folder_lock(sys.argv[1]):
        print("locked", flush=True)
        time.sleep(600)
    """
)


def test_a_second_writer_is_refused_until_the_first_dies(tmp_path, monkeypatch, capsys):
    """The lock holder is another process; the writers run in this one (in_process)."""
    run = tmp_path / "run"
    monkeypatch.chdir(tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(run)], stdout=subprocess.PIPE, text=True, env=fresh_env())
    try:
        assert holder.stdout.readline() == "locked\n"
        args = [
            "train",
            "--problem",
            "2d-block",
            "--train-size",
            "300",
            "--test-size",
            "50",
            "--steps",
            "4",
            "--eval-every",
            "2",
            "--eval-subset",
            "20",
            "--device",
            "cpu",
            "--no-progress",
            "--out",
            str(run),
        ]
        message = one_line_error(in_process(monkeypatch, capsys, *args))
        assert message == (
            f"error: {run} is in use by process {holder.pid} (it holds the lock {run / '.lock'}); "
            "wait for it to finish or choose another run folder"
        )
        assert not (run / "metrics.jsonl").exists()
        comparison = one_line_error(in_process(monkeypatch, capsys, "compare", "2d-block", "--out", run, "--steps", "2", "--no-progress"))
        assert f"is in use by process {holder.pid} " in comparison and "comparison folder" in comparison
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    result = in_process(monkeypatch, capsys, *args)  # the kernel dropped the dead holder's lock
    assert result.returncode == 0, result.stderr[-2000:]
    assert (run / "summary.json").exists()


def test_a_refused_run_leaves_no_folder(tmp_path):
    with pytest.raises(UserError, match="unknown problem"):
        train(replace(TOY, problem="nope"), tmp_path / "new" / "run", progress=False)
    assert not (tmp_path / "new").exists()


# --- workers die with their parent ------------------------------------------------------


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_generate_workers_die_with_their_parent(tmp_path):
    args = ["generate", "2d-block", "--n", "100000000", "--out", tmp_path / "d.h5", "--workers", "2", "--no-progress"]
    parent = start_process(*args, stderr=subprocess.DEVNULL)
    workers: list[int] = []

    def started() -> bool:
        workers[:] = children(parent.pid)
        return len(workers) >= 2 or parent.poll() is not None

    wait_until(started, 120)  # bounded: up to 2 minutes for torch and numba to import on a busy machine
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    assert len(workers) == 2, workers
    wait_until(lambda: not any(alive(w) for w in workers), 30)  # without the fix they ran on for more than 20 minutes
    left = [w for w in workers if alive(w)]
    for w in left:
        os.kill(w, signal.SIGKILL)
    assert not left


# --- checkpoint integrity ----------------------------------------------------------------


def _flip_inside(path: Path, pattern: bytes) -> None:
    data = bytearray(path.read_bytes())
    at = data.find(pattern)
    assert at >= 0, "tensor bytes not found in the file"
    data[at + len(pattern) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def test_rotted_tensor_bytes_are_refused_naming_the_last_good_checkpoint(tmp_path):
    path = tmp_path / "checkpoint.pt"
    weight = torch.full((64,), 1.2345)
    checkpoints.save(path, {"model": {"w": weight}, "step": 1})
    checkpoints.save(path, {"model": {"w": weight * 2}, "step": 2})
    _flip_inside(path, (weight * 2).numpy().tobytes())
    assert torch.load(path, weights_only=True)["model"]["w"].ne(weight * 2).any()  # torch alone loads it silently
    with pytest.raises(UserError) as err:
        load_checkpoint(path)
    prev = tmp_path / "checkpoint.prev.pt"
    assert str(err.value) == (
        f"{path} is corrupted: its sha256 checksum does not match its contents; "
        f"the last good checkpoint is {prev} (step 1): copy it over checkpoint.pt to resume from there"
    )
    torch.testing.assert_close(load_checkpoint(prev)["model"]["w"], weight)
    _flip_inside(prev, weight.numpy().tobytes())
    with pytest.raises(UserError, match=r"does not match its contents; the earlier one, .*checkpoint.prev.pt, is damaged too$"):
        load_checkpoint(path)


def test_a_resumed_run_refuses_a_rotted_checkpoint(tmp_path):
    run = tmp_path / "run"
    train(TOY, run, progress=False)
    state = load_checkpoint(run / "checkpoint.pt")
    _flip_inside(run / "checkpoint.pt", state["model"]["head.fc.0.weight"].numpy().tobytes())
    with pytest.raises(UserError, match=r"checkpoint.pt is corrupted: .*the last good checkpoint is .*checkpoint.prev.pt \(step 20\)"):
        train(replace(TOY, steps=30), run, resume=True, progress=False)


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {_Evil.marker}",))


def test_a_malicious_pickle_is_one_line_and_never_runs(tmp_path):
    _Evil.marker = tmp_path / "pwned"
    path = tmp_path / "checkpoint.pt"
    torch.save({"model": _Evil()}, path)
    with pytest.raises(UserError) as err:
        load_checkpoint(path)
    assert "\n" not in str(err.value)
    assert str(err.value).startswith(f"{path} holds objects other than tensors and plain data; refused without running any of it")
    assert not _Evil.marker.exists()


def test_the_digest_sees_every_byte_and_no_order():
    a = {
        "model": {"x": torch.arange(6.0).reshape(2, 3), "y": torch.zeros(2, dtype=torch.bfloat16)},
        "step": 3,
        "extra": [1.5, None, (2, "a")],
    }
    b = {
        "step": 3,
        "extra": [1.5, None, (2, "a")],
        "model": {"y": torch.zeros(2, dtype=torch.bfloat16), "x": torch.arange(6.0).reshape(2, 3)},
    }
    assert checkpoints.state_digest(a) == checkpoints.state_digest(b)
    for change in (
        lambda s: s["model"]["x"].view(-1)[4].add_(1e-6),
        lambda s: s.update(step=4),
        lambda s: s["model"].update(x=s["model"]["x"].reshape(3, 2)),
        lambda s: s["model"].update(x=s["model"]["x"].double()),
        lambda s: s.update(extra=[1.5, None, [2, "a"]]),
    ):
        c = {"model": {k: v.clone() for k, v in a["model"].items()}, "step": 3, "extra": [1.5, None, (2, "a")]}
        change(c)
        assert checkpoints.state_digest(c) != checkpoints.state_digest(a)


# --- a user's dataset file ---------------------------------------------------------------


def _toy_file(tmp_path: Path, name: str, problem_id: str = "toy-lookup-v1") -> Path:
    p = get_problem(problem_id)
    return save_batch(tmp_path / name, p, p.generate(700, np.random.default_rng(0)))


@pytest.mark.parametrize(
    "problem_id, dataset, row, value, message",
    [
        ("toy-lookup-v1", "target", 650, 2, "target of row 650 is 2, not one of the classes 0..1 of toy-lookup-v1"),
        ("toy-lookup-v1", "target", 3, -1, "target of row 3 is -1, not one of the classes 0..1 of toy-lookup-v1"),
        ("toy-distance-v1", "target", 7, 12.5, "target of row 7 is 12.5, not in toy-distance-v1's target range [0, 12]"),
        ("toy-distance-v1", "target", 8, np.nan, "target of row 8 is nan, not in toy-distance-v1's target range [0, 12]"),
        ("toy-lookup-v1", "side", 9, np.inf, "side channel of row 9 is not finite"),
    ],
)
def test_bad_values_in_a_dataset_file_are_refused_before_training(tmp_path, problem_id, dataset, row, value, message):
    path = _toy_file(tmp_path, "d.h5", problem_id)
    with h5py.File(path, "r+") as f:
        if dataset == "side":
            f["side"][row, 0] = value
        else:
            f["target"][row] = value
    with pytest.raises(UserError, match="^" + re.escape(f"{path}: {message}")):
        train(replace(TOY, problem=problem_id, data=str(path), test_size=100), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_grid_values_other_than_0_and_1_are_refused(tmp_path):
    p = get_problem("toy-lookup-v1")
    batch = p.generate(300, np.random.default_rng(0))
    path = tmp_path / "plain.h5"
    with h5py.File(path, "w") as f:  # the documented unpacked layout
        main = batch.main.copy()
        main[123, 2, 4] = 7
        f["main"], f["side"], f["target"] = main, batch.side, batch.target
        f.attrs.update(format_version=1, problem_id=p.id, complete=True)
    with pytest.raises(UserError, match=f"^{path}: grid of row 123 has a cell value 7; grids hold 0"):
        open_dataset(path, validate=True)
    # small blocks: the scan is chunked and still finds it
    with pytest.raises(UserError, match="row 123"):
        open_dataset(path).validate(block_rows=16)
    good = _toy_file(tmp_path, "good.h5")
    open_dataset(good, validate=True).close()


def test_generated_data_that_cannot_fit_in_memory_is_refused_up_front(tmp_path):
    with pytest.raises(
        UserError, match=r"^train_size \+ val_size \+ test_size: 1,000,000,007,000 examples of 2d-block-v1 need .* GiB in memory"
    ):
        train(TrainConfig(train_size=10**12, device="cpu"), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    with pytest.raises(UserError, match=r"^generator chunks in flight .*use a smaller chunk or fewer workers$"):
        write_dataset(tmp_path / "d.h5", get_problem("3d-block"), 10**8, 0, chunk=10**6, workers=64, progress=False)
    with pytest.raises(UserError, match=r"^cannot write .*d\.h5: it needs up to .* MB and .* has .* MB free$"):
        write_dataset(tmp_path / "d.h5", BLOCK, 10**13, 0, chunk=2**20, workers=1, progress=False)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "pid, params, message",
    [
        ("2d-block", {"num_boxes": 10**9}, "num_boxes must be in [0, 1000], got 1000000000"),
        ("3d-block", {"num_boxes": 1001}, "num_boxes must be in [0, 1000], got 1001"),
        ("col2d-f", {"num_disks": (1, 10**6)}, "num_disks must be (min, max) integers with 1 <= min <= max <= 1000, got (1, 1000000)"),
        ("col2d-v", {"num_disks": (0, 5000)}, "num_disks must be (min, max) integers with 0 <= min <= max <= 1000, got (0, 5000)"),
        ("simulation", {"num_triangles": 5000}, "num_triangles must be in [0, 1000], got 5000"),
        ("simulation", {"max_events": 10**9}, "max_events must be in [1, 1000000], got 1000000000"),
        ("col-arm", {"num_cylinders": (1, 1000)}, "num_cylinders must be (min, max) with 0 <= min <= max <= 100, got (1, 1000)"),
    ],
)
def test_generator_parameters_are_bounded(pid, params, message):
    with pytest.raises(UserError) as err:
        get_problem(pid, **params)
    assert str(err.value) == message


# --- arguments of generate, show, models -------------------------------------------------


OUT_OF_RANGE = [
    (["generate", "2d-block", "--n", "0", "--out", "x.h5"], "error: --n must be a whole number >= 1 and <= 1,000,000,000,000, got 0"),
    (
        ["generate", "2d-block", "--n", "5", "--out", "x.h5", "--seed", "-1"],
        "error: --seed must be a whole number >= 0 and <= 2**63 - 1, got -1",
    ),
    (
        ["generate", "2d-block", "--n", "5", "--out", "x.h5", "--workers", "0"],
        "error: --workers must be a whole number >= 1 and <= 256, got 0",
    ),
    (
        ["generate", "2d-block", "--n", "5", "--out", "x.h5", "--chunk", "0"],
        "error: --chunk must be a whole number >= 1 and <= 1,048,576, got 0",
    ),
    (
        ["generate", "2d-block", "--n", "5", "--out", "/dev/null"],
        "error: /dev/null exists and is not a regular file (a device, pipe or socket); refusing to replace it",
    ),
    (
        ["generate", "2d-block", "--n", "5", "--out", "x.h5", "--param", "num_boxes=5000"],
        "error: num_boxes must be in [0, 1000], got 5000",
    ),
    (["show", "2d-block", "--n", "0"], "error: --n must be a whole number >= 1 and <= 64, got 0"),
    (["show", "2d-block", "--n", "65"], "error: --n must be a whole number >= 1 and <= 64, got 65"),
    (["show", "2d-block", "--seed", "-3"], "error: --seed must be a whole number >= 0 and <= 2**63 - 1, got -3"),
    (
        ["show", "2d-block", "--out", "/dev/null"],
        "error: /dev/null exists and is not a regular file (a device, pipe or socket); refusing to replace it",
    ),
    (["models", "--main", "20x20", "--side", "0", "--spec", "F10"], "error: --side must be a whole number >= 1 and <= 65,536, got 0"),
    (["models", "--problem", "2d-block", "--out-dim", "0"], "error: --out-dim must be a whole number >= 1 and <= 65,536, got 0"),
    # issue 29: these were tracebacks, an allocation of 87 TiB, or accepted
    (["plot", "maps", "run", "--n", "0"], "error: --n must be a whole number >= 1 and <= 64, got 0"),
    (["plot", "maps", "run", "--n", "-2"], "error: --n must be a whole number >= 1 and <= 64, got -2"),
    (["plot", "maps", "run", "--n", "1000000000000"], "error: --n must be a whole number >= 1 and <= 64, got 1000000000000"),
    (["plot", "maps", "run", "--seed", "-1"], "error: --seed must be a whole number >= 0 and <= 2**63 - 1, got -1"),
    (["train", "--problem", "2d-block", "--lr", "1e300"], "error: --lr must be a finite number > 0 and <= 10, got 1e+300"),
    (["train", "--problem", "2d-block", "--epochs", "1e300"], "error: --epochs must be a finite number > 0 and <= 1,000,000, got 1e+300"),
    (
        ["train", "--problem", "2d-block", "--error-levels", "2"],
        "error: error_levels 2 is above 1: a classification problem's error level is an error rate from 0 to 1 (0.1 is 10%)",
    ),
    (
        ["train", "--problem", "2d-block", "--batch-size", "200", "--train-size", "100"],
        "error: batch_size 200 is larger than the training set (train_size 100): a mini-batch draws from it; "
        "give a batch_size of at most 100, a larger train_size, or online",
    ),
    (
        ["tune", "--problem", "2d-block", "--trials", "1000000000000"],
        "error: --trials must be a whole number >= 1 and <= 1,000,000, got 1000000000000",
    ),
    (["tune", "--problem", "2d-block", "--trials", "2", "--study", ""], "error: --study must not be empty, got ''"),
    (
        ["models", "--problem", "2d-block", "--json", "/dev/null"],
        "error: /dev/null exists and is not a regular file (a device, pipe or socket); refusing to replace it",
    ),
]


@pytest.fixture(scope="module")
def out_of_range_results(tmp_path_factory):
    """Every OUT_OF_RANGE case in one fresh process (cli_batch), each in an empty folder of its own."""
    root = tmp_path_factory.mktemp("out_of_range")
    cases = [(args, root / f"case{i}") for i, (args, _) in enumerate(OUT_OF_RANGE)]
    for _, folder in cases:
        folder.mkdir()
    return {tuple(args): (result, folder) for (args, folder), result in zip(cases, run_many(cases, env=fresh_env()))}


@pytest.mark.xdist_group("out_of_range_results")  # one worker runs the batch, not each worker its own copy
@pytest.mark.parametrize("args, message", OUT_OF_RANGE)
def test_arguments_out_of_range_are_one_line_before_any_file(out_of_range_results, args, message):
    result, folder = out_of_range_results[tuple(args)]
    assert one_line_error(result) == message
    assert not list(folder.iterdir())


# --- TrainConfig -> options ---------------------------------------------------------------


def test_train_help_lists_every_field_with_its_docstring():
    from sidechannel.cli.config_options import field_docs

    result = CliRunner().invoke(app, ["train", "--help"], terminal_width=400, env={"COLUMNS": "400"})
    assert result.exit_code == 0
    text = " ".join(result.output.replace("│", " ").split())
    docs = field_docs(TrainConfig)
    assert set(docs) == {f.name for f in dataclasses.fields(TrainConfig)}
    for f in dataclasses.fields(TrainConfig):
        flag = "--param" if f.name == "problem_params" else "--" + f.name.replace("_", "-")
        assert flag in text, flag
        assert docs[f.name] and docs[f.name][:40] in text, f.name


@dataclass
class _NewConfig:
    """A config with field kinds the trainer's may grow."""

    precision: Literal["fp32", "bf16"] = "fp32"
    """Arithmetic precision."""
    online: bool = False
    """Draw fresh examples every step."""
    warmup: int = 0
    """Warm-up steps of the schedule."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    schedule: str | None = None
    """Learning-rate schedule,
    spread over two lines."""
    levels: tuple[float, ...] = ()
    """Error levels."""
    params: dict = dataclasses.field(default_factory=dict)
    """key=value, repeatable."""


def test_a_new_field_becomes_an_option_with_no_code():
    seen = {}

    def command(**fields):
        seen.update(fields)

    sub = typer.Typer()
    sub.command()(with_parameters(command, config_parameters(_NewConfig, rename={"params": "param"})))
    runner = CliRunner()
    result = runner.invoke(
        sub,
        [
            "--precision",
            "bf16",
            "--online",
            "--warmup",
            "5",
            "--weight-decay",
            "0.1",
            "--schedule",
            "cosine",
            "--levels",
            "0.1",
            "--levels",
            "0.2",
            "--param",
            "a=1",
            "--param",
            "b=2",
        ],
    )
    assert result.exit_code == 0, result.output
    assert seen == {
        "precision": "bf16",
        "online": True,
        "warmup": 5,
        "weight_decay": 0.1,
        "schedule": "cosine",
        "levels": [0.1, 0.2],
        "params": ["a=1", "b=2"],
    }
    assert runner.invoke(sub, ["--precision", "fp8"]).exit_code == 2
    text = " ".join(runner.invoke(sub, ["--help"], terminal_width=300).output.replace("│", " ").split())
    assert "Learning-rate schedule, spread over two lines." in text and "AdamW weight decay." in text
