"""`sidechannel compare`, `reproduce` and `plot`: the paper's comparison (Section V,
Table II, Figs. 9-14) from the command line. Every option is checked before any run
starts or any folder is created."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from sidechannel.cli import app
from sidechannel.cli.config_options import given_overrides, override_parameters, with_parameters
from sidechannel.cli.paths import output_path
from sidechannel.errors import UserError
from sidechannel.experiments.presets import PAPER_PROBLEMS, PRESETS

plot_app = typer.Typer(help="Draw one figure of a finished run or comparison.", no_args_is_help=True)
app.add_typer(plot_app, name="plot")

_PRESETS_HELP = ", ".join(f"{name} ({p.description})" for name, p in PRESETS.items())
_JOBS_HELP = "Runs at once; each gets --threads torch threads, else OMP_NUM_THREADS, else max(1, cores // jobs)."
_SEEDS_HELP = "Comma-separated seeds (of data, order and initialization); several give mean ± std per cell."
# "\[ray]": rich markup would take [ray] for a style tag and drop it from the help.
_EXECUTOR_HELP = "local (a fresh process per run) or ray (a Ray task per run; pip install 'sidechannel\\[ray]')."

# The run options compare and reproduce share, each declared once.
_Seeds = Annotated[str, typer.Option(help=_SEEDS_HELP)]
_Executor = Annotated[str, typer.Option(help=_EXECUTOR_HELP)]
_Device = Annotated[str, typer.Option(help="auto, cpu, cuda, mps, ...")]
_Threads = Annotated[Optional[int], typer.Option(help="Torch CPU threads per run (default: OMP_NUM_THREADS if set, else cores // jobs).")]
_Progress = Annotated[bool, typer.Option(help="Live progress on a terminal; --no-progress (or no terminal): plain lines on stderr.")]
_Add = Annotated[
    bool,
    typer.Option(
        "--add",
        help="Add these runs (other architectures or seeds, same budget) to the comparison already in --out; its report then covers all of them. "
        "Without it a folder holding other runs is refused.",
    ),
]


def exit_if_failed(folders: list[Path]) -> None:
    """Exit status 1 (after the report is written) when a run of these comparison folders
    failed: a script or CI job sees it; the report and failed.json say why."""
    from sidechannel.experiments.compare import failed_runs

    failed, total = failed_runs(folders)
    if failed:
        more = f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""
        typer.echo(
            f"error: {len(failed)} of {total} runs failed, {failed[0]}{more}; the report lists every one; "
            "run the same command again to retry them",
            err=True,
        )
        raise typer.Exit(1)


def _check_runs(*, preset: str, jobs: str, seeds: str, threads: int | None, executor: str, device: str) -> tuple[int, list[int]]:
    """Check the options that every run of a comparison shares, before any starts; the
    number of jobs and the seeds."""
    from sidechannel.experiments.launch import check_run_options, parse_jobs, parse_seeds

    n_jobs = parse_jobs(jobs)
    seed_list = parse_seeds(seeds)
    check_run_options(preset=preset, jobs=n_jobs, threads=threads, executor=executor, device=device)
    return n_jobs, seed_list


# Compare's own --arch, --seeds, --data and --device stand for those fields.
_COMPARE_SKIP = ("problem", "arch", "seed", "data", "device")
# Reproduce runs the paper's problems: no field that names one problem's data or parameters.
_REPRODUCE_SKIP = _COMPARE_SKIP + ("test_data", "problem_params")


def compare(
    ctx: typer.Context,
    problem: Annotated[
        Optional[str], typer.Argument(help="Problem id, e.g. 2d-block; may be left out with --data (the file's problem).")
    ] = None,
    preset: Annotated[str, typer.Option(help=f"Budget: {_PRESETS_HELP}. Every TrainConfig option given below overrides it.")] = "quick",
    arch: Annotated[
        Optional[list[str]],
        typer.Option(
            help="Architectures with options, e.g. activation:hidden=1000 (repeatable); 'paper' (default) is the paper's set, 'all' adds every other registered one."
        ),
    ] = None,
    out: Annotated[
        Optional[Path],
        typer.Option(help="Comparison folder; default runs/compare__{problem}__{preset and overrides}__{seeds}. Running again resumes it."),
    ] = None,
    seeds: _Seeds = "0",
    jobs: Annotated[str, typer.Option(help=_JOBS_HELP)] = "1",
    executor: _Executor = "local",
    data: Annotated[
        Optional[str], typer.Option(help="Dataset file to train on instead of generating (e.g. from `sidechannel import`).")
    ] = None,
    device: _Device = "auto",
    threads: _Threads = None,
    progress: _Progress = True,
    add: _Add = False,
    **fields,
) -> None:
    """Train the baseline and every architecture on PROBLEM under one budget; write report.md."""
    from sidechannel.data import resolve_problem
    from sidechannel.experiments.compare import compare as run_compare
    from sidechannel.experiments.compare import comparison_name

    n_jobs, seed_list = _check_runs(preset=preset, jobs=jobs, seeds=seeds, threads=threads, executor=executor, device=device)
    pid = resolve_problem(problem, None, data, fields["test_data"]).id
    overrides = given_overrides(ctx, fields, pid)
    out = out or Path("runs") / comparison_name(pid, preset, seed_list, overrides)
    run_compare(
        pid,
        out,
        preset=preset,
        archs=arch,
        seeds=seed_list,
        data=data,
        overrides=overrides,
        device=device,
        progress=progress,
        threads=threads,
        jobs=n_jobs,
        executor=executor,
        add=add,
    )
    typer.echo(f"wrote {out / 'report.md'}")
    exit_if_failed([out])


def reproduce(
    ctx: typer.Context,
    problems: Annotated[
        Optional[str], typer.Option(help="Comma-separated problem ids; default the seven of Table II, in its order.")
    ] = None,
    preset: Annotated[
        str, typer.Option(help=f"Budget for every problem: {_PRESETS_HELP}. Every TrainConfig option given below overrides it.")
    ] = "quick",
    out: Annotated[
        Optional[Path], typer.Option(help="Folder; default runs/reproduce__{preset and overrides}__{seeds}. Running again resumes it.")
    ] = None,
    seeds: _Seeds = "0",
    jobs: Annotated[str, typer.Option(help=_JOBS_HELP + " The runs of all problems share the jobs.")] = "1",
    executor: _Executor = "local",
    device: _Device = "auto",
    threads: _Threads = None,
    progress: _Progress = True,
    add: _Add = False,
    table_only: Annotated[
        bool,
        typer.Option(
            "--table-only",
            help="Train nothing: write Table II over the finished comparisons already in --out (--problems picks them; "
            "default every one there), naming each problem left out. Takes no run option.",
        ),
    ] = False,
    **fields,
) -> None:
    """Run `compare` over the paper's problems and write Table II, ours beside the paper's."""
    from sidechannel.experiments.compare import budget_label
    from sidechannel.experiments.launch import parse_problems
    from sidechannel.experiments.reproduce import reproduce as run_reproduce

    if table_only:
        _table_only(ctx, problems, out)
        return
    n_jobs, seed_list = _check_runs(preset=preset, jobs=jobs, seeds=seeds, threads=threads, executor=executor, device=device)
    ids = parse_problems(problems if problems is not None else ",".join(PAPER_PROBLEMS))
    overrides = given_overrides(ctx, fields)
    out = out or Path("runs") / f"reproduce__{budget_label(preset, overrides)}__{'-'.join(map(str, seed_list))}"
    path = run_reproduce(
        ids,
        out,
        preset=preset,
        seeds=seed_list,
        overrides=overrides,
        device=device,
        progress=progress,
        threads=threads,
        jobs=n_jobs,
        executor=executor,
        add=add,
    )
    typer.echo(path.read_text())
    typer.echo(f"wrote {path}")
    exit_if_failed([out / pid for pid in ids])


def _table_only(ctx: typer.Context, problems: str | None, out: Path | None) -> None:
    """`reproduce --table-only`: Table II over what --out holds; a run option is refused, not ignored."""
    from sidechannel.experiments.launch import parse_problems
    from sidechannel.experiments.reproduce import table_only

    given = [
        name for name in ctx.params if name not in ("problems", "out", "table_only") and ctx.get_parameter_source(name).name != "DEFAULT"
    ]
    if given:
        raise UserError(f"--table-only trains nothing and takes no run option; drop --{given[0].replace('_', '-')}")
    if out is None:
        raise UserError("--table-only needs --out, the reproduction folder whose comparisons it tabulates")
    path, skipped = table_only(parse_problems(problems) if problems is not None else None, out)
    typer.echo(path.read_text())
    for line in skipped:
        typer.echo(f"left out: {line}", err=True)
    typer.echo(f"wrote {path}")


app.command("compare")(with_parameters(compare, override_parameters(_COMPARE_SKIP)))
app.command("reproduce")(with_parameters(reproduce, override_parameters(_REPRODUCE_SKIP)))


@plot_app.command("curves")
def plot_curves(
    folder: Annotated[Path, typer.Argument(help="A comparison folder or one run folder.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default FOLDER/learning_curves.png.", parser=output_path)] = None,
) -> None:
    """Fig. 9: learning curves of every run in FOLDER."""
    from sidechannel.experiments import plots
    from sidechannel.outputs import check_output
    from sidechannel.runs import run_dirs, run_inputs

    out = check_output(out or folder / "learning_curves.png", inputs=[p for run in run_dirs(folder) for p in run_inputs(run)])
    path = plots.plot_curves(folder, out)
    typer.echo(f"wrote {path}")


@plot_app.command("maps")
def plot_maps(
    run: Annotated[Path, typer.Argument(help="A run folder of a model with an activation map.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default RUN/maps.png.", parser=output_path)] = None,
    n: Annotated[int, typer.Option(help="Examples to draw.")] = 4,
    seed: Annotated[int, typer.Option(help="Seed of the examples drawn.")] = 0,
) -> None:
    """Figs. 11-14: the learned activation maps for a few side inputs."""
    from sidechannel.experiments import plots
    from sidechannel.outputs import check_output
    from sidechannel.runs import run_inputs

    path = plots.plot_maps(run, check_output(out or run / "maps.png", inputs=run_inputs(run)), n=n, seed=seed)
    typer.echo(f"wrote {path}")


@plot_app.command("regression")
def plot_regression(
    run: Annotated[Path, typer.Argument(help="A finished regression run folder.")],
    out: Annotated[Optional[Path], typer.Option(help="PNG path; default RUN/regression.png.", parser=output_path)] = None,
) -> None:
    """Fig. 10: prediction against ground truth, and the CDF of absolute errors."""
    from sidechannel.experiments import plots
    from sidechannel.outputs import check_output
    from sidechannel.runs import run_inputs

    path = plots.plot_regression(run, check_output(out or run / "regression.png", inputs=run_inputs(run)))
    typer.echo(f"wrote {path}")


@plot_app.command("report")
def plot_report(folder: Annotated[Path, typer.Argument(help="A comparison folder.")]) -> None:
    """Rewrite report.md, the tables and all figures of a comparison folder."""
    from sidechannel.experiments.report import write_report
    from sidechannel.runs import COMPARISON_META, has_comparison

    if not has_comparison(folder):
        raise UserError(f"{folder} is not a comparison folder (no {COMPARISON_META})")
    typer.echo(f"wrote {write_report(folder)}")
