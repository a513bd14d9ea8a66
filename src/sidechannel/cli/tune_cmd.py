"""`sidechannel tune`: an Optuna study over architectures and training settings, on the
validation split (sidechannel.tune). Every option and the space file are checked before
any folder is created."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel.cli import app
from sidechannel.errors import UserError


@app.command()
def tune(
    trials: Annotated[int, typer.Option(help="Trials the study should hold in all (finished, pruned and failed); run the same command again to finish an interrupted study.")],
    problem: Annotated[Optional[str], typer.Option(help="Problem id, e.g. 2d-block (or --data).")] = None,
    data: Annotated[Optional[str], typer.Option(help="Dataset file to tune on (its problem); validation and test are its last rows.")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Study folder; default runs/tune__{problem}.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Steps per trial; default the quick preset's.")] = None,
    timeout: Annotated[Optional[float], typer.Option(help="Start no trial after this many seconds.")] = None,
    jobs: Annotated[int, typer.Option(help="Trials at once (processes, or Ray tasks in flight at most).")] = 1,
    threads: Annotated[Optional[int], typer.Option(help="Torch CPU threads per trial (default: cores // jobs).")] = None,
    executor: Annotated[str, typer.Option(help="local (processes) or ray (a Ray task per trial; pip install 'sidechannel[ray]').")] = "local",
    storage: Annotated[Optional[str], typer.Option(help="Optuna storage URL; default sqlite:///{out}/study.db.")] = None,
    study: Annotated[Optional[str], typer.Option(help="Study name; default the problem id.")] = None,
    space: Annotated[Optional[Path], typer.Option(help="Search space, a TOML file ([arch.FAMILY] and [train] tables); default the task's.")] = None,
    pruner: Annotated[str, typer.Option(help="median, halving (successive halving) or none.")] = "median",
    seed: Annotated[int, typer.Option(help="Seed of the sampler and of every trial's data and initialization.")] = 0,
    progress: Annotated[bool, typer.Option(help="Show the study's progress.")] = True,
) -> None:
    """Search the fusion families, their options and the training settings for the lowest validation error; report the best."""
    from sidechannel.datasets import resolve_problem
    from sidechannel.tune import tune as run_tune

    if problem is None and data is None:
        raise UserError("give --problem or --data")
    if seed < 0:
        raise UserError(f"--seed {seed}: must be >= 0")
    p = resolve_problem(problem, None, data)
    path = run_tune(p.id if data is None else problem, out or Path("runs") / f"tune__{p.id}", trials=trials, data=data, steps=steps,
                    timeout=timeout, jobs=jobs, threads=threads, executor=executor, storage=storage, study=study, space=space,
                    pruner=pruner, seed=seed, progress=progress)
    text = path.read_text()
    typer.echo(text.split("Leading trials")[0].rstrip())
    typer.echo(f"report: {path}")
