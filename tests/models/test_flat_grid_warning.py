"""A network without a convolution on a grid with room for one (issue 31): the grid is read
as a flat vector, which is allowed but said in one line on stderr, once per command
(`sidechannel.models.registry.warn_flat_grid`): by `models`, `import`, `train` and a
comparison, whose runs in their own processes stay silent. Not for a spec with a
convolution, nor for a grid too small for one."""

from __future__ import annotations

import os

import numpy as np
import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from runners import in_process

from sidechannel.models.registry import _FLAT_SAID, flat_grid_warning, warn_flat_grid

TINY = ["--steps=4", "--train-size=200", "--val-size=50", "--test-size=50", "--batch-size=16", "--eval-every=4", "--eval-subset=50"]


@pytest.fixture(autouse=True)
def nothing_said_yet(monkeypatch):
    """Each test starts as a fresh command would, and leaves the session's environment as it was."""
    monkeypatch.setenv(_FLAT_SAID, "")


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("warning: spec ")]


def test_the_warning_names_the_grid_its_cells_and_a_spec_that_convolves():
    text = flat_grid_warning((1, 16, 16), "F100-F100")
    assert text is not None and "\n" not in text
    assert "spec F100-F100 has no convolution, so the 16x16 grid is read as a flat vector of 256 cells" in text
    assert text.endswith("e.g. --spec C3/50-M2-F100-F100 (this grid's default)")
    assert "52x52x34 grid is read as a flat vector of 91,936 cells" in flat_grid_warning((1, 52, 52, 34), "F50")  # 52*52*34
    assert "M2-F10" in flat_grid_warning((1, 8, 8), "M2-F10")  # a pool is no convolution


@pytest.mark.parametrize(
    "main_shape, spec",
    [
        ((1, 16, 16), "C3/50-M2-F100-F100"),  # a convolution
        ((1, 6, 6, 6), "C2/4-F10"),
        ((1, 2, 16), "F100-F100"),  # a side below 3 cells: no room for a convolution, F100-F100 is what default_spec asks for
        ((1, 16, 16), "F100-C3/4"),  # no network at all: the builder's error, not a warning
    ],
)
def test_no_warning_where_the_spec_convolves_or_cannot(main_shape, spec):
    assert flat_grid_warning(main_shape, spec) is None


def test_said_once_and_not_again_by_the_processes_started_after_it(monkeypatch, capsys):
    warn_flat_grid((1, 16, 16), "F100-F100")
    warn_flat_grid((1, 16, 16), "F100-F100")
    warn_flat_grid((1, 16, 16), "F50")  # another spec: its own line
    assert len(_warnings(capsys.readouterr().err)) == 2
    assert os.environ[_FLAT_SAID] == "16x16:F100-F100;16x16:F50"  # what a child process inherits


@pytest.mark.parametrize("spec, lines", [("F10", 1), ("C3/4-F10", 0)])
def test_models_warns_once_for_a_grid_without_a_convolution(monkeypatch, capsys, spec, lines):
    result = in_process(monkeypatch, capsys, "models", "--main", "8x8", "--side", "2", "--spec", spec)
    assert result.returncode == 0, result.stderr
    assert "baseline" in result.stdout and "mixin" in result.stdout  # every architecture built, one line said
    assert len(_warnings(result.stderr)) == lines


@pytest.mark.parametrize("spec, lines", [(["--spec", "F100-F100"], 1), ([], 0)])
def test_import_warns_for_a_grid_given_a_network_without_a_convolution(tmp_path, monkeypatch, capsys, spec, lines):
    rng = np.random.default_rng(0)
    files = {"main": rng.random((40, 8, 8)) < 0.5, "side": rng.random((40, 2)), "target": rng.integers(0, 2, 40)}
    for name, array in files.items():
        np.save(tmp_path / f"{name}.npy", array)
    args = [f"--{name}={tmp_path / name}.npy" for name in files]
    result = in_process(
        monkeypatch, capsys, "import", *args, "--task", "classification", "--name", "mine", "--out", tmp_path / "m.h5", *spec
    )
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "m.h5").is_file()
    assert len(_warnings(result.stderr)) == lines
    if lines:
        assert "the 8x8 grid is read as a flat vector of 64 cells" in result.stderr


@pytest.mark.processes
def test_a_comparison_says_it_once_for_all_its_runs(tmp_path, monkeypatch, capfd):
    """Two runs, each in a fresh process (capfd reads their stderr too): one line."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "c"
    args = ["compare", "toy-lookup", "--arch", "baseline", "--arch", "mixin", "--spec", "F16", "--out", out, "--device", "cpu"]
    result = in_process(monkeypatch, capfd, *args, "--no-progress", *TINY)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (out / "toy-lookup-v1__mixin__0" / "summary.json").is_file()  # the runs did run
    assert _warnings(result.stderr) == [
        "warning: spec F16 has no convolution, so the 6x6 grid is read as a flat vector of 36 cells (which cells are neighbours "
        "is lost); for a convolutional network give a spec that starts with a C layer, e.g. --spec C3/50-M2-F100-F100 (this grid's default)"
    ]
