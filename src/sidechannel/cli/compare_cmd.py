"""`sidechannel compare`, `reproduce` and `plot`: the paper's comparison (Section V,
Table II, Figs. 9-14) from the command line. Every option is checked before any run
starts or any folder is created."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel import plots
from sidechannel.cli import app
from sidechannel.compare import PAPER_PROBLEMS, PRESETS, check_run_options, comparison_name, parse_problems, parse_seeds
from sidechannel.compare import compare as run_compare
from sidechannel.compare import reproduce as run_reproduce
from sidechannel.datasets import resolve_problem
from sidechannel.errors import UserError
from sidechannel.problems import get_problem
from sidechannel.report import write_report

plot_app = typer.Typer(help="Draw one figure of a finished run or comparison.", no_args_is_help=True)
app.add_typer(plot_app, name="plot")

_PRESETS_HELP = ", ".join(f"{name} ({p.description})" for name, p in PRESETS.items())
_JOBS_HELP = "Runs at once; each gets max(1, cores // jobs) torch threads unless --threads is given."
_SEEDS_HELP = "Comma-separated seeds (of data, order and initialization); several give mean ± std per cell."
_EXECUTOR_HELP = "local (a fresh process per run) or ray (a Ray task per run; pip install 'sidechannel[ray]')."


def parse_jobs(text: str) -> int:
    if not re.fullmatch(r"\s*\d+\s*", text) or int(text) < 1:
        raise UserError(f"--jobs {text}: runs at once must be an integer >= 1")
    return int(text)


def _overrides(**values) -> dict:
    return {k: v for k, v in values.items() if v is not None}


@app.command()
def compare(
    problem: Annotated[Optional[str], typer.Argument(help="Problem id, e.g. 2d-block; may be left out with --data (the file's problem).")] = None,
    preset: Annotated[str, typer.Option(help=f"Budget: {_PRESETS_HELP}.")] = "quick",
    arch: Annotated[Optional[list[str]], typer.Option(help="Architectures with options, e.g. activation:hidden=1000 (repeatable); 'paper' (default) is the paper's set, 'all' adds every other registered one.")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Comparison folder; default runs/compare__{problem}__{preset}__{seeds}. Running again resumes it.")] = None,
    seeds: Annotated[str, typer.Option(help=_SEEDS_HELP)] = "0",
    jobs: Annotated[str, typer.Option(help=_JOBS_HELP)] = "1",
    executor: Annotated[str, typer.Option(help=_EXECUTOR_HELP)] = "local",
    data: Annotated[Optional[str], typer.Option(help="Dataset file to train on instead of generating (e.g. from `sidechannel import`).")] = None,
    test_data: Annotated[Optional[str], typer.Option(help="Held-out test file; default: the last --test-size rows of --data.")] = None,
    test_size: Annotated[Optional[int], typer.Option(help="Test pool size; default the preset's, at most a fifth of a --data file.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Override the preset's step budget.")] = None,
    time_limit: Annotated[Optional[float], typer.Option(help="Override the preset's seconds per run.")] = None,
    batch_size: Annotated[Optional[int], typer.Option(help="Override the preset's batch size.")] = None,
    spec: Annotated[Optional[str], typer.Option(help="Network for every architecture instead of the problem's Table I one.")] = None,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda, mps, ...")] = "auto",
    threads: Annotated[Optional[int], typer.Option(help="Torch CPU threads per run (default: cores // jobs).")] = None,
    progress: Annotated[bool, typer.Option(help="Show the progress of the runs.")] = True,
) -> None:
    """Train the baseline and every architecture on PROBLEM under one budget; write report.md."""
    n_jobs = parse_jobs(jobs)
    seed_list = parse_seeds(seeds)
    check_run_options(preset=preset, jobs=n_jobs, threads=threads, executor=executor, device=device)
    pid = resolve_problem(problem, None, data, test_data).id
    out = out or Path("runs") / comparison_name(pid, preset, seed_list)
    overrides = _overrides(steps=steps, time_limit=time_limit, batch_size=batch_size, spec=spec, test_data=test_data, test_size=test_size)
    run_compare(pid, out, preset=preset, archs=arch, seeds=seed_list, data=data, overrides=overrides, device=device,
                progress=progress, threads=threads, jobs=n_jobs, executor=executor)
    typer.echo(f"report: {out / 'report.md'}")


@app.command()
def reproduce(
    problems: Annotated[Optional[str], typer.Option(help="Comma-separated problem ids; default the seven of Table II, in its order.")] = None,
    preset: Annotated[str, typer.Option(help=f"Budget for every problem: {_PRESETS_HELP}.")] = "quick",
    out: Annotated[Optional[Path], typer.Option(help="Folder; default runs/reproduce__{preset}__{seeds}. Running again resumes it.")] = None,
    seeds: Annotated[str, typer.Option(help=_SEEDS_HELP)] = "0",
    jobs: Annotated[str, typer.Option(help=_JOBS_HELP + " The runs of all problems share the jobs.")] = "1",
    executor: Annotated[str, typer.Option(help=_EXECUTOR_HELP)] = "local",
    steps: Annotated[Optional[int], typer.Option(help="Override the preset's step budget.")] = None,
    time_limit: Annotated[Optional[float], typer.Option(help="Override the preset's seconds per run.")] = None,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda, mps, ...")] = "auto",
    threads: Annotated[Optional[int], typer.Option(help="Torch CPU threads per run (default: cores // jobs).")] = None,
    progress: Annotated[bool, typer.Option(help="Show the progress of the runs.")] = True,
) -> None:
    """Run `compare` over the paper's problems and write Table II, ours beside the paper's."""
    n_jobs = parse_jobs(jobs)
    seed_list = parse_seeds(seeds)
    check_run_options(preset=preset, jobs=n_jobs, threads=threads, executor=executor, device=device)
    ids = parse_problems(problems if problems is not None else ",".join(PAPER_PROBLEMS))
    out = out or Path("runs") / f"reproduce__{preset}__{'-'.join(map(str, seed_list))}"
    path = run_reproduce(ids, out, preset=preset, seeds=seed_list, overrides=_overrides(steps=steps, time_limit=time_limit),
                         device=device, progress=progress, threads=threads, jobs=n_jobs, executor=executor)
    typer.echo(path.read_text())


@plot_app.command("curves")
def plot_curves(
    folder: Annotated[Path, typer.Argument(help="A comparison folder or one run folder.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default FOLDER/learning_curves.png.")] = None,
) -> None:
    """Fig. 9: learning curves of every run in FOLDER."""
    typer.echo(plots.plot_curves(folder, out or folder / "learning_curves.png"))


@plot_app.command("maps")
def plot_maps(
    run: Annotated[Path, typer.Argument(help="A run folder of a model with an activation map.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default RUN/maps.png.")] = None,
    n: Annotated[int, typer.Option(help="Examples to draw.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the examples drawn.")] = 0,
) -> None:
    """Figs. 11-14: the learned activation maps for a few side inputs."""
    typer.echo(plots.plot_maps(run, out or run / "maps.png", n=n, seed=seed))


@plot_app.command("regression")
def plot_regression(
    run: Annotated[Path, typer.Argument(help="A finished regression run folder.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default RUN/regression.png.")] = None,
) -> None:
    """Fig. 10: prediction against ground truth, and the CDF of absolute errors."""
    typer.echo(plots.plot_regression(run, out or run / "regression.png"))


@plot_app.command("report")
def plot_report(folder: Annotated[Path, typer.Argument(help="A comparison folder.")]) -> None:
    """Rewrite report.md, the tables and all figures of a comparison folder."""
    if not (folder / "compare.json").exists():
        raise UserError(f"{folder} is not a comparison folder (no compare.json)")
    typer.echo(write_report(folder))
