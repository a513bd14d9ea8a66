"""The output policy (sidechannel.fsio, issue 21): every command that writes refuses a
folder, FIFO or socket as a file output, a symbolic link (naming where it points), an
output that is one of its inputs or a file a run or comparison folder owns, and a path
with a trailing separator; it checks all that before any work, replaces a file with a new
file's permissions (never mkstemp's 0600), and turns a failed write into one line.

Every case runs the command in this process through the CLI's own `main` (one line on
stderr, exit status 2), under a temporary folder only; afterwards nothing was created and
the files the command was pointed at are byte-identical and keep their mode."""

from __future__ import annotations

import errno
import os
import socket
import stat
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from runners import in_process, one_line_error
from toy_problem import tiny_config  # also registers the toy problems

from sidechannel import fsio, runs
from sidechannel.data import save_batch
from sidechannel.errors import UserError
from sidechannel.problems import get_problem
from sidechannel.train import train

TOY = get_problem("toy-lookup-v1")
TINY = tiny_config(train_size=300, eval_every=2, eval_subset=20, checkpoint_every=2)


def _refused(monkeypatch, capsys, *args) -> str:
    message = one_line_error(in_process(monkeypatch, capsys, *args))
    assert "Traceback" not in message, message
    return message


def _snapshot(*paths: Path) -> dict:
    """Content and mode of files, and the kind of anything else (a link, a FIFO)."""
    shot = {}
    for p in paths:
        st = os.lstat(p)
        if stat.S_ISREG(st.st_mode):
            shot[p] = (p.read_bytes(), stat.S_IMODE(st.st_mode))
        else:
            shot[p] = (stat.S_IFMT(st.st_mode), os.readlink(p) if stat.S_ISLNK(st.st_mode) else None)
    return shot


def _tree(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _link_to_precious(link: Path, text: str) -> tuple[Path, Path]:
    """Make `link`'s folder and in it `link`, a symbolic link to a new file `precious<suffix>`
    (holding `text`) beside that folder: (file, link), what a refused write must leave as it was."""
    link.parent.mkdir()
    target = link.parent.parent / f"precious{link.suffix}"
    target.write_text(text)
    link.symlink_to(target)
    return target, link


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A finished toy run, trained on a dataset file (which the run reads, so it is an input too)."""
    root = tmp_path_factory.mktemp("policy")
    data = save_batch(root / "train.h5", TOY, TOY.generate(400, np.random.default_rng(0)))
    train(replace(TINY, data=str(data)), root / "run", progress=False)
    return root / "run"


@pytest.fixture(scope="module")
def data(run) -> Path:
    """A dataset file to predict on (not the run's own)."""
    return save_batch(run.parent / "eval.h5", TOY, TOY.generate(30, np.random.default_rng(1)))


def _work_would_start(monkeypatch):
    """Make any work a refused command must not reach fail loudly (not as a UserError)."""
    from sidechannel.deploy.predict import Predictor
    from sidechannel.experiments import plots

    def started(*args, **kwargs):
        raise AssertionError("the command started its work before checking its output")

    monkeypatch.setattr(Predictor, "from_run", classmethod(started))
    for name in ("plot_curves", "plot_maps", "plot_regression"):
        monkeypatch.setattr(plots, name, started)
    monkeypatch.setattr("sidechannel.data.load_arrays", started)
    monkeypatch.setattr("sidechannel.data.write_dataset", started)


def _writers(run: Path, data: Path, npy: Path) -> dict[str, list]:
    """Every command with a file output, as argument lists with OUT where the output goes."""
    return {
        "generate": ["generate", "toy-lookup", "--n", "5", "--workers", "1", "--no-progress", "--out", "OUT"],
        "show": ["show", "2d-block", "--n", "2", "--out", "OUT"],
        "import": ["import", "--name", "mine", "--task", "classification", "--main", npy, "--side", npy, "--target", npy, "--out", "OUT"],
        "predict": ["predict", run, "--data", data, "--out", "OUT"],
        "export": ["export", run, "--format", "torchscript", "--out", "OUT"],
        "plan --json": ["plan", run, "--json", "OUT"],
        "plan --picture": ["plan", run, "--picture", "OUT"],
        "plot curves": ["plot", "curves", run, "--out", "OUT"],
        "plot maps": ["plot", "maps", run, "--out", "OUT"],
        "plot regression": ["plot", "regression", run, "--out", "OUT"],
        "models --json": ["models", "--problem", "toy-lookup", "--json", "OUT"],
    }


def _args(template: list, out) -> list:
    return [out if a == "OUT" else a for a in template]


@pytest.fixture
def npy(tmp_path) -> Path:
    np.save(tmp_path / "a.npy", np.zeros((3, 6, 6), dtype=np.uint8))
    return tmp_path / "a.npy"


COMMANDS = list(_writers(Path("r"), Path("d"), Path("n")))


# --- not a regular file ------------------------------------------------------------------


@pytest.mark.parametrize("command", COMMANDS)
def test_a_fifo_as_a_file_output_is_refused_before_any_work(tmp_path, run, data, npy, monkeypatch, capsys, command):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    before, files = _snapshot(fifo, npy), _tree(tmp_path)
    _work_would_start(monkeypatch)
    message = _refused(monkeypatch, capsys, *_args(_writers(run, data, npy)[command], fifo))
    assert message == f"error: {fifo} exists and is not a regular file (a device, pipe or socket); refusing to replace it"
    assert _snapshot(fifo, npy) == before and _tree(tmp_path) == files


@pytest.mark.parametrize("command", ["predict", "plot curves", "models --json"])
def test_a_socket_or_a_folder_as_a_file_output_is_refused(tmp_path, run, data, npy, monkeypatch, capsys, command):
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(tmp_path / "s"))
    (tmp_path / "dir").mkdir()
    files = _tree(tmp_path)
    _work_would_start(monkeypatch)
    template = _writers(run, data, npy)[command]
    try:
        assert "is not a regular file" in _refused(monkeypatch, capsys, *_args(template, tmp_path / "s"))
        assert stat.S_ISSOCK(os.lstat(tmp_path / "s").st_mode)
    finally:
        sock.close()
    assert _refused(monkeypatch, capsys, *_args(template, tmp_path / "dir")) == f"error: {tmp_path / 'dir'} is a folder; give a file path"
    assert _tree(tmp_path) == files


# --- symbolic links ----------------------------------------------------------------------


@pytest.mark.parametrize("command", COMMANDS)
def test_a_symbolic_link_is_never_written_through(tmp_path, run, data, npy, monkeypatch, capsys, command):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    target = elsewhere / "precious.txt"
    target.write_bytes(b"keep me")
    target.chmod(0o640)
    link = tmp_path / "out.link"
    link.symlink_to(target)
    dangling = tmp_path / "dangling.link"
    dangling.symlink_to(elsewhere / "not-yet")  # following it would create a file there
    before, files = _snapshot(link, target, dangling), _tree(tmp_path)
    _work_would_start(monkeypatch)
    for path, points_to in ((link, target), (dangling, elsewhere / "not-yet")):
        message = _refused(monkeypatch, capsys, *_args(_writers(run, data, npy)[command], path))
        assert message == (
            f"error: {path} is a symbolic link to {points_to}; refusing to write through it: give the file itself, or remove the link"
        )
    assert _snapshot(link, target, dangling) == before and _tree(tmp_path) == files


def test_a_link_in_place_of_a_run_file_is_refused_before_training(tmp_path, monkeypatch):
    out = tmp_path / "run"
    watched = _link_to_precious(out / "summary.json", "{}")
    before = _snapshot(*watched)
    monkeypatch.setattr("sidechannel.train.Run", lambda *a, **k: pytest.fail("training started"))
    with pytest.raises(UserError, match=r"summary\.json is a symbolic link to .*precious\.json; refusing to write through it"):
        train(TINY, out, progress=False)
    assert _snapshot(*watched) == before
    assert _tree(out) <= {"summary.json", ".lock"}  # no config.json, metrics or checkpoint


def test_a_link_in_a_comparison_folder_is_refused_before_any_run(tmp_path, monkeypatch, capsys):
    cmp = tmp_path / "cmp"
    watched = _link_to_precious(cmp / "report.md", "mine")
    before = _snapshot(*watched)
    monkeypatch.setattr("sidechannel.experiments.compare.execute", lambda *a, **k: pytest.fail("the runs started"))
    message = _refused(monkeypatch, capsys, "compare", "toy-lookup", "--arch", "mixin", "--steps", "2", "--out", cmp, "--no-progress")
    assert "report.md is a symbolic link to" in message
    assert _snapshot(*watched) == before
    assert not (cmp / "compare.json").exists()
    # `plot report` rewrites the report of a comparison: the same link is refused there.
    (cmp / "compare.json").write_text("{}")
    assert "report.md is a symbolic link to" in _refused(monkeypatch, capsys, "plot", "report", cmp)
    assert _snapshot(*watched) == before


def test_appending_to_a_run_log_never_follows_a_link(tmp_path, monkeypatch):
    target = tmp_path / "precious"
    target.write_text("keep")
    (tmp_path / "log").symlink_to(target)
    with pytest.raises(UserError, match="is a symbolic link to"):
        fsio.append_text(tmp_path / "log", "row\n")
    # A link that appears after the check (a race) is refused by O_NOFOLLOW at the open.
    (tmp_path / "log2").symlink_to(target)
    monkeypatch.setattr(fsio, "check_file_target", Path)  # as if the link came after the check
    with pytest.raises(UserError, match="is a symbolic link to"):
        fsio.append_text(tmp_path / "log2", "row\n")
    monkeypatch.undo()
    assert target.read_text() == "keep"
    fsio.append_text(tmp_path / "new.log", "a\n")
    fsio.append_text(tmp_path / "new.log", "b\n")
    assert (tmp_path / "new.log").read_text() == "a\nb\n"


def test_a_link_that_appears_while_writing_is_refused_at_the_rename(tmp_path):
    target = tmp_path / "precious"
    target.write_bytes(b"keep")
    out = tmp_path / "out.bin"

    def write(f):
        f.write(b"new")
        out.symlink_to(target)  # another process, between the check and the rename

    with pytest.raises(UserError, match=r"out\.bin is a symbolic link to .*precious; refusing to write through it"):
        fsio.atomic_write(out, write)
    assert target.read_bytes() == b"keep" and out.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin", "precious"]  # no temporary file left


# --- outputs that are inputs, or files a run or comparison folder owns ------------------


def test_an_output_that_is_an_input_is_refused(tmp_path, run, data, npy, monkeypatch, capsys):
    own_data = Path(runs.load_config(run).data)  # the file the run was trained on
    hard = tmp_path / "hard.h5"
    os.link(data, hard)  # another name of the --data file
    watched = [data, own_data, npy]
    before, files = _snapshot(*watched), _tree(tmp_path)
    _work_would_start(monkeypatch)
    cases = [
        (["predict", run, "--data", data, "--out", data], f"error: {data} is an input of this command; write the output to another file"),
        (["predict", run, "--data", data, "--out", hard], f"error: {hard} is an input of this command (given as {data}); "),
        (["predict", run, "--data", data, "--out", own_data], f"error: {own_data} is an input of this command; "),
        (["export", run, "--format", "torchscript", "--out", own_data], f"error: {own_data} is an input of this command; "),
        (["show", "toy-lookup", "--data", data, "--out", data], f"error: {data} is an input of this command; "),
        (
            ["import", "--name", "mine", "--task", "classification", "--main", npy, "--side", npy, "--target", npy, "--out", npy],
            f"error: {npy} is an input of this command; ",
        ),
        (["plan", run, "--json", tmp_path / "p", "--picture", tmp_path / "p"], "error: --picture and --json name the same file"),
    ]
    for args, message in cases:
        assert _refused(monkeypatch, capsys, *args).startswith(message), args
    assert _snapshot(*watched) == before and _tree(tmp_path) == files


def test_a_file_a_run_or_comparison_folder_owns_is_refused(tmp_path, run, data, npy, monkeypatch, capsys):
    cmp = tmp_path / "cmp"
    cmp.mkdir()
    for name in ("compare.json", "table.json", "report.md"):
        (cmp / name).write_text(f"the comparison's {name}")
    run_files = sorted(p for p in run.iterdir() if p.is_file())
    assert {p.name for p in run_files} >= {"config.json", "checkpoint.pt", "summary.json", "metrics.jsonl", "predictions.npz"}
    before, in_run, in_cmp = _snapshot(*run_files, *cmp.iterdir()), _tree(run), _tree(cmp)
    _work_would_start(monkeypatch)
    writers = _writers(run, data, npy)
    for command, path in [
        ("predict", run / "checkpoint.pt"),
        ("predict", run / "summary.json"),
        ("export", run / "config.json"),
        ("plan --json", run / "summary.json"),
        ("plot curves", run / "metrics.jsonl"),
        ("generate", run / "predictions.npz"),
        ("generate", run / "checkpoint.prev.pt"),
        ("models --json", cmp / "table.json"),
        ("show", cmp / "report.md"),
        ("predict", cmp / "compare.json"),
    ]:
        message = _refused(monkeypatch, capsys, *_args(writers[command], path))
        folder = "run" if path.parent == run else "comparison"
        assert (
            message
            == f"error: {path} is a file of the {folder} folder {path.parent}; refusing to replace it: write the output to another file"
        )
    assert _snapshot(*run_files, *cmp.iterdir()) == before and _tree(run) == in_run and _tree(cmp) == in_cmp


def test_other_files_in_a_run_folder_may_be_written(run, data, monkeypatch, capsys):
    """The check refuses the run's own files only: predictions beside them are fine."""
    out = run / "eval_predictions.h5"
    result = in_process(monkeypatch, capsys, "predict", run, "--data", data, "--out", out)
    try:
        assert result.returncode == 0, result.stderr
        with h5py.File(out, "r") as f:
            assert f["prediction"].shape == (30,)
    finally:
        out.unlink(missing_ok=True)


def test_the_owned_names_are_the_ones_the_writers_use(run):
    """runs.RUN_FILES against what a real run folder holds and what checkpoints calls the
    previous checkpoint (spelled in runs.py, which may not import torch's checkpoints)."""
    from sidechannel.checkpoints import previous_path

    assert previous_path(Path(runs.CHECKPOINT)).name == runs.PREVIOUS_CHECKPOINT
    written = {p.name for p in run.iterdir()} - {fsio.LOCK_NAME}
    assert written <= set(runs.RUN_FILES), written - set(runs.RUN_FILES)
    assert runs.owner_of(run / "summary.json") == f"the run folder {run}"
    assert runs.owner_of(run / "plan.json") is None
    assert runs.owner_of(run.parent / "summary.json") is None  # not a run folder


# --- a trailing separator ----------------------------------------------------------------


@pytest.mark.parametrize("command", ["generate", "predict", "export", "plan --json", "plot curves", "models --json", "show"])
def test_a_path_ending_in_a_separator_names_a_folder_not_a_file(tmp_path, run, data, npy, monkeypatch, capsys, command):
    monkeypatch.chdir(tmp_path)
    _work_would_start(monkeypatch)
    message = _refused(monkeypatch, capsys, *_args(_writers(run, data, npy)[command], "zz/"))
    assert message == "error: zz/ ends in /, which names a folder; give a file path"
    assert not os.path.lexists(tmp_path / "zz")


def test_a_file_in_the_way_of_the_output_folder_is_one_line(tmp_path, run, data, monkeypatch, capsys):
    (tmp_path / "f").write_text("x")
    message = _refused(monkeypatch, capsys, "predict", run, "--data", data, "--out", tmp_path / "f" / "p.h5")
    assert message == f"error: cannot write {tmp_path / 'f' / 'p.h5'}: {tmp_path / 'f'} is not a folder"
    assert (tmp_path / "f").read_text() == "x"


# --- permissions of a replaced file -------------------------------------------------------


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_a_replaced_file_gets_a_new_files_permissions(tmp_path, monkeypatch, umask):
    old = os.umask(umask)
    try:
        with open(tmp_path / "plain", "w"):  # how the OS makes a new file here: the reference
            pass
        want = stat.S_IMODE(os.stat(tmp_path / "plain").st_mode)
        old_file = tmp_path / "replaced.txt"
        old_file.write_text("old")
        old_file.chmod(0o600)
        fsio.write_text(old_file, "new")
        fsio.write_text(tmp_path / "new.txt", "new")
        save_batch(tmp_path / "d.h5", TOY, TOY.generate(3, np.random.default_rng(0)))
        monkeypatch.setattr(fsio, "_STATUS", tmp_path / "no-proc")  # where the OS does not tell: set and reset
        fsio.write_text(tmp_path / "fallback.txt", "new")
        assert os.umask(umask) == umask  # the fallback restored it
    finally:
        os.umask(old)
    assert old_file.read_text() == "new"
    for name in ("replaced.txt", "new.txt", "d.h5", "fallback.txt"):
        assert stat.S_IMODE(os.stat(tmp_path / name).st_mode) == want == 0o666 & ~umask, name


# --- a failed write -----------------------------------------------------------------------


class _FullDisk:
    """A file whose every write fails with ENOSPC, as on a full device."""

    def __init__(self, path, mode):
        self._f = open(path, mode)

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)


@pytest.mark.parametrize("command", ["plot curves", "models --json", "show", "predict"])
def test_a_full_device_is_one_line_and_leaves_nothing(tmp_path, run, data, npy, monkeypatch, capsys, command):
    out = tmp_path / "out.file"
    monkeypatch.setattr(fsio, "open", _FullDisk, raising=False)
    message = _refused(monkeypatch, capsys, *_args(_writers(run, data, npy)[command], out))
    assert message == f"error: cannot write {out}: No space left on device (errno 28)"
    assert _tree(tmp_path) == {"a.npy"}  # no output, no temporary file


def test_folder_kind_tells_each_commands_folder_from_the_files_it_writes_first(tmp_path):
    """A hand-made folder of each kind (the files its command writes before any run ends),
    and folders of none: missing, empty, other files, a comparison's run folder."""
    from sidechannel.outputs import folder_kind

    def made(name: str, files: dict[str, str]) -> Path:
        for rel, text in files.items():
            (tmp_path / name / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / name / rel).write_text(text)
        return tmp_path / name

    expected = {
        made("run", {"config.json": "{}"}): "run",
        made("ckpt", {"checkpoint.pt": ""}): "run",
        made("cmp", {"compare.json": "{}", "a__mixin__0/config.json": "{}"}): "comparison",
        made("tune", {"tune.json": "{}"}): "tune",
        made("db", {"study.db": ""}): "tune",
        made("rec", {"plan.json": "{}", "paper/mixin/compare.json": "{}"}): "recipes",
        made("scal", {"cpu60/compare.json": '{"problem": "p-v1"}'}): "scaling",
        made("rep", {"p-v1/compare.json": '{"problem": "p-v1"}'}): "reproduction",
        made("rep2", {"table2.md": ""}): "reproduction",
        made("other", {"notes.txt": "", "x/compare.json": '{"problem": "p-v1"}'}): None,  # a comparison inside: not one's folder
        made("cpux", {"cpu/compare.json": '{"problem": "p-v1"}'}): None,
        tmp_path / "missing": None,
        made("cmp", {}) / "a__mixin__0": "run",
    }
    (tmp_path / "empty").mkdir()
    expected[tmp_path / "empty"] = None
    assert {p.name: folder_kind(p) for p in expected} == {p.name: k for p, k in expected.items()}
