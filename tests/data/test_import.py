"""The user's own data and code: `sidechannel import`, training and comparing on the file it
writes, and plugins (problems and architectures from another package's entry points)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
from runners import in_process

import sidechannel.experiments.compare as compare_module
from sidechannel.data import open_dataset, resolve_problem
from sidechannel.errors import UserError
from sidechannel.models import build_model, default_spec, list_models
from sidechannel.models.spec import resolve_spec
from sidechannel.problems.imported import ImportedProblem

SRC = Path(__file__).resolve().parents[2] / "src"


def toy_arrays(n: int, seed: int = 0, shape=(8, 8)):
    """Grids of density p ~ U(0.2, 0.8), side (threshold t, unused u), label: fuller than t."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0.2, 0.8, (n,) + (1,) * len(shape))
    main = rng.random((n, *shape)) < p  # bool
    side = np.stack([rng.uniform(0.2, 0.8, n), rng.uniform(-3, 5, n)], 1)  # float64
    target = (main.reshape(n, -1).mean(1) > side[:, 0]).astype(np.int32)
    return main, side, target


def save(folder: Path, main, side, target) -> list[str]:
    for name, a in (("main", main), ("side", side), ("target", target)):
        np.save(folder / f"{name}.npy", a)
    return ["--main", str(folder / "main.npy"), "--side", str(folder / "side.npy"), "--target", str(folder / "target.npy")]


def import_ok(monkeypatch, capsys, *args) -> None:
    """`sidechannel import ARGS`, which must succeed."""
    code, _, err = in_process(monkeypatch, capsys, "import", *args)
    assert code == 0, err


# --- import ----------------------------------------------------------------------------


def test_import_writes_the_arrays_and_measures_what_is_not_declared(tmp_path, monkeypatch, capsys):
    main, side, target = toy_arrays(300)
    out = tmp_path / "toy.h5"
    code, stdout, err = in_process(
        monkeypatch, capsys, "import", *save(tmp_path, main, side, target), "--task", "classification", "--name", "toy", "--out", str(out)
    )
    assert code == 0, err
    assert "wrote 300 examples of toy" in stdout and "measured from the data: side_range, num_classes" in stdout
    with open_dataset(out) as ds:
        batch = ds.load()
        p = ds.problem
    np.testing.assert_array_equal(batch.main, main.astype(np.uint8))
    np.testing.assert_array_equal(batch.side, side.astype(np.float32))
    np.testing.assert_array_equal(batch.target, target)
    assert batch.target.dtype == np.int64
    assert isinstance(p, ImportedProblem) and p.id == "toy" and p.grid_shape == (8, 8) and p.side_dim == 2
    assert p.num_classes == 2 and p.out_dim == 2 and p.main_shape == (1, 8, 8)
    np.testing.assert_allclose(p.side_range()[0], side.astype(np.float32).min(0))
    np.testing.assert_allclose(p.side_range()[1], side.astype(np.float32).max(0))
    assert p.spec == default_spec((8, 8)) and p.measured == ("side_range", "num_classes")


def test_declared_ranges_3d_int_grids_and_npz(tmp_path, monkeypatch, capsys):
    rng = np.random.default_rng(1)
    main = rng.integers(0, 2, (40, 6, 7, 5)).astype(np.int16)
    side = rng.uniform(0, 10, (40, 3))
    target = rng.uniform(-1, 4, 40)
    npz = tmp_path / "all.npz"
    np.savez(npz, main=main, side=side, target=target)
    out = tmp_path / "r.h5"
    declared = "--task regression --name arm.v2 --target-range -2,5 --side-range 0,10 --spec C2/4-F8".split()
    import_ok(monkeypatch, capsys, "--npz", npz, *declared, "--out", out)
    with open_dataset(out) as ds:
        p, batch = ds.problem, ds.load()
        described = json.loads(ds.attrs["problem"])
    np.testing.assert_array_equal(batch.main, main.astype(np.uint8))
    np.testing.assert_array_equal(batch.target, target.astype(np.float32))
    assert p.grid_shape == (6, 7, 5) and p.task == "regression" and p.target_range == (-2.0, 5.0)
    assert p.side_low == (0.0,) * 3 and p.side_high == (10.0,) * 3 and p.measured == () and p.spec == "C2/4-F8"
    assert described["kind"] == "imported" and described["grid_shape"] == [6, 7, 5] and described["measured"] == []
    # One --side-range per entry, in order, and a measured regression range.
    out2 = tmp_path / "r2.h5"
    ranges = "--task regression --name arm2 --side-range 0,10 --side-range -1,11 --side-range 0,20".split()
    import_ok(monkeypatch, capsys, "--npz", npz, *ranges, "--out", out2)
    with open_dataset(out2) as ds:
        assert ds.problem.side_low == (0.0, -1.0, 0.0) and ds.problem.side_high == (10.0, 11.0, 20.0)
        lo, hi = ds.problem.target_range
        assert (lo, hi) == (float(target.astype(np.float32).min()), float(target.astype(np.float32).max()))
        assert ds.problem.measured == ("target_range",)


def _bad(kind: str, folder: Path) -> tuple[list[str], str]:
    """Arguments of one bad import, and the message it must give."""
    main, side, target = toy_arrays(20)
    extra = ["--task", "classification"]
    message = {
        "lengths": "main has 20 rows, side 19, target 20; every array needs one row per example",
        "not01": "main is not 0/1: row 3 holds 2",
        "float grid": "main is float64; grids are 0/1 of an integer or bool dtype",
        "nan side": "side holds nan at row 5; side values must be finite",
        "inf target": "target holds inf at row 7; targets must be finite",
        "fraction label": "target[2] = 0.5 is not an integer",
        "negative label": "target[4] = -1 is negative",
        "label range": "target[6] = 2 is out of range for --classes 2 (labels 0 to 1)",
        "target range": "target[9] = 7 is outside the declared --target-range [0, 5]",
        "side range": "side[1, 0] = 3 is outside the declared --side-range [0, 1]",
        "empty": "target is empty (shape (0,)); every array needs one row per example",
        "collision": "name '2d-block' is taken by the registered problem 2d-block-v1; choose another --name",
        "bad name": "name 'my robot' must start with a letter or digit",
        "npz keys": "has no array target; it holds main, side",
        "npz as npy": "is an .npz archive; give it with --npz",
        "npy as npz": "is a single .npy array; give it with --main, --side or --target",
    }[kind]
    name = {"collision": "2d-block", "bad name": "my robot"}.get(kind, "mine")
    main = main.astype(np.uint8)
    if kind == "lengths":
        side = side[:-1]
    elif kind == "not01":
        main[3, 1, 1] = 2
    elif kind == "float grid":
        main = main.astype(np.float64)
    elif kind == "nan side":
        side[5, 1] = np.nan
    elif kind == "inf target":
        target = target.astype(np.float64)
        target[7] = np.inf
        extra = ["--task", "regression"]
    elif kind == "fraction label":
        target = target.astype(np.float32)
        target[2] = 0.5
    elif kind == "negative label":
        target[4] = -1
    elif kind == "label range":
        target[6] = 2
        extra += ["--classes", "2"]
    elif kind == "target range":
        target = np.linspace(0, 5, 20)
        target[9] = 7
        extra = ["--task", "regression", "--target-range", "0,5"]
    elif kind == "side range":
        side[1, 0] = 3
        extra += ["--side-range", "0,1", "--side-range", "-3,5"]
    elif kind == "empty":
        target = target[:0]
    if kind == "npz keys":
        np.savez(folder / "a.npz", main=main, side=side)
        return ["--npz", str(folder / "a.npz"), *extra, "--name", name], message
    args = save(folder, main, side, target)
    if kind == "npz as npy":
        np.savez(folder / "a.npz", main=main, side=side, target=target)
        args[1] = str(folder / "a.npz")
    elif kind == "npy as npz":
        args = ["--npz", args[1]]
    return [*args, *extra, "--name", name], message


@pytest.mark.parametrize(
    "kind",
    [
        "lengths",
        "not01",
        "float grid",
        "nan side",
        "inf target",
        "fraction label",
        "negative label",
        "label range",
        "target range",
        "side range",
        "empty",
        "collision",
        "bad name",
        "npz keys",
        "npz as npy",
        "npy as npz",
    ],
)
def test_bad_input_is_one_line_exit_2_and_no_file(tmp_path, monkeypatch, capsys, kind):
    args, message = _bad(kind, tmp_path)
    out = tmp_path / "sub" / "out.h5"
    code, _, err = in_process(monkeypatch, capsys, "import", *args, "--out", str(out))
    assert code == 2
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not out.parent.exists()  # nothing written, not even the folder


@pytest.mark.parametrize(
    "shape, fix",
    [
        ((20, 1, 8, 8), "give main[:, 0], grids of shape (n, 8, 8)"),  # torch's (B, 1, h, w)
        ((20, 8, 8, 1), "give main[..., 0], grids of shape (n, 8, 8)"),  # channel last
        ((20, 1, 6, 7, 5), "give main[:, 0], grids of shape (n, 6, 7, 5)"),  # a 3D grid with its channel
    ],
)
def test_a_channel_axis_is_refused_with_the_fix(tmp_path, monkeypatch, capsys, shape, fix):
    # Read as a grid axis, the 1 made (n, 1, 8, 8) a "3D" grid of 1x8x8 with no room for a
    # convolution, trained as F100-F100 without a word.
    main, side, target = toy_arrays(20, shape=tuple(s for s in shape[1:] if s != 1))
    grids = main.reshape(shape)
    out = tmp_path / "out.h5"
    args = [*save(tmp_path, grids, side, target), "--task", "classification", "--name", "mine", "--out", out]
    code, _, err = in_process(monkeypatch, capsys, "import", *args)
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith(f"error: main has shape {shape}, with an axis of size 1 where a channel axis would be") and fix in err
    assert not out.exists()
    # The fix it names imports, and the grid gets a network with a convolution.
    fixed = grids[:, 0] if fix.startswith("give main[:, 0]") else grids[..., 0]
    import_ok(monkeypatch, capsys, *save(tmp_path, fixed, side, target), "--task", "classification", "--name", "mine", "--out", out)
    with open_dataset(out) as ds:
        assert ds.problem.grid_shape == fixed.shape[1:] and ds.problem.spec.startswith("C3/50")


def test_a_grid_too_small_for_a_convolution_needs_a_spec(tmp_path, monkeypatch, capsys):
    main, side, target = toy_arrays(20, shape=(2, 8))
    out = tmp_path / "out.h5"
    args = [*save(tmp_path, main, side, target), "--task", "classification", "--name", "thin", "--out", out]
    code, _, err = in_process(monkeypatch, capsys, "import", *args)
    assert code == 2 and err.count("\n") == 1, err
    assert "a 2x8 grid has a side below 3 cells" in err and "give one, e.g. spec F100-F100 (--spec)" in err
    assert "channel" not in err  # no side of 1: no channel axis to suspect
    assert not out.exists()
    import_ok(monkeypatch, capsys, *args, "--spec", "F100-F100")  # asked for by name, it is the user's network
    with open_dataset(out) as ds:
        assert ds.problem.spec == "F100-F100"


def test_a_broken_description_is_one_line(tmp_path):
    main, side, target = toy_arrays(30)
    path = tmp_path / "x.h5"
    np.savez(tmp_path / "x.npz", main=main, side=side, target=target)
    from sidechannel.data import import_arrays, load_arrays

    import_arrays(path, *load_arrays(npz=tmp_path / "x.npz"), name="x", task="classification")
    with h5py.File(path, "r+") as f:
        f.attrs["problem"] = json.dumps({"kind": "imported", "id": "x"})
    with pytest.raises(UserError, match=r"x.h5: the problem description must be a JSON object") as info:
        open_dataset(path)
    assert "\n" not in str(info.value)


def test_an_imported_problem_generates_nothing():
    p = ImportedProblem(
        id="x", grid_shape=(4, 4), side_dim=1, task="regression", target_range=(0.0, 1.0), side_low=(0.0,), side_high=(1.0,), spec="F10"
    )
    with pytest.raises(UserError, match="imported data and has no generator"):
        p.generate(3, np.random.default_rng(0))


@pytest.mark.parametrize("shape", [(3, 3), (5, 7), (12, 12), (20, 20), (33, 100), (100, 100), (8, 8, 8), (52, 52, 34)])
def test_default_spec_fits_every_architecture(shape):
    spec = default_spec(shape)
    final = resolve_spec(spec, (1, *shape)).shapes[-1][1:]
    # The rule: pool while the map's largest side is above 8 (and the next stage fits).
    assert max(final) <= 8 or min(final) < 6 or spec.count("M2") == 4
    if min(shape) >= 6:
        assert "M2" in spec
    for arch in list_models():
        build_model(arch, main_shape=(1, *shape), side_dim=2, out_dim=3, spec=spec)


def test_default_spec_is_the_papers_shape_on_20x20():
    # Table I's 2D Block network pools 20x20 to 3x3 in two stages before F100-F100.
    spec = default_spec((20, 20))
    assert resolve_spec(spec, (1, 20, 20)).shapes[-1] == (30, 3, 3) and spec.endswith("F100-F100")


def test_default_spec_is_build_models_default_and_keeps_its_old_name():
    import sidechannel.problems.imported as imported

    assert imported.default_spec is default_spec  # the name of 0.2, kept
    model = build_model("mixin", main_shape=(1, 16, 16), side_dim=3, out_dim=2)
    assert model.spec == default_spec((16, 16)) == "C3/50-M2-F100-F100"
    assert build_model("mixin", main_shape=(1, 16, 16), side_dim=3, out_dim=2, spec="F8").spec == "F8"
    for shape, message in (
        ((2, 16), r"a 2x16 grid has a side below 3 cells"),
        ((1, 16, 16), r"a 1x16x16 grid has a side below 3 cells.*a side of 1 is most often a channel axis"),
    ):
        with pytest.raises(UserError, match=message):
            build_model("mixin", main_shape=(1, *shape), side_dim=3, out_dim=2)
    # The grid given as the module's input shape, without the channel axis: refused with the fix.
    with pytest.raises(UserError, match=r"main_shape \(16, 16\) has no channel axis.*give main_shape=\(1, 16, 16\)"):
        build_model("mixin", main_shape=(16, 16), side_dim=3, out_dim=2)


# --- train and compare on the file ------------------------------------------------------


@pytest.fixture
def imported(tmp_path, monkeypatch, capsys):
    """A 400-row imported classification file and a 60-row test file of the same problem."""
    paths = []
    for n, seed, name in ((400, 0, "toy.h5"), (60, 1, "toy-test.h5")):
        folder = tmp_path / name.removesuffix(".h5")
        folder.mkdir()
        main, side, target = toy_arrays(n, seed)
        options = "--task classification --name toy --side-range 0,1 --side-range -3,5".split()
        import_ok(monkeypatch, capsys, *save(folder, main, side, target), *options, "--out", tmp_path / name)
        paths.append((tmp_path / name, target))
    return paths


def test_train_on_an_imported_file_needs_no_problem(tmp_path, monkeypatch, capsys, imported):
    (data, target), (test, test_target) = imported
    common = ["--arch", "mixin", "--steps", "4", "--eval-every", "2", "--no-progress"]
    code, stdout, err = in_process(
        monkeypatch, capsys, "train", "--data", str(data), "--test-size", "50", "--val-size", "50", *common, "--out", str(tmp_path / "a")
    )
    assert code == 0, err
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["problem"] == "toy" and summary["paper_error"] is None and summary["steps"] == 4
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())
    assert cfg["spec"] == default_spec((8, 8)) and cfg["problem"] == "toy"
    # The held-out pool is the file's last test_size rows.
    np.testing.assert_array_equal(np.load(tmp_path / "a" / "predictions.npz")["target"], target[-50:])
    # --test-data: the whole test file is the pool.
    code, _, err = in_process(
        monkeypatch,
        capsys,
        "train",
        "--data",
        str(data),
        "--test-data",
        str(test),
        "--val-size",
        "50",
        *common,
        "--out",
        str(tmp_path / "b"),
    )
    assert code == 0, err
    np.testing.assert_array_equal(np.load(tmp_path / "b" / "predictions.npz")["target"], test_target)


def test_train_mistakes_on_an_imported_file(tmp_path, monkeypatch, capsys, imported):
    (data, _), _ = imported
    base = ["train", "--data", str(data), "--steps", "1", "--no-progress", "--out", str(tmp_path / "r")]
    for extra, message in [
        (["--problem", "2d-block"], f"{data} holds problem toy (imported data), not 2d-block"),
        (["--param", "density=0.1"], "problem toy is imported data and takes no --param"),
    ]:
        code, _, err = in_process(monkeypatch, capsys, *base, *extra)
        assert code == 2 and message in err and err.count("\n") == 1, err
    other = tmp_path / "other"
    other.mkdir()
    main, side, target = toy_arrays(30, shape=(5, 5))
    import_ok(
        monkeypatch, capsys, *save(other, main, side, target), "--task", "classification", "--name", "toy", "--out", tmp_path / "small.h5"
    )
    with pytest.raises(UserError, match=r"small.h5 holds toy \(5x5 grid, side 2, classification, 2 classes\), which does not fit"):
        resolve_problem(None, None, data, tmp_path / "small.h5")
    assert not (tmp_path / "r").exists()


def test_compare_on_an_imported_file_says_there_is_no_paper_cell(tmp_path, monkeypatch, capsys, imported):
    (data, _), _ = imported
    out = tmp_path / "cmp"
    real = compare_module.compare  # each run in this process, not in a fresh one (a torch import each)
    monkeypatch.setattr(compare_module, "compare", lambda *a, **kw: real(*a, **{**kw, "isolate": False}))
    code, stdout, err = in_process(
        monkeypatch,
        capsys,
        "compare",
        "--data",
        str(data),
        "--arch",
        "baseline",
        "--arch",
        "activation:hidden=10",
        "--steps",
        "3",
        "--no-progress",
        "--threads",
        "1",
        "--out",
        str(out),
    )
    assert code == 0, err
    report = (out / "report.md").read_text()
    assert "No paper cell exists: toy is not one of the paper's problems" in report
    assert "test pool the last 80 rows of it" in report  # a fifth of 400 rows, below the preset's 5,000
    table = json.loads((out / "table.json").read_text())
    assert [r["arch"] for r in table["rows"]] == ["baseline", "activation:hidden=10"]
    assert table["meta"]["problem"] == "toy" and all(r["paper_error"] is None for r in table["rows"])
    assert (out / "maps__toy__activation_hidden=10__0.png").exists()  # drawn from the held-out rows


# --- plugins ----------------------------------------------------------------------------

PLUGIN_PROBLEMS = '''
from dataclasses import dataclass

import numpy as np

from sidechannel.problems import Batch, Problem, register_problem


@register_problem
@dataclass(frozen=True)
class Fuller(Problem):
    """| grid | 5 x 5, density p ~ U(0, 1) | side | threshold t ~ U(0, 1) | label | fraction > t |"""

    id = "plug-fuller-v1"
    name = "Plugin fuller"
    grid_shape = (5, 5)
    side_dim = 1
    task = "classification"
    num_classes = 2
    target_range = (0.0, 1.0)
    spec = "C2/3-F8"

    def side_range(self):
        return np.zeros(1), np.ones(1)

    def generate(self, n, rng):
        main = (rng.random((n, 5, 5)) < rng.random((n, 1, 1))).astype(np.uint8)
        side = rng.random((n, 1)).astype(np.float32)
        return Batch(main, side, (main.mean((1, 2)) > side[:, 0]).astype(np.int64))
'''

PLUGIN_MODELS = '''
"""A linear model of the flattened grid and the side channel (a plugin architecture)."""
import torch
from torch import nn

from sidechannel.models.base import SideChannelNet


class Linear(SideChannelNet):
    def __init__(self, *, main_shape, side_dim, out_dim, spec, scale: float = 1.0):
        super().__init__(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        cells = 1
        for s in main_shape:
            cells *= s
        self.scale = scale
        self.out = nn.Linear(cells + side_dim, out_dim)

    def fuse(self, main, side):
        return self.out(torch.cat([main.flatten(1), side], 1)) * self.scale
'''


def _dist(site: Path, name: str, entry_points: str, modules: dict[str, str]) -> None:
    """A distribution as an installer leaves it: its modules and a dist-info folder."""
    info = site / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))
    for rel, text in modules.items():
        path = site / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


@pytest.mark.processes
def test_plugins_are_listed_and_trainable_and_a_broken_one_is_one_line(tmp_path):
    site = tmp_path / "site"
    _dist(
        site,
        "sc_plugin",
        """
        [sidechannel.problems]
        fuller = sc_plugin.problems
        [sidechannel.models]
        plug-linear = sc_plugin.models:Linear
        """,
        {"sc_plugin/__init__.py": "", "sc_plugin/problems.py": PLUGIN_PROBLEMS, "sc_plugin/models.py": PLUGIN_MODELS},
    )
    _dist(
        site,
        "sc_broken",
        """
        [sidechannel.problems]
        broken = sc_broken_missing.problems
        """,
        {},
    )
    # One process runs every command (each process pays torch's import once): the plugins
    # load in it, and in the fresh process compare trains each run in.
    script = f"""
import json, sys
from typer.testing import CliRunner
from sidechannel.cli import app
r = CliRunner()
out = {{}}
for key, args in [
    ("problems", ["problems"]),
    ("architectures", ["architectures"]),
    ("train", ["train", "--problem", "plug-fuller", "--arch", "plug-linear:scale=0.5", "--steps", "3", "--train-size", "200",
               "--test-size", "50", "--val-size", "50", "--eval-every", "3", "--no-progress", "--out", {str(tmp_path / "run")!r}]),
    ("train builtin arch", ["train", "--problem", "plug-fuller", "--arch", "stack", "--steps", "2", "--train-size", "100",
               "--test-size", "20", "--val-size", "20", "--eval-every", "2", "--no-progress", "--out", {str(tmp_path / "run2")!r}]),
    ("compare", ["compare", "plug-fuller", "--arch", "plug-linear", "--steps", "2", "--no-progress", "--threads", "1",
                 "--out", {str(tmp_path / "cmp")!r}]),
    ("builtin", ["train", "--problem", "2d-block", "--arch", "baseline", "--steps", "1", "--train-size", "50",
                 "--batch-size", "50", "--test-size", "20", "--val-size", "20", "--eval-every", "1", "--no-progress", "--out", {str(tmp_path / "run3")!r}]),
]:
    res = r.invoke(app, args)
    out[key] = [res.exit_code, res.output, repr(res.exception)]
print(json.dumps(out))
"""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(SRC)]), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    for key, (code, output, exc) in result.items():
        assert code == 0, (key, output, exc)
    assert "plug-fuller-v1" in result["problems"][1] and "2d-block-v1" in result["problems"][1]
    assert "plug-linear" in result["architectures"][1] and "scale=1.0" in result["architectures"][1]
    assert "mixin" in result["architectures"][1]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["problem"] == "plug-fuller-v1" and summary["arch"] == "plug-linear:scale=0.5" and summary["steps"] == 3
    assert summary["params"] == 5 * 5 * 2 + 1 * 2 + 2  # the plugin's linear layer, nothing else
    assert json.loads((tmp_path / "cmp" / "table.json").read_text())["rows"][0]["arch"] == "plug-linear"
    broken = [line for line in done.stderr.splitlines() if "broken" in line]
    # Reported once per process that loads plugins: this one and compare's run process.
    assert broken and all(
        line.startswith("sidechannel: plugin 'broken' (sc_broken_missing.problems from sc_broken") and "ModuleNotFoundError" in line
        for line in broken
    ), done.stderr
    assert len(broken) == 2, done.stderr


def test_the_readme_example_imports_as_described(tmp_path, monkeypatch, capsys):
    readme = (SRC.parent / "README.md").read_text()
    section = readme[readme.index("## Your own data") :]
    snippet = section[section.index("```python\n") + len("```python\n") : section.index("```\n", section.index("```python"))]
    monkeypatch.chdir(tmp_path)
    exec(compile(snippet, "README snippet", "exec"), {})
    commands = section[section.index("```sh\n") + len("```sh\n") :].split("```")[0].splitlines()
    import shlex

    args = shlex.split(next(c for c in commands if c.startswith("sidechannel import")))[1:]
    code, stdout, err = in_process(monkeypatch, capsys, *args)
    assert code == 0, err
    with open_dataset(tmp_path / "fuller.h5") as ds:
        p, target = ds.problem, ds.load().target
    assert (p.id, p.grid_shape, p.side_dim, p.num_classes) == ("fuller", (16, 16), 2, 2)
    assert len(target) == 20_000 and 0.3 < target.mean() < 0.7  # both labels common


def test_show_draws_an_imported_file(tmp_path, monkeypatch, capsys, imported):
    (data, _), _ = imported
    png = tmp_path / "toy.png"
    code, _, err = in_process(monkeypatch, capsys, "show", "toy", "--data", str(data), "--n", "2", "--out", str(png))
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
