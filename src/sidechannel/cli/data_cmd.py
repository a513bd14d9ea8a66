"""`sidechannel generate` (dataset files) and `sidechannel show` (pictures of samples)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from sidechannel.cli import app
from sidechannel.cli.paths import output_path
from sidechannel.errors import UserError
from sidechannel.limits import MAX_CHUNK, MAX_EXAMPLES, MAX_WORKERS

_PARAM_HELP = "Generator parameter key=value, e.g. num_boxes=4 or box_size=2,5 (repeatable; see the problem's spec)."


def _problem(problem: str, params: Optional[list[str]]):
    from sidechannel.problems import get_problem
    from sidechannel.problems.base import parse_params

    return get_problem(problem, **parse_params(problem, params or []))


@app.command()
def generate(
    problem: Annotated[str, typer.Argument(help="Problem id, e.g. 2d-block-v1 (or 2d-block for the latest version).")],
    n: Annotated[int, typer.Option("--n", help=f"Number of examples (1 to {MAX_EXAMPLES:,}).")],
    out: Annotated[Path, typer.Option(help="HDF5 file to write (replaced atomically when done).", parser=output_path)],
    seed: Annotated[int, typer.Option(help="Seed (>= 0); the file depends only on problem, parameters, seed and chunk.")] = 0,
    workers: Annotated[int, typer.Option(help=f"Generator processes (1 to {MAX_WORKERS}).")] = 2,
    chunk: Annotated[
        int, typer.Option(help=f"Examples per generator chunk, 1 to {MAX_CHUNK:,} (each chunk has its own derived seed).")
    ] = 4096,
    param: Annotated[Optional[list[str]], typer.Option(help=_PARAM_HELP)] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Write N labelled examples of PROBLEM to a dataset file."""
    from sidechannel.data import write_dataset
    from sidechannel.outputs import check_output

    check_output(out)
    p = _problem(problem, param)
    start = time.perf_counter()
    write_dataset(out, p, n, seed, chunk=chunk, workers=workers, progress=progress)
    seconds = time.perf_counter() - start
    size = out.stat().st_size
    typer.echo(
        f"wrote {n:,} examples of {p.id} to {out} ({size / 1e6:.1f} MB, {size / n:.0f} bytes/example) "
        f"in {seconds:.1f} s ({n / seconds:,.0f} examples/s)"
    )


@app.command()
def show(
    problem: Annotated[str, typer.Argument(help="Problem id, e.g. 2d-block-v1.")],
    n: Annotated[int, typer.Option("--n", help="Number of samples (1 to 64).")] = 6,
    seed: Annotated[int, typer.Option(help="Seed of the samples (>= 0).")] = 0,
    out: Annotated[Optional[Path], typer.Option(help="PNG to write (default: PROBLEM_ID.png here).", parser=output_path)] = None,
    data: Annotated[Optional[Path], typer.Option(help="Show the first rows of this dataset file instead of new samples.")] = None,
    param: Annotated[Optional[list[str]], typer.Option(help=_PARAM_HELP)] = None,
) -> None:
    """Save a PNG of a few samples: grid, segment or path, and label (paper Figs. 6, 8)."""
    from matplotlib.figure import Figure

    from sidechannel.fsio import save_figure
    from sidechannel.outputs import check_output

    if out is not None:
        check_output(out, inputs=[data])
    if data is not None:
        from sidechannel.data import open_dataset

        if param:
            raise UserError("--param does not apply with --data: the file's metadata gives the parameters")
        with open_dataset(data, problem) as ds:
            p = ds.problem
            batch = ds.read(0, n)
        subtitle = f"first {len(batch)} rows of {data.name}"
    else:
        p = _problem(problem, param)
        batch = p.generate(n, np.random.default_rng(seed))
        subtitle = f"seed {seed}"
    out = check_output(out or Path(f"{p.id}.png"), inputs=[data])
    cols = min(len(batch), 3)
    rows = math.ceil(len(batch) / cols)
    fig = Figure(figsize=(3.3 * cols, 3.7 * rows + 0.4), layout="constrained")
    fig.get_layout_engine().set(hspace=0.06)  # room between a panel's start/goal caption and the title below it
    for i in range(len(batch)):
        ax = fig.add_subplot(rows, cols, i + 1, **p.axes_kwargs())
        p.draw(ax, batch, i)
    fig.suptitle(f"{p.name} ({p.id}), {subtitle}")
    save_figure(fig, out, dpi=110)
    typer.echo(f"wrote {out}")


@app.command("import")
def import_(
    name: Annotated[str, typer.Option(help="Your problem's name (letters, digits, . _ -); not a registered problem's id.")],
    task: Annotated[str, typer.Option(help="classification (integer labels 0, 1, ...) or regression (values).")],
    out: Annotated[Path, typer.Option(help="HDF5 file to write (only once every check has passed).", parser=output_path)],
    main: Annotated[
        Optional[Path],
        typer.Option(
            help=".npy of occupancy grids, (n, h, w) or (n, l, w, h) with no channel axis ((n, 1, h, w) is refused: give main[:, 0]), 0/1 of an integer or bool dtype."
        ),
    ] = None,
    side: Annotated[Optional[Path], typer.Option(help=".npy of side-channel vectors, (n, d).")] = None,
    target: Annotated[Optional[Path], typer.Option(help=".npy of targets, (n,): class labels or values.")] = None,
    npz: Annotated[
        Optional[Path], typer.Option(help="One .npz holding arrays main, side and target, instead of the three .npy files.")
    ] = None,
    classes: Annotated[Optional[int], typer.Option(help="Number of classes (default: measured, largest label + 1).")] = None,
    target_range: Annotated[Optional[str], typer.Option(help="Regression target range LOW,HIGH (default: measured min and max).")] = None,
    side_range: Annotated[
        Optional[list[str]],
        typer.Option(
            help="Side-channel range LOW,HIGH: once for every entry, or once per entry in order (default: measured). The network sees it mapped to [-1, 1]."
        ),
    ] = None,
    spec: Annotated[
        Optional[str],
        typer.Option(
            help="The problem's network in the paper's notation (default: derived from the grid shape, sidechannel.models.default_spec; a grid with a side below 3 needs one)."
        ),
    ] = None,
) -> None:
    """Write your own arrays as a self-describing dataset file, to train and compare on.

    A grid is (h, w) or (l, w, h) with no channel axis, in these arrays as in every file,
    the Predictor and exported models; only the torch module takes (B, 1, *grid)."""
    from sidechannel.data import import_arrays, load_arrays
    from sidechannel.models.registry import warn_flat_grid
    from sidechannel.outputs import check_output

    check_output(out, inputs=[main, side, target, npz])
    arrays = load_arrays(main, side, target, npz)
    p = import_arrays(out, *arrays, name=name, task=task, classes=classes, target_range=target_range, side_range=side_range, spec=spec)
    warn_flat_grid(p.main_shape, p.spec)
    kind = p.task.targets(p.num_classes, p.target_range)
    measured = f"; measured from the data: {', '.join(p.measured)}" if p.measured else ""
    typer.echo(
        f"wrote {len(arrays[2]):,} examples of {p.id} to {out}: grid {'x'.join(map(str, p.grid_shape))}, side {p.side_dim}, "
        f"{p.task} ({kind}), network {p.spec}{measured}"
    )
