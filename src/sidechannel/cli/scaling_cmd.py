"""`sidechannel scaling`: how a problem's test error scales with CPU time for a few
architectures (sidechannel.experiments.scaling). Every option is checked before any run
starts or any folder is created."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel.cli import app
from sidechannel.cli.compare_cmd import exit_if_failed
from sidechannel.experiments.presets import PRESETS

_TIMED = ", ".join(name for name, p in PRESETS.items() if p.default.cpu_seconds is not None)


@app.command("scaling")
def scaling(
    problem: Annotated[str, typer.Argument(help="Problem id, e.g. col2d-v.")],
    arch: Annotated[list[str], typer.Option(help="Architecture (repeatable), e.g. --arch kernel --arch activation-deconv.")],
    budgets: Annotated[
        str,
        typer.Option(
            help="CPU seconds per run, comma-separated: at least 3, the largest at least 8 times the smallest, e.g. 225,900,1800."
        ),
    ],
    preset: Annotated[str, typer.Option(help=f"Budget of every run but its CPU seconds; one in CPU seconds: {_TIMED}.")] = "long",
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds: every architecture once per seed and budget.")] = "0",
    jobs: Annotated[
        str, typer.Option(help="Runs at once, over all budgets; torch threads each: --threads, else OMP_NUM_THREADS, else cores // jobs.")
    ] = "1",
    threads: Annotated[Optional[int], typer.Option(help="Torch threads per run (default: OMP_NUM_THREADS, else cores // jobs).")] = None,
    out: Annotated[
        Optional[Path],
        typer.Option(
            help="Folder, one comparison folder per budget inside; default runs/scaling__{problem}__{preset}__{seeds}. Running again resumes it."
        ),
    ] = None,
    reuse: Annotated[
        Optional[Path],
        typer.Option(
            help="A finished comparison of PROBLEM under the same preset (e.g. results/table2-long/3d-block-paperbase-v1) "
            "whose CPU seconds are one of the budgets: its runs of these architectures are copied, not trained again."
        ),
    ] = None,
    progress: Annotated[bool, typer.Option(help="Live progress on a terminal; --no-progress: plain lines on stderr.")] = True,
) -> None:
    """Train ARCHs on PROBLEM at each CPU-second budget; fit error = a * t^(-b) per architecture; write scaling.md."""
    from sidechannel.experiments.launch import check_run_options, parse_jobs, parse_seeds
    from sidechannel.experiments.scaling import check_reuse, check_scaling, scaling_folders
    from sidechannel.experiments.scaling import scaling as run_scaling

    n_jobs = parse_jobs(jobs)
    seed_list = parse_seeds(seeds)
    check_run_options(preset=preset, jobs=n_jobs, threads=threads, executor="local", device="cpu")
    p, budget_list = check_scaling(problem, archs=arch, budgets=budgets, preset=preset)
    if reuse is not None:
        check_reuse(reuse, p, budget_list, preset)
    out = out or Path("runs") / f"scaling__{p.id}__{preset}__{'-'.join(map(str, seed_list))}"
    path = run_scaling(
        p.id,
        out,
        archs=arch,
        budgets=budget_list,
        preset=preset,
        seeds=seed_list,
        jobs=n_jobs,
        threads=threads,
        progress=progress,
        reuse=reuse,
    )
    typer.echo(path.read_text())
    typer.echo(f"wrote {path}")
    exit_if_failed(scaling_folders(out, budget_list))
