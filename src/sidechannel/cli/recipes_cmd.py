"""`sidechannel recipes`: the paper's training recipe against the fast one, same wall time."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel.cli import app
from sidechannel.errors import UserError


@app.command()
def recipes(
    problem: Annotated[str, typer.Argument(help="Problem id, e.g. 2d-block.")],
    arch: Annotated[list[str], typer.Option(help="Architecture (repeatable), e.g. --arch kernel --arch activation-deconv.")],
    seconds: Annotated[float, typer.Option(help="Wall-clock budget of every run, in seconds.")] = 300.0,
    batch_size: Annotated[int, typer.Option(help="Mini-batch size of every run.")] = 100,
    spec: Annotated[Optional[str], typer.Option(help="Network instead of the problem's Table I one.")] = None,
    test_size: Annotated[int, typer.Option(help="Held-out test examples.")] = 5_000,
    threads: Annotated[int, typer.Option(help="Torch CPU threads per run.")] = 1,
    out: Annotated[Optional[Path], typer.Option(help="Folder; default runs/recipes__{problem}. Running again resumes it.")] = None,
) -> None:
    """Train ARCHs under the paper's recipe and the fast one (online, augment, cosine, bf16), same wall time; write recipes.md."""
    from sidechannel.models import parse_arch
    from sidechannel.problems import get_problem
    from sidechannel.recipes import recipe_comparison

    p = get_problem(problem)
    for a in arch:
        parse_arch(a)
    for name, value in (("batch_size", batch_size), ("test_size", test_size), ("threads", threads)):
        if value < 1:
            raise UserError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    path = recipe_comparison(p.id, out or Path("runs") / f"recipes__{p.id}", archs=arch, seconds=seconds, batch_size=batch_size,
                             spec=spec, test_size=test_size, threads=threads)
    typer.echo(path.read_text())
    typer.echo(f"report: {path}")
