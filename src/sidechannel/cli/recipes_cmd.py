"""`sidechannel recipes`: the paper's training recipe against the fast one, same time budget."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel.cli import app
from sidechannel.cli.compare_cmd import exit_if_failed
from sidechannel.cli.config_options import given_overrides, override_parameters, with_parameters

# What the recipes are (precision, online, augment, schedule, warmup), what the time budget
# sets (steps, epochs, time_limit, clock, eval_every, checkpoint_every), the options below
# (arch, seed, batch size, sizes, spec) and what a recipe comparison fixes (its generated
# data, on the CPU it measured) are not options here.
_SKIP = (
    "problem",
    "arch",
    "seed",
    "steps",
    "epochs",
    "time_limit",
    "clock",
    "eval_every",
    "checkpoint_every",
    "online",
    "augment",
    "schedule",
    "warmup",
    "precision",
    "data",
    "test_data",
    "device",
    "batch_size",
    "spec",
    "train_size",
    "val_size",
    "test_size",
)


def recipes(
    ctx: typer.Context,
    problem: Annotated[str, typer.Argument(help="Problem id, e.g. 2d-block.")],
    arch: Annotated[list[str], typer.Option(help="Architecture (repeatable), e.g. --arch kernel --arch activation-deconv.")],
    seconds: Annotated[float, typer.Option(help="Budget of every run, in seconds on --clock.")] = 300.0,
    clock: Annotated[
        str, typer.Option(help="What the budget counts: cpu (CPU seconds of the run's process; load-independent) or wall.")
    ] = "cpu",
    seeds: Annotated[str, typer.Option(help="Seeds, e.g. 0,1,2: every recipe and architecture once per seed.")] = "0",
    jobs: Annotated[int, typer.Option(help="Runs at once.")] = 1,
    train_size: Annotated[int, typer.Option(help="The paper recipe's fixed training set (the paper preset's 1,000,000).")] = 1_000_000,
    val_size: Annotated[int, typer.Option(help="Validation examples (the curve, time to the paper's cell).")] = 5_000,
    batch_size: Annotated[int, typer.Option(help="Mini-batch size of every run.")] = 100,
    spec: Annotated[
        Optional[str],
        typer.Option(help="Network instead of the problem's Table I one: a layer string or a name of the problem's networks (efficient)."),
    ] = None,
    test_size: Annotated[int, typer.Option(help="Held-out test examples, evaluated once per run.")] = 5_000,
    threads: Annotated[
        Optional[int], typer.Option(help="Torch CPU threads per run (default: OMP_NUM_THREADS if set, else cores // jobs).")
    ] = None,
    out: Annotated[Optional[Path], typer.Option(help="Folder; default runs/recipes__{problem}. Running again resumes it.")] = None,
    add: Annotated[
        bool,
        typer.Option(
            "--add",
            help="Add these architectures and seeds (same budget and settings) to the recipe comparison already in --out; "
            "its report then covers all of them. Without it a folder holding other runs is refused.",
        ),
    ] = False,
    **fields,
) -> None:
    """Train ARCHs under the paper's recipe and the fast one (online, augment, cosine, bf16), same time budget; write recipes.md."""
    from sidechannel.experiments.launch import check_run_options, parse_seeds
    from sidechannel.experiments.recipes import recipe_comparison, recipe_folders
    from sidechannel.models import parse_arch
    from sidechannel.problems import get_problem

    p = get_problem(problem)
    overrides = given_overrides(ctx, fields, p.id)
    for a in arch:
        parse_arch(a)
    check_run_options(preset="quick", jobs=jobs, threads=threads, executor="local", device="cpu")
    out = out or Path("runs") / f"recipes__{p.id}"
    path = recipe_comparison(
        p.id,
        out,
        archs=arch,
        seconds=seconds,
        seeds=parse_seeds(seeds),
        clock=clock,
        batch_size=batch_size,
        spec=spec,
        train_size=train_size,
        val_size=val_size,
        test_size=test_size,
        threads=threads,
        jobs=jobs,
        overrides=overrides,
        progress=True,
        add=add,
    )
    typer.echo(path.read_text())
    typer.echo(f"wrote {path}")
    exit_if_failed(recipe_folders(out))  # every architecture of the comparison, those --add added to included


# The TrainConfig fields a recipe comparison leaves open, as options for every run.
app.command("recipes")(with_parameters(recipes, override_parameters(_SKIP)))
