"""`sidechannel train`: one run (compare, reproduce and plot are in compare_cmd.py)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel.cli import app
from sidechannel.cli.config_options import config_parameters, with_parameters
from sidechannel.errors import UserError
from sidechannel.train import TrainConfig


def _problem_params(problem: str, items: list[str] | None) -> dict:
    from sidechannel.problems.base import parse_params

    return parse_params(problem, items or [])


def train_command(
    out: Annotated[Optional[Path], typer.Option(help="Run folder; default runs/{problem}__{arch}__{seed}__{time}.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from its checkpoint.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    **fields,
) -> None:
    """Train one architecture on one problem (see `compare` for all of them)."""
    from sidechannel.runs import run_name
    from sidechannel.problems import get_problem
    from sidechannel.train import train

    fields["problem_params"] = _problem_params(fields["problem"], fields["problem_params"])
    fields["error_levels"] = tuple(fields["error_levels"] or ())
    cfg = TrainConfig(**fields)
    if out is None:
        if resume:
            raise UserError("--resume needs --out, the run folder to continue")
        out = Path("runs") / f"{run_name(get_problem(cfg.problem).id, cfg.arch, cfg.seed)}__{int(time.time())}"
    summary = train(cfg, out, resume=resume, progress=progress)
    typer.echo(json.dumps(summary, indent=2))
    typer.echo(f"run folder: {out}")


app.command("train")(with_parameters(train_command, config_parameters(TrainConfig, rename={"problem_params": "param"})))
