"""`sidechannel train`, `compare`, `reproduce` and `plot`: the tool's main job."""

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

plot_app = typer.Typer(help="Draw one figure of a finished run or comparison.", no_args_is_help=True)
app.add_typer(plot_app, name="plot")


def _problem_params(problem, items: list[str] | None) -> dict:
    from sidechannel.problems.base import parse_params
    from sidechannel.problems.imported import ImportedProblem

    if items and isinstance(problem, ImportedProblem):
        raise UserError(f"problem {problem.id} is imported data and takes no --param")
    return parse_params(problem.id, items) if items else {}


def train_command(
    out: Annotated[Optional[Path], typer.Option(help="Run folder; default runs/{problem}__{arch}__{seed}__{time}.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from its checkpoint.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    **fields,
) -> None:
    """Train one architecture on one problem (see `compare` for all of them)."""
    from sidechannel.compare import run_name
    from sidechannel.data import resolve_problem
    from sidechannel.train import train

    # Without --problem: the --data file's problem, else the config's default one.
    problem = resolve_problem(fields["problem"] or (None if fields["data"] else TrainConfig.problem), None,
                              fields["data"], fields["test_data"])
    fields["problem"] = problem.id
    fields["problem_params"] = _problem_params(problem, fields["problem_params"])
    fields["error_levels"] = tuple(fields["error_levels"] or ())
    cfg = TrainConfig(**fields)
    if out is None:
        if resume:
            raise UserError("--resume needs --out, the run folder to continue")
        out = Path("runs") / f"{run_name(problem.id, cfg.arch, cfg.seed)}__{int(time.time())}"
    summary = train(cfg, out, resume=resume, progress=progress)
    typer.echo(json.dumps(summary, indent=2))
    typer.echo(f"run folder: {out}")


def _train_parameters() -> list:
    """TrainConfig's fields as options; --problem may be left out when --data names one."""
    params = config_parameters(TrainConfig, rename={"problem_params": "param"})
    problem_help = (f"Problem id (see `sidechannel problems`); default: the --data file's problem, else {TrainConfig.problem}. "
                    "The latest version if given without one.")
    option = Annotated[Optional[str], typer.Option("--problem", help=problem_help)]
    return [p.replace(default=None, annotation=option) if p.name == "problem" else p for p in params]


app.command("train")(with_parameters(train_command, _train_parameters()))


@app.command()
def compare(
    problem: Annotated[Optional[str], typer.Argument(help="Problem id, e.g. 2d-block; may be left out with --data (the file's problem).")] = None,
    preset: Annotated[str, typer.Option(help="Budget: quick (minutes on a CPU) or paper (long, for a GPU).")] = "quick",
    arch: Annotated[Optional[list[str]], typer.Option(help="Architectures with options, e.g. activation:hidden=1000 (repeatable); 'paper' (default) is the paper's set, 'all' adds every other registered one.")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Comparison folder; default runs/compare__{problem}__{preset}__{seed}. Running again resumes it.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of data, order and initialization.")] = 0,
    data: Annotated[Optional[str], typer.Option(help="Dataset file to train on instead of generating (e.g. from `sidechannel import`).")] = None,
    test_data: Annotated[Optional[str], typer.Option(help="Held-out test file; default: the last --test-size rows of --data.")] = None,
    test_size: Annotated[Optional[int], typer.Option(help="Test pool size; default the preset's, at most a fifth of a --data file.")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Override the preset's step budget.")] = None,
    time_limit: Annotated[Optional[float], typer.Option(help="Override the preset's seconds per run.")] = None,
    batch_size: Annotated[Optional[int], typer.Option(help="Override the preset's batch size.")] = None,
    spec: Annotated[Optional[str], typer.Option(help="Network for every architecture instead of the problem's Table I one.")] = None,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda, mps, ...")] = "auto",
    threads: Annotated[Optional[int], typer.Option(help="Torch CPU threads per run (default: torch's choice).")] = None,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
) -> None:
    """Train the baseline and every architecture on PROBLEM under one budget; write report.md."""
    from sidechannel.compare import compare as run_compare
    from sidechannel.data import resolve_problem

    pid = resolve_problem(problem, None, data, test_data).id
    out = out or Path("runs") / f"compare__{pid}__{preset}__{seed}"
    overrides = {"steps": steps, "time_limit": time_limit, "batch_size": batch_size, "spec": spec, "test_data": test_data, "test_size": test_size}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    run_compare(pid, out, preset=preset, archs=arch, seed=seed, data=data, overrides=overrides, device=device, progress=progress, threads=threads)
    typer.echo(f"report: {out / 'report.md'}")


@app.command()
def reproduce(
    problems: Annotated[Optional[str], typer.Option(help="Comma-separated problem ids; default all seven of the paper.")] = None,
    preset: Annotated[str, typer.Option(help="Budget preset for every problem.")] = "quick",
    out: Annotated[Optional[Path], typer.Option(help="Folder; default runs/reproduce__{preset}__{seed}.")] = None,
    seed: Annotated[int, typer.Option(help="Seed.")] = 0,
    steps: Annotated[Optional[int], typer.Option(help="Override the preset's step budget.")] = None,
    device: Annotated[str, typer.Option(help="auto, cpu, cuda, mps, ...")] = "auto",
    threads: Annotated[Optional[int], typer.Option(help="Torch CPU threads per run.")] = None,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
) -> None:
    """Run `compare` over the paper's problems and write Table II, ours beside the paper's."""
    from sidechannel.compare import compare as run_compare
    from sidechannel.problems import get_problem, list_problems
    from sidechannel.report import write_table2

    ids = [get_problem(p.strip()).id for p in problems.split(",")] if problems else [
        p for p in list_problems() if get_problem(p).paper_errors and not get_problem(p).variant_of
    ]  # the paper's seven problems; named variants (e.g. *-paperbase) only when asked for
    out = out or Path("runs") / f"reproduce__{preset}__{seed}"
    overrides = {"steps": steps} if steps is not None else {}
    folders = []
    for pid in ids:
        folders.append(out / pid)
        run_compare(pid, out / pid, preset=preset, seed=seed, overrides=overrides, device=device, progress=progress, threads=threads)
    path = write_table2(folders, out / "table2.md")
    typer.echo(path.read_text())


@plot_app.command("curves")
def plot_curves(
    folder: Annotated[Path, typer.Argument(help="A comparison folder or one run folder.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default FOLDER/learning_curves.png.")] = None,
) -> None:
    """Fig. 9: learning curves of every run in FOLDER."""
    from sidechannel import plots

    typer.echo(plots.plot_curves(folder, out or folder / "learning_curves.png"))


@plot_app.command("maps")
def plot_maps(
    run: Annotated[Path, typer.Argument(help="A run folder of a model with an activation map.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default RUN/maps.png.")] = None,
    n: Annotated[int, typer.Option(help="Examples to draw.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the examples drawn.")] = 0,
) -> None:
    """Figs. 11-14: the learned activation maps for a few side inputs."""
    from sidechannel import plots

    typer.echo(plots.plot_maps(run, out or run / "maps.png", n=n, seed=seed))


@plot_app.command("regression")
def plot_regression(
    run: Annotated[Path, typer.Argument(help="A finished regression run folder.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default RUN/regression.png.")] = None,
) -> None:
    """Fig. 10: prediction against ground truth, and the CDF of absolute errors."""
    from sidechannel import plots

    typer.echo(plots.plot_regression(run, out or run / "regression.png"))


@plot_app.command("report")
def plot_report(folder: Annotated[Path, typer.Argument(help="A comparison folder.")]) -> None:
    """Rewrite report.md, the tables and all figures of a comparison folder."""
    from sidechannel.report import write_report

    if not (folder / "compare.json").exists():
        raise UserError(f"{folder} is not a comparison folder (no compare.json)")
    typer.echo(write_report(folder))
