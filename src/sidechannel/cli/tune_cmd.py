"""`sidechannel tune`: an Optuna study over architectures and training settings, on the
validation split (sidechannel.experiments.tune). Every option and the space file are checked before
any folder is created."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel.cli import app
from sidechannel.cli.config_options import given_overrides, override_parameters, with_parameters
from sidechannel.errors import UserError

# The help is rich markup: "\\[" keeps a bracket that would be read as a style tag.
# Tune's own --problem, --data, --steps and --seed stand for those fields; arch is searched.
_SKIP = ("problem", "arch", "seed", "data", "steps")


def tune(
    ctx: typer.Context,
    trials: Annotated[
        int,
        typer.Option(
            help="Trials the study should hold in all (finished, pruned and failed); run the same command again to finish an interrupted study."
        ),
    ],
    problem: Annotated[Optional[str], typer.Option(help="Problem id, e.g. 2d-block (or --data).")] = None,
    data: Annotated[
        Optional[str], typer.Option(help="Dataset file to tune on (its problem); validation and test are its last rows.")
    ] = None,
    out: Annotated[Optional[Path], typer.Option(help="Study folder; default runs/tune__{problem}.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Steps per trial; default the quick preset's.")] = None,
    total_steps: Annotated[
        Optional[int],
        typer.Option(
            help="Training steps the study may spend in all; no trial starts that would go past it (pruned trials spend less, so pruning buys more trials)."
        ),
    ] = None,
    start_from: Annotated[
        str,
        typer.Option(
            help="The trials queued before sampling: known-good (the project's best for the task, then compare's paper set), "
            "paper (compare's set as it runs it) or none (every trial sampled)."
        ),
    ] = "known-good",
    timeout: Annotated[Optional[float], typer.Option(help="Start no trial after this many seconds.")] = None,
    jobs: Annotated[int, typer.Option(help="Trials at once (processes, or Ray tasks in flight at most).")] = 1,
    threads: Annotated[Optional[int], typer.Option(help="Torch threads per trial (default: OMP_NUM_THREADS, else cores // jobs).")] = None,
    executor: Annotated[
        str, typer.Option(help="local (processes) or ray (a Ray task per trial; pip install 'sidechannel\\[ray]').")
    ] = "local",
    storage: Annotated[Optional[str], typer.Option(help="Optuna storage URL; default sqlite:///{out}/study.db.")] = None,
    study: Annotated[Optional[str], typer.Option(help="Study name; default the problem id.")] = None,
    space: Annotated[
        Optional[Path], typer.Option(help="Search space, a TOML file (\\[arch.FAMILY] and \\[train] tables); default the task's.")
    ] = None,
    pruner: Annotated[str, typer.Option(help="median, halving (successive halving) or none.")] = "median",
    seed: Annotated[int, typer.Option(help="Seed of the sampler and of every trial's data and initialization.")] = 0,
    progress: Annotated[bool, typer.Option(help="Live progress on a terminal; --no-progress: plain lines on stderr.")] = True,
    **fields,
) -> None:
    """Search the fusion families, their options and the training settings for the lowest validation error; report the best."""
    from sidechannel.data import resolve_problem
    from sidechannel.experiments.tune import tune as run_tune

    if problem is None and data is None:
        raise UserError("give --problem or --data")
    p = resolve_problem(problem, None, data)
    overrides = given_overrides(ctx, fields, p.id)
    path = run_tune(
        p.id if data is None else problem,
        out or Path("runs") / f"tune__{p.id}",
        trials=trials,
        data=data,
        steps=steps,
        timeout=timeout,
        jobs=jobs,
        threads=threads,
        executor=executor,
        storage=storage,
        study=study,
        space=space,
        pruner=pruner,
        seed=seed,
        overrides=overrides,
        progress=progress,
        total_steps=total_steps,
        start_from=start_from,
    )
    text = path.read_text()
    typer.echo(text.split("Leading trials")[0].rstrip())
    typer.echo(f"wrote {path}")
    if "No trial completed" in text:
        raise typer.Exit(1)  # every trial failed: the report lists why


# TrainConfig's fields as options every trial takes instead of the preset's (the searched
# ones are the space's to choose; a given value is their default).
app.command("tune")(with_parameters(tune, override_parameters(_SKIP)))
