"""Dataset files: contents, determinism, lazy reading, validation; the generate/show CLI."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from sidechannel import __version__
from sidechannel.cli import app
from sidechannel.data import open_dataset, save_batch, write_dataset
from sidechannel.errors import UserError
from sidechannel.problems import Batch, Problem, get_problem, list_problems

BLOCK = get_problem("2d-block-v1")


def assert_same(a: Batch, b: Batch) -> None:
    for name in ("main", "side", "target"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.fixture(scope="module")
def block_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "block.h5"
    return write_dataset(path, BLOCK, 5000, seed=3, chunk=1024, workers=1, progress=False)


# --- writing ---------------------------------------------------------------------------


def test_rows_are_the_chunk_seeds_output(block_file):
    # Chunk i of the file is generate(chunk) with child i of SeedSequence(seed).
    seeds = np.random.SeedSequence(3).spawn(5)
    sizes = [1024, 1024, 1024, 1024, 904]
    parts = [BLOCK.generate(k, np.random.default_rng(s)) for s, k in zip(seeds, sizes)]
    expected = Batch(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("main", "side", "target")))
    with open_dataset(block_file) as ds:
        assert_same(ds.load(), expected)


def test_worker_count_does_not_change_the_file(tmp_path, block_file):
    two = write_dataset(tmp_path / "two.h5", BLOCK, 5000, seed=3, chunk=1024, workers=2, progress=False)
    with open_dataset(block_file) as a, open_dataset(two) as b:
        assert_same(a.load(), b.load())


def test_seed_changes_the_file(tmp_path, block_file):
    other = write_dataset(tmp_path / "other.h5", BLOCK, 5000, seed=4, chunk=1024, workers=1, progress=False)
    with open_dataset(block_file) as a, open_dataset(other) as b:
        assert not np.array_equal(a.read(0, 100).side, b.read(0, 100).side)


def test_metadata(block_file):
    with open_dataset(block_file) as ds:
        attrs = ds.attrs
        assert attrs["problem_id"] == "2d-block-v1"
        assert json.loads(attrs["params"]) == {"num_boxes": 6, "box_size": [2, 6], "endpoints_free": True}
        assert (attrs["seed"], attrs["n"], attrs["chunk"]) == (3, 5000, 1024)
        assert attrs["package_version"] == __version__
        assert attrs["format_version"] == 1 and attrs["complete"] is True
        assert len(ds) == 5000 and ds.problem == BLOCK


def test_parameters_survive_the_round_trip(tmp_path):
    problem = get_problem("col2d-v", num_disks=(1, 3), radius=(2.0, 4.0), walls=False)
    path = write_dataset(tmp_path / "v.h5", problem, 50, seed=0, workers=1, progress=False)
    with open_dataset(path, "col2d-v-v1") as ds:
        assert ds.problem == problem
        assert ds.load().target.dtype == np.float32


def test_grids_are_stored_compactly(block_file):
    # 400 grid bytes + 16 side bytes + 8 target bytes raw; bit-packing and gzip.
    assert os.path.getsize(block_file) / 5000 < 60


def test_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    path = tmp_path / "d.h5"
    write_dataset(path, BLOCK, 100, seed=0, workers=1, progress=False)
    before = path.read_bytes()
    calls = []

    def fail_on_second_chunk(self, n, rng):
        calls.append(n)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return original(self, n, rng)

    original = type(BLOCK).generate
    monkeypatch.setattr(type(BLOCK), "generate", fail_on_second_chunk)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(path, BLOCK, 3000, seed=1, chunk=1000, workers=1, progress=False)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5"]  # no temporary file left


def test_bad_arguments_are_user_errors(tmp_path):
    for kwargs in (dict(n=0, seed=0), dict(n=10, seed=-1), dict(n=10, seed=0, workers=0)):
        with pytest.raises(UserError):
            write_dataset(tmp_path / "x.h5", BLOCK, progress=False, **kwargs)
    with pytest.raises(UserError, match="is a folder"):
        write_dataset(tmp_path, BLOCK, 10, 0, progress=False)
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="cannot write"):
        write_dataset(tmp_path / "file" / "x.h5", BLOCK, 10, 0, progress=False)


# --- reading ---------------------------------------------------------------------------


def test_read_and_read_indices(block_file):
    with open_dataset(block_file) as ds:
        everything = ds.load()
        assert_same(ds.read(1000, 1100), Batch(*(getattr(everything, k)[1000:1100] for k in ("main", "side", "target"))))
        idx = np.array([4999, 3, 3, 2048, 0, 1500])
        picked = ds.read_indices(idx)
        assert_same(picked, Batch(everything.main[idx], everything.side[idx], everything.target[idx]))
        assert len(ds.read(4990, 6000)) == 10
        with pytest.raises(IndexError):
            ds.read_indices([5000])


def test_iter_batches_shuffles_blocks_and_rows_and_visits_each_row_once(block_file):
    with open_dataset(block_file) as ds:
        everything = ds.load()
        # Small blocks, two to a buffer, so that rows carry over between buffers.
        shuffle = dict(block_rows=500, buffer_bytes=2 * 500 * (400 + 16 + 8))
        batches = list(ds.iter_batches(300, np.random.default_rng(0), **shuffle))
        assert [len(b) for b in batches] == [300] * 16 + [200]
        seen = np.concatenate([b.side for b in batches])
        order = np.lexsort(seen.T)
        np.testing.assert_array_equal(seen[order], everything.side[np.lexsort(everything.side.T)])
        # The first batch mixes rows from several places, in no particular order.
        rows = np.array([np.flatnonzero((everything.side == s).all(1))[0] for s in batches[0].side])
        assert len(np.unique(rows // 500)) == 2 and not (np.diff(rows) > 0).all()
        again = list(ds.iter_batches(300, np.random.default_rng(0), **shuffle))
        assert all(np.array_equal(a.side, b.side) for a, b in zip(batches, again))
        other = next(ds.iter_batches(300, np.random.default_rng(1), **shuffle))
        assert not np.array_equal(other.side, batches[0].side)


def test_iter_batches_in_order_and_drop_last(block_file):
    with open_dataset(block_file) as ds:
        everything = ds.load()
        batches = list(ds.iter_batches(1200, shuffle=False, drop_last=True))
        assert [len(b) for b in batches] == [1200] * 4
        np.testing.assert_array_equal(np.concatenate([b.side for b in batches]), everything.side[:4800])


def test_an_open_file_pickles_by_path(block_file):
    # What a multi-process data loader does: each worker reopens the file.
    import pickle

    with open_dataset(block_file) as ds:
        copy = pickle.loads(pickle.dumps(ds))
        assert_same(copy.read(10, 20), ds.read(10, 20))
        copy.close()


def test_save_batch_round_trip(tmp_path):
    problem = get_problem("3d-block-v1")
    batch = problem.generate(20, np.random.default_rng(0))
    path = save_batch(tmp_path / "own.h5", problem, batch, seed=5)
    with open_dataset(path, "3d-block") as ds:
        assert_same(ds.load(), batch)
        assert ds.attrs["seed"] == 5


# --- bring your own data, and what goes wrong ------------------------------------------


def own_file(path: Path, *, main=None, side=None, target=None, attrs=None, drop=()) -> Path:
    """A hand-written 2D Block file in the plain (not bit-packed) layout."""
    batch = BLOCK.generate(10, np.random.default_rng(0))
    arrays = {
        "main": batch.main if main is None else main,
        "side": batch.side if side is None else side,
        "target": batch.target if target is None else target,
    }
    with h5py.File(path, "w") as f:
        for name, array in arrays.items():
            if name not in drop:
                f[name] = array
        f.attrs.update({"format_version": 1, "problem_id": "2d-block-v1", "complete": True, **(attrs or {})})
    return path


def test_own_plain_layout_reads(tmp_path):
    batch = BLOCK.generate(10, np.random.default_rng(0))
    with open_dataset(own_file(tmp_path / "own.h5"), "2d-block") as ds:
        assert_same(ds.load(), batch)
        assert ds.problem == BLOCK  # no params attribute: the defaults


def error_of(path, problem_id=None) -> str:
    with pytest.raises(UserError) as info:
        open_dataset(path, problem_id).load()
    message = str(info.value)
    assert "\n" not in message
    return message


def test_errors_on_shapes_dtypes_and_datasets(tmp_path):
    n = 10
    assert error_of(own_file(tmp_path / "a.h5", main=np.zeros((n, 30, 30), np.uint8))) == (
        f"{tmp_path / 'a.h5'}: main has shape (10, 30, 30), expected (10, 20, 20) for 2d-block-v1"
    )
    assert error_of(own_file(tmp_path / "b.h5", side=np.zeros((n, 4)))) == (
        f"{tmp_path / 'b.h5'}: side has dtype float64, expected float32 for 2d-block-v1"
    )
    assert error_of(own_file(tmp_path / "c.h5", target=np.zeros(n, np.float32))) == (
        f"{tmp_path / 'c.h5'}: target has dtype float32, expected int64 for 2d-block-v1"
    )
    assert error_of(own_file(tmp_path / "d.h5", side=np.zeros((n - 1, 4), np.float32))) == (
        f"{tmp_path / 'd.h5'}: side has shape (9, 4), expected (10, 4) for 2d-block-v1"
    )
    assert error_of(own_file(tmp_path / "e.h5", drop=("side",))) == (
        f"{tmp_path / 'e.h5'}: no dataset 'side'; a 2d-block-v1 file holds main (n, 20, 20) uint8, side (n, 4) float32, target (n,) int64"
    )
    assert "metadata says n = 11" in error_of(own_file(tmp_path / "f.h5", attrs={"n": 11}))


def test_errors_on_metadata(tmp_path, block_file):
    assert error_of(block_file, "col2d-f") == f"{block_file} holds problem 2d-block-v1, not col2d-f"
    assert "unknown problem 'nope'" in error_of(block_file, "nope")
    assert "unknown problem 'gone-v3'" in error_of(own_file(tmp_path / "a.h5", attrs={"problem_id": "gone-v3"}))
    assert "incomplete file" in error_of(own_file(tmp_path / "b.h5", attrs={"complete": False}))
    assert "no parameter radius" in error_of(own_file(tmp_path / "c.h5", attrs={"params": '{"radius": 3}'}))
    assert "not valid JSON" in error_of(own_file(tmp_path / "d.h5", attrs={"params": "{oops"}))
    assert "newer than this sidechannel" in error_of(own_file(tmp_path / "e.h5", attrs={"format_version": 9}))
    with h5py.File(tmp_path / "f.h5", "w") as f:
        f["main"] = np.zeros(3)
    assert "not a sidechannel dataset" in error_of(tmp_path / "f.h5")
    assert error_of(tmp_path / "missing.h5") == f"{tmp_path / 'missing.h5'}: no such file"


def test_errors_on_truncated_and_corrupted_files(tmp_path, block_file):
    size = os.path.getsize(block_file)
    for keep in (size // 2, 100, 0):
        cut = shutil.copy(block_file, tmp_path / f"cut{keep}.h5")
        os.truncate(cut, keep)
        assert "not a readable HDF5 file" in error_of(cut)
    bad = shutil.copy(block_file, tmp_path / "bad.h5")
    with h5py.File(bad) as f:
        offset = f["main"].id.get_chunk_info(1).byte_offset
    with open(bad, "r+b") as f:  # scribble inside the second grid chunk
        f.seek(offset + 40)
        f.write(b"\xff" * 16)
    with open_dataset(bad) as ds:
        ds.read(0, 100)  # the first chunk is intact
        with pytest.raises(UserError, match="the file is corrupted"):
            ds.read(0, len(ds))


# --- command line ------------------------------------------------------------------------


def test_cli_generate_and_show(tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli.h5"
    result = runner.invoke(
        app,
        [
            "generate",
            "2d-indep",
            "--n",
            "700",
            "--seed",
            "2",
            "--out",
            str(out),
            "--workers",
            "1",
            "--param",
            "density=0.1",
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "wrote 700 examples of 2d-indep-v1" in result.output
    with open_dataset(out) as ds:
        assert ds.problem == get_problem("2d-indep", density=0.1) and ds.attrs["seed"] == 2
        expected = get_problem("2d-indep", density=0.1).generate(700, np.random.default_rng(np.random.SeedSequence(2).spawn(1)[0]))
        assert_same(ds.load(), expected)
    png = tmp_path / "pic.png"
    result = runner.invoke(app, ["show", "col2d-f", "--n", "2", "--out", str(png)])
    assert result.exit_code == 0, result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = runner.invoke(app, ["show", "2d-indep", "--n", "2", "--data", str(out), "--out", str(png)])
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize(
    "args, message",
    [
        (["generate", "nope", "--n", "5", "--out", "x.h5"], "error: unknown problem 'nope'; known problems: "),
        (
            ["generate", "2d-block", "--n", "5", "--out", "x.h5", "--param", "num_boxes=lots"],
            "error: parameter num_boxes takes a value of type int like 6, got 'lots'",
        ),
        (["show", "2d-block", "--data", "missing.h5"], "error: missing.h5: no such file"),
    ],
)
def test_cli_user_errors_are_one_line(tmp_path, args, message):
    bin_dir = Path(sys.executable).parent
    result = subprocess.run([str(bin_dir / "sidechannel"), *args], cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.startswith(message) and result.stderr.count("\n") == 1, result.stderr
    assert not (tmp_path / "x.h5").exists()


# Named variants draw with their parent's code.
@pytest.mark.parametrize("pid", [pid for pid in list_problems() if not get_problem(pid).variant_of])
def test_every_problem_draws_its_label(pid, private_col_arm_cache):
    from matplotlib.figure import Figure

    problem = get_problem(pid)
    if type(problem).draw is Problem.draw:
        pytest.skip(f"{pid} has no picture")
    batch = problem.generate(40, np.random.default_rng(0))
    rows = [0] if problem.task == "regression" else [int(np.argmax(batch.target == c)) for c in (0, 1)]
    titles = []
    for i in rows:
        ax = Figure().add_subplot(**problem.axes_kwargs())
        problem.draw(ax, batch, i)
        titles.append(ax.get_title())
    if problem.task == "classification":
        assert set(batch.target[rows]) == {0, 1} and titles[0] != titles[1] and all(titles)  # the label shows
    else:
        t = batch.target[0]
        assert str(int(t)) in titles[0] or f"{t:.1f}" in titles[0], titles[0]
