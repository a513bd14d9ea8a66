"""`sidechannel train`: one run (compare, reproduce and plot are in compare_cmd.py)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel.cli import app
from sidechannel.cli.config_options import config_parameters, with_parameters
from sidechannel.config import TrainConfig
from sidechannel.errors import UserError


def _problem_params(problem, items: list[str] | None) -> dict:
    from sidechannel.problems.base import parse_params
    from sidechannel.problems.imported import ImportedProblem

    if items and isinstance(problem, ImportedProblem):
        raise UserError(f"problem {problem.id} is imported data and takes no --param")
    return parse_params(problem.id, items) if items else {}


def train_command(
    ctx: typer.Context,
    config: Annotated[
        Optional[Path],
        typer.Option(help="A JSON TrainConfig (a run's config.json, tune's best.json); flags given beside it override its values."),
    ] = None,
    out: Annotated[Optional[Path], typer.Option(help="Run folder; default runs/{problem}__{arch}__{seed}__{time}.")] = None,
    resume: Annotated[
        bool,
        typer.Option(help="Continue the run in --out from its checkpoint, with the config in its config.json (flags given must agree)."),
    ] = False,
    progress: Annotated[
        bool, typer.Option(help="Show a progress bar (on a terminal; elsewhere a line on stderr per evaluation, at most every 30 s).")
    ] = True,
    threads: Annotated[
        Optional[int], typer.Option(help="Torch CPU threads (1 to 256); default: OMP_NUM_THREADS if set, else torch's own choice.")
    ] = None,
    **fields,
) -> None:
    """Train one architecture on one problem (see `compare` for all of them)."""
    from sidechannel.config import config_from_dict
    from sidechannel.data import resolve_problem
    from sidechannel.machine import torch_threads
    from sidechannel.runs import run_name
    from sidechannel.train import train

    if resume and out is None:
        raise UserError("--resume needs --out, the run folder to continue")
    saved = _read_config(config) if config is not None else _run_config(out) if resume else {}
    given = {name for name in fields if ctx.get_parameter_source(name).name != "DEFAULT"}
    for key, value in saved.items():
        if key not in given:
            fields[key] = value
    # Without --problem: the --data file's problem, else the config's default one.
    problem = resolve_problem(
        fields["problem"] or (None if fields["data"] else TrainConfig.problem), None, fields["data"], fields["test_data"]
    )
    fields["problem"] = problem.id
    if "problem_params" in given or "problem_params" not in saved:
        fields["problem_params"] = _problem_params(problem, fields["problem_params"])
    fields["error_levels"] = tuple(fields["error_levels"] or ())
    cfg = config_from_dict(fields)
    if out is None:
        out = Path("runs") / f"{run_name(problem.id, cfg.arch, cfg.seed)}__{int(time.time())}"
    with torch_threads(threads):
        summary = train(cfg, out, resume=resume, progress=progress)
    typer.echo(summary_line(summary, out))


def summary_line(summary: dict, out: Path) -> str:
    """What a finished run reached, in one line for people (the whole record is summary.json)."""
    from sidechannel.tasks import get_task

    task = get_task(summary["task"])
    return (
        f"{summary['problem']} {summary['arch']}: validation {task.error_name} {task.format(summary['val_error'])}, "
        f"test {task.format(summary['test_error'])}; {summary['steps']:,} steps ({summary['status']}) in {summary['seconds']:.1f} s, "
        f"{summary['precision']} on {summary['device']}; wrote {out}"
    )


def _read_config(path: Path) -> dict:
    from sidechannel.config import config_from_dict

    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"--config {path}: not a JSON config ({' '.join(str(err).split())})") from None
    if not isinstance(data, dict):
        raise UserError(f"--config {path}: a config is a JSON object of TrainConfig fields")
    try:
        config_from_dict(data)
    except (UserError, TypeError) as err:
        raise UserError(f"--config {path}: {err}") from None
    return data


def _run_config(out: Path) -> dict:
    """The config a run in `out` was started with (its config.json), which `--resume`
    continues: `sidechannel train --out RUN --resume` needs no flag repeated. A folder
    without one is left to the trainer to refuse."""
    from sidechannel.runs import has_config, read_config

    return read_config(out) if has_config(out) else {}


def _train_parameters() -> list:
    """TrainConfig's fields as options; --problem may be left out when --data names one."""
    params = config_parameters(TrainConfig, rename={"problem_params": "param"})
    problem_help = (
        f"Problem id (see `sidechannel problems`); default: the --data file's problem, else {TrainConfig.problem}. "
        "The latest version if given without one."
    )
    option = Annotated[Optional[str], typer.Option("--problem", help=problem_help)]
    return [p.replace(default=None, annotation=option) if p.name == "problem" else p for p in params]


app.command("train")(with_parameters(train_command, _train_parameters()))
