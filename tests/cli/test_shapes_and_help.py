"""The command line's small courtesies: `models` on a grid shape without a channel axis or on
a dataset file, "did you mean" for a mistyped problem id, and --help not cut to 80 columns
when it goes to a file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from runners import fresh_env, fresh_process, in_process, one_line_error

from sidechannel.data import import_arrays, save_batch
from sidechannel.errors import UserError
from sidechannel.models import build_model
from sidechannel.models.summary import model_size
from sidechannel.problems import get_problem


def _sizes(path) -> dict[str, int]:
    return {r["arch"]: r["params"] for r in json.loads(path.read_text())["rows"]}


def test_models_takes_a_grid_shape_and_a_data_file(tmp_path, monkeypatch, capsys):
    rng = np.random.default_rng(0)
    data = tmp_path / "mine.h5"
    main, side, target = rng.random((30, 16, 16)) < 0.5, rng.random((30, 3)), rng.integers(0, 3, 30)
    p = import_arrays(data, main, side, target, name="mine", task="classification")
    archs = ["--arch", "mixin", "--arch", "stack"]
    code, out, err = in_process(monkeypatch, capsys, "models", "--data", data, *archs, "--json", tmp_path / "file.json")
    assert code == 0, err
    assert "mine: grid 16x16, side 3, C3/50-M2-F100-F100" in out
    # Against the models built directly on the file's problem: its shapes, classes and network.
    want = {a: model_size(build_model(a, main_shape=(1, 16, 16), side_dim=3, out_dim=3, spec=p.spec)).params for a in ("mixin", "stack")}
    assert _sizes(tmp_path / "file.json") == want
    grid = ["--main", "16x16", "--side", "3", "--spec", p.spec, "--out-dim", "3"]
    code, out, err = in_process(monkeypatch, capsys, "models", *grid, *archs, "--json", tmp_path / "grid.json")
    assert code == 0, err
    assert _sizes(tmp_path / "grid.json") == want and "grid 16x16, side 3" in out
    registered = save_batch(tmp_path / "block.h5", get_problem("2d-block"), get_problem("2d-block").generate(5, rng))
    code, out, err = in_process(monkeypatch, capsys, "models", "--data", registered, "--arch", "mixin")
    assert code == 0 and "2d-block-v1: grid 20x20, side 4, C3/50-M2-C4/30-M2-F100-F100" in out, err


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--main", "1x16x16", "--side", "3", "--spec", "F8"],
            "bad shape '1x16x16': it starts with 1, a channel axis; --main is the grid alone",
        ),
        (["--main", "1x20x20x20", "--side", "3", "--spec", "F8"], "as in dataset files: give 20x20x20"),
        (
            ["--main", "16", "--side", "3", "--spec", "F8"],
            "bad shape '16'; expected the grid's 2 or 3 positive sizes, e.g. 20x20 or 52x52x34",
        ),
        (["--main", "16x0", "--side", "3", "--spec", "F8"], "bad shape '16x0'"),
        (["--problem", "2d-block", "--data", "x.h5"], "give --problem or --data, not both"),
        (["--data", "x.h5", "--main", "16x16"], "--main and --side come from the problem with --problem or --data"),
        (["--data", "nowhere.h5"], "nowhere.h5: no such file"),
        (["--side", "3"], "give --problem, --data FILE, or all of --main, --side and --spec"),
    ],
)
def test_models_refusals_are_one_line(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    assert message in one_line_error(in_process(monkeypatch, capsys, "models", *args))


def test_a_mistyped_problem_id_gets_a_suggestion(monkeypatch, capsys):
    for typed, meant in (("2d-blok", "2d-block"), ("2D-Block", "2d-block"), ("2d-block-v2", "2d-block-v1"), ("col-arn", "col-arm")):
        with pytest.raises(UserError, match=rf"^unknown problem '{typed}' \(did you mean {meant}\?\); known problems: 2d-block-v1, "):
            get_problem(typed)
    with pytest.raises(UserError, match=r"^unknown problem 'zzz'; known problems: "):  # nothing close: no guess
        get_problem("zzz")
    assert "(did you mean simulation?)" in one_line_error(in_process(monkeypatch, capsys, "models", "--problem", "simulaton"))


def test_help_into_a_file_is_not_cut_to_80_columns(tmp_path):
    # A real process whose stdout is a pipe, as `sidechannel train --help > help.txt` has.
    env = {k: v for k, v in fresh_env().items() if k not in ("COLUMNS", "LINES", "TERMINAL_WIDTH")}
    result = fresh_process("evaluate", "--help", cwd=tmp_path, env=env, timeout=120)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert max(map(len, lines)) > 100 and "…" not in result.stdout
    # One option's help on one line: at 80 columns it wrapped over three.
    assert any("On the file the run trained on, every row, not only the rows it held out (validation and test)." in line for line in lines)
    wide = fresh_process("evaluate", "--help", cwd=tmp_path, env={**env, "COLUMNS": "90"}, timeout=120)
    assert max(map(len, wide.stdout.splitlines())) <= 90  # a width of the user's own is kept
