"""Every option and argument of every command, found from the typer app itself, has a row in
`sidechannel.options.OPTIONS` of the option's own type, and the command line applies it: each
value its row refuses (0, a negative number, 10^15, NaN and inf for a number; an empty text)
is one line on stderr naming the flag, exit status 2, before any work or folder. The rows
themselves are checked against boundary values chosen by hand. (An architecture refused on a
network without a convolution: tests/models/test_models_beyond.py; here its one line.)"""

from __future__ import annotations

import json
import math
import typing
from pathlib import Path

import pytest
import typer
from runners import in_process, one_line_error
from toy_problem import tiny_config  # also registers the toy problems

from sidechannel.cli import app, option_label
from sidechannel.config import TrainConfig
from sidechannel.errors import UserError
from sidechannel.models import list_models
from sidechannel.models.registry import model_class
from sidechannel.options import OPTIONS, Choice, Count, Flag, Real, Text, check_error_levels, check_option, rule
from sidechannel.train import train


def _commands() -> list[tuple[str, object]]:
    """(words, click command) of every command of the app: `train`, `plot maps`, ..."""

    def walk(command, words):
        if hasattr(command, "commands"):  # a group
            for name, sub in command.commands.items():
                yield from walk(sub, [*words, name])
        else:
            yield " ".join(words), command

    return list(walk(typer.main.get_command(app), []))


COMMANDS = _commands()
PARAMS = [(words, param) for words, command in COMMANDS for param in command.params]


def _python_type(param) -> type:
    """The type a parameter's value has once parsed (a repeatable option's item type)."""
    descriptor = getattr(param, "type_descriptor", None)  # typer 0.29; older typer: click's param type
    if descriptor is None:
        names = {"IntParamType": int, "FloatParamType": float, "BoolParamType": bool}
        return names.get(type(param.type).__name__, str)
    hint = descriptor.annotation
    return typing.get_args(hint)[0] if typing.get_origin(hint) is list else hint


def test_the_app_has_its_commands():
    # The walk over typer's tree is what the tests below cover; it must see every command.
    names = {words for words, _ in COMMANDS}
    assert {"train", "compare", "tune", "generate", "import", "export", "plan", "plot maps", "plot report"} <= names
    assert len(PARAMS) > 200


def test_every_option_of_every_command_has_a_row_of_its_type():
    missing, wrong = [], []
    kinds = {int: (Count,), float: (Real,), bool: (Flag,), str: (Text, Choice), Path: (Text,)}
    for words, param in PARAMS:
        try:
            found = rule(words, param.name)
        except LookupError:
            missing.append(f"{words} {option_label(param)}")
            continue
        if not isinstance(found, kinds[_python_type(param)]):
            wrong.append(f"{words} {option_label(param)}: {_python_type(param).__name__} under {found}")
    assert not missing, f"options without a row in sidechannel.options.OPTIONS: {missing}"
    assert not wrong, f"rows of another type than their option: {wrong}"


def test_every_row_is_used_and_every_default_is_accepted():
    used = {key for words, param in PARAMS for key in ((words, param.name), param.name) if key in OPTIONS}
    assert set(OPTIONS) <= used | {f.name for f in TrainConfig.__dataclass_fields__.values()}, set(OPTIONS) - used
    for words, param in PARAMS:
        check_option(words, param.name, option_label(param), param.default)  # a default the table refuses is a bug


def _valid(found) -> str | None:
    """A value the row accepts, as typed (None: a flag, which takes none)."""
    if isinstance(found, Count):
        return str(found.low)
    if isinstance(found, Real):
        return str(found.high)
    if isinstance(found, Choice):
        return found.values[0]
    return None if isinstance(found, Flag) else "x"


def _candidates(found) -> list[str]:
    if isinstance(found, Count):
        return ["0", "-3", str(10**15)]
    if isinstance(found, Real):
        return ["0", "-3", str(10**15), "nan", "inf", "-inf"]
    return [] if isinstance(found, Flag) else [""]


def _argv(words: str, command, tested, value: str) -> list[str]:
    """The command line with `tested` given `value` and every other required value a valid one."""
    positional, options = [], []
    for param in command.params:
        if param is tested:
            given = value
        elif param.required:
            given = _valid(rule(words, param.name))
        else:
            continue
        if param.param_type_name == "argument":
            positional.append(given)
        else:
            options += [param.opts[0]] + ([] if given is None else [given])
    return [*words.split(), *positional, *options]


def _parsed(found, text: str):
    return int(text) if isinstance(found, Count) else float(text) if isinstance(found, Real) else text


@pytest.fixture
def one_command_tree(monkeypatch):
    """typer builds the click tree from every command's signature on each call (about 45 ms);
    built once here, so a case costs its parse and check alone."""
    build = typer.main.get_command
    tree = build(app)
    monkeypatch.setattr(typer.main, "get_command", lambda typer_app: tree if typer_app is app else build(typer_app))


@pytest.mark.parametrize("words", [words for words, _ in COMMANDS])
def test_every_value_the_table_refuses_is_one_line_before_any_work(words, tmp_path, monkeypatch, capsys, one_command_tree):
    monkeypatch.chdir(tmp_path)
    command = dict(COMMANDS)[words]
    cases = 0
    for param in command.params:
        found = rule(words, param.name)
        label = option_label(param)
        for value in _candidates(found):
            if found.refusal(_parsed(found, value)) is None:
                continue  # accepted (a seed of 0 or 10^15, a warm-up of 0): not run
            with pytest.raises(UserError) as want:
                found.check(label, _parsed(found, value))
            argv = _argv(words, command, param, value)
            result = in_process(monkeypatch, capsys, *argv)
            assert one_line_error(result) == f"error: {want.value}", argv
            assert label in result.stderr
            assert list(tmp_path.iterdir()) == [], argv  # nothing written, no folder
            cases += 1
    assert cases or all(isinstance(rule(words, p.name), Flag) for p in command.params) or not command.params


def test_every_bound_refuses_an_absurd_number_but_a_seed_or_a_level():
    # A seed is any 63-bit number; a regression level is in the target's units.
    for key, found in OPTIONS.items():
        name = key if isinstance(key, str) else key[1]
        if isinstance(found, (Count, Real)) and name not in ("seed", "error_levels"):
            assert found.refusal(10**15) is not None, key


@pytest.mark.parametrize(
    "key, accepted, refused",
    [
        ("batch_size", [1, 1_000_000], [0, 1_000_001, True, 2.0]),
        ("seed", [0, 2**63 - 1, 10**15], [-1, 2**63]),
        ("warmup", [0, 10**9], [-1, 10**9 + 1]),
        ("steps", [1, 10**9], [0, 10**9 + 1]),
        ("trials", [1, 10**6], [0, 10**12]),
        ("lr", [1e-12, 10.0, 10], [0.0, -1e-3, 10.000001, 1e300, 10**400, math.nan, math.inf, "1e-3"]),
        ("weight_decay", [0.0, 1e3], [-1e-9, 1000.5, math.nan]),
        ("epochs", [1e-3, 1e6], [0.0, 1e6 + 1, 1e300, math.inf]),
        ("error_levels", [1e-9, 0.5, 2.0, 4725.0], [0.0, -0.1, math.nan, math.inf, 1e39]),
        (("show", "n"), [1, 64], [0, 65]),
        (("plot maps", "n"), [1, 64], [0, 65, 10**12]),
        (("generate", "n"), [1, 10**12], [0, 10**12 + 1]),
        (("models", "side"), [1, 65_536], [0, 65_537]),
        ("classes", [2, 65_536], [1, 65_537]),
        ("study", ["s", "a b", "x" * 65_536], ["", "   ", "x" * 65_537, 3]),
        ("spec", ["F100", "F" + "1" * 999], ["", "F" + "1" * 1000]),
        ("precision", ["auto", "fp16"], ["", "fp8", "FP32"]),
        (("predict", "precision"), ["fp32", "bf16"], ["auto", "fp16"]),
        ("online", [True, False], [0, 1, "true"]),
    ],
)
def test_rows_at_their_boundaries(key, accepted, refused):
    found = OPTIONS[key]
    for value in accepted:
        assert found.refusal(value) is None, value
    for value in refused:
        assert found.refusal(value) is not None, value


def test_boundary_values_are_accepted_by_the_command_line(tmp_path, monkeypatch, capsys):
    # Past the table, each of these fails only at what it names (no such run folder or
    # problem): the values at the bounds went through.
    monkeypatch.chdir(tmp_path)
    seed = str(2**63 - 1)
    for args, what in (
        (["plot", "maps", "nowhere", "--n", "64", "--seed", seed], "nowhere"),
        (["plot", "maps", "nowhere", "--n", "1", "--seed", "0"], "nowhere"),
        (["show", "nope", "--n", "64", "--seed", seed], "unknown problem 'nope'"),
        (["generate", "nope", "--n", str(10**12), "--out", "x.h5", "--workers", "256", "--chunk", str(2**20)], "unknown problem 'nope'"),
        (
            ["train", "--problem", "nope", "--lr", "10", "--weight-decay", "1000", "--epochs", "1000000", "--seed", seed]
            + ["--warmup", "0", "--batch-size", "1000000", "--train-size", str(10**12), "--error-levels", "1e38"],
            "unknown problem 'nope'",
        ),
        (["tune", "--problem", "nope", "--trials", "1000000", "--timeout", "1e9", "--total-steps", str(10**12)], "unknown problem 'nope'"),
    ):
        message = one_line_error(in_process(monkeypatch, capsys, *args))
        assert what in message and " must be " not in message, message
        assert list(tmp_path.iterdir()) == []


def test_a_config_is_checked_by_the_same_rows():
    for change in ({"lr": 1e300}, {"batch_size": 0}, {"epochs": math.inf}, {"device": ""}, {"error_levels": (0.1, 0.0)}):
        name = next(iter(change))
        with pytest.raises(UserError) as got:
            TrainConfig(**change).validate()
        with pytest.raises(UserError) as want:
            check_option(None, name, name, change[name])
        assert str(got.value) == str(want.value)
    with pytest.raises(UserError, match="batch_size must be given"):
        TrainConfig(batch_size=None).validate()
    with pytest.raises(UserError, match="online must be true or false"):
        TrainConfig(online="yes").validate()


def test_a_classification_level_is_an_error_rate():
    check_error_levels((0.05, 1.0), classification=True)
    check_error_levels((4725.0,), classification=False)  # a regression level is in the target's units
    with pytest.raises(UserError, match="error_levels 2 is above 1: a classification problem's error level is an error rate"):
        check_error_levels((0.1, 2.0), classification=True)


def test_a_level_above_one_on_a_classification_problem_is_refused_before_any_folder(tmp_path):
    with pytest.raises(UserError, match="error_levels 2 is above 1"):
        train(tiny_config(error_levels=(2.0,)), tmp_path / "runs" / "run", progress=False)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ a network without a convolution


def test_the_command_line_refuses_a_side_channel_without_a_convolution_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    message = one_line_error(
        in_process(monkeypatch, capsys, "train", "--problem", "toy-lookup", "--arch", "coordconv", "--spec", "F100-F100")
    )
    assert "coordconv needs a convolution in its network" in message
    assert list(tmp_path.iterdir()) == []


def test_the_size_table_of_a_network_without_a_convolution_leaves_those_out(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, _, err = in_process(monkeypatch, capsys, "models", "--main", "8x8", "--side", "3", "--spec", "F10", "--json", "t.json")
    assert code == 0, err
    listed = [row["arch"] for row in json.loads((tmp_path / "t.json").read_text())["rows"]]
    assert listed == [name for name in list_models() if not model_class(name).needs_conv]
    assert {"coordconv", "compact-stack", "film", "kernel"}.isdisjoint(listed) and "mixin" in listed
