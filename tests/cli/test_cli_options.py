"""The commands that run training take every TrainConfig field as an option, generated from
the dataclass; the ones given on the command line, and only those, override a preset."""

from __future__ import annotations

import dataclasses

import pytest
import toy_problem  # noqa: F401  (registers the toy problems)
from runners import stand_in
from typer.testing import CliRunner

from sidechannel.cli import app
from sidechannel.config import TrainConfig
from sidechannel.experiments import compare as compare_module
from sidechannel.experiments import recipes as recipes_module
from sidechannel.experiments import reproduce as reproduce_module
from sidechannel.experiments import tune as tune_module
from sidechannel.experiments.compare import comparison_name


def _help(*command: str) -> str:
    result = CliRunner().invoke(app, [*command, "--help"], terminal_width=400, env={"COLUMNS": "400"})
    assert result.exit_code == 0, result.output
    return " ".join(result.output.replace("│", " ").split())


def _flag(name: str) -> str:
    return "--param" if name == "problem_params" else "--" + name.replace("_", "-")


@pytest.mark.parametrize("command", ["compare", "reproduce", "tune", "recipes"])
def test_every_training_command_takes_the_train_config_fields(command):
    text = _help(command)
    own = {
        "compare": ("problem", "arch", "seed"),
        "reproduce": ("problem", "arch", "seed", "data", "test_data", "problem_params"),
        "tune": ("problem", "arch"),
        # Recipes' own --clock, --batch-size, --spec and sizes are in its help too.
        "recipes": (
            *("problem", "arch", "seed"),  # PROBLEM, --arch and --seeds instead
            *("data", "test_data", "device"),  # fixed: generated data, on the CPU
            *("online", "augment", "schedule", "warmup", "precision"),  # what a recipe sets
            *("steps", "epochs", "time_limit", "eval_every", "checkpoint_every"),  # what the time budget sets
        ),
    }[command]
    for f in dataclasses.fields(TrainConfig):
        if f.name not in own:
            assert _flag(f.name) in text, (command, f.name)
    assert "sidechannel[ray]" in text or command == "recipes"  # rich markup used to swallow "[ray]"


def test_train_help_shows_the_help_of_its_own_options():
    text = _help("train")
    for piece in ("A JSON TrainConfig", "Run folder; default runs/", "Continue the run in --out", "Show a progress bar"):
        assert piece in text, piece


def test_only_the_options_given_override_the_preset_and_name_the_folder(tmp_path, monkeypatch):
    seen = {}
    monkeypatch.setattr(compare_module, "compare", lambda pid, out, **kw: seen.update(pid=pid, out=out, **kw))
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["compare", "toy-lookup", "--steps", "50", "--online", "--lr", "0.01", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert seen["overrides"] == {"steps": 50, "online": True, "lr": 0.01}
    assert str(seen["out"]) == "runs/compare__toy-lookup-v1__quick-lr0.01-online-steps50__0"
    result = CliRunner().invoke(app, ["compare", "toy-lookup", "--no-progress"])
    assert result.exit_code == 0, result.output
    assert seen["overrides"] == {} and str(seen["out"]) == "runs/compare__toy-lookup-v1__quick__0"


def test_reproduce_tune_and_recipes_pass_the_given_fields_on(tmp_path, monkeypatch):
    seen = {}
    monkeypatch.setattr(reproduce_module, "reproduce", stand_in(seen, "reproduce", tmp_path, "overrides"))
    # tune prints its report up to the table of leading trials
    monkeypatch.setattr(tune_module, "tune", stand_in(seen, "tune", tmp_path, "overrides", "Leading trials\n"))
    monkeypatch.setattr(recipes_module, "recipe_comparison", stand_in(seen, "recipes", tmp_path, "overrides"))
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    assert runner.invoke(app, ["reproduce", "--problems", "toy-lookup", "--batch-size", "20", "--no-progress"]).exit_code == 0
    assert runner.invoke(app, ["tune", "--problem", "toy-lookup", "--trials", "2", "--train-size", "500"]).exit_code == 0
    assert runner.invoke(app, ["recipes", "toy-lookup", "--arch", "mixin", "--lr", "0.002"]).exit_code == 0
    assert seen == {"reproduce": {"batch_size": 20}, "tune": {"train_size": 500}, "recipes": {"lr": 0.002}}


def test_a_comparison_folder_is_named_by_its_effective_budget():
    assert comparison_name("2d-block-v1", "quick", [0]) == "compare__2d-block-v1__quick__0"
    assert comparison_name("2d-block-v1", "quick", [0], {"steps": 50}) == "compare__2d-block-v1__quick-steps50__0"
    assert comparison_name("2d-block-v1", "cpu", [0, 1], {"problem_params": {"boxes": 3}, "augment": False}) == (
        "compare__2d-block-v1__cpu-no_augment-problem_paramsboxes=3__0-1"
    )
