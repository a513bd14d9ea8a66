"""`sidechannel models`: the architectures' size table for one network and input shape."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from sidechannel.cli import app, console
from sidechannel.cli.paths import output_path
from sidechannel.errors import UserError


def parse_shape(text: str) -> tuple[int, ...]:
    """A grid shape, as in dataset files: `"20x20"` -> (20, 20), `"52x52x34"` -> (52, 52, 34).

    No channel axis (the module's input, (1, *grid), is built from it): a leading 1, the
    form this option took before 0.3 (`1x20x20`), is refused with the fix; a grid whose
    first side is 1 has no room for a convolution anyway."""
    try:
        shape = tuple(int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"bad shape {text!r}; expected the grid's sizes, e.g. 20x20 or 52x52x34") from None
    if shape[0] == 1:
        fix = f": give {'x'.join(map(str, shape[1:]))}" if len(shape) in (3, 4) else ""
        raise UserError(f"bad shape {text!r}: it starts with 1, a channel axis; --main is the grid alone, as in dataset files{fix}")
    if len(shape) not in (2, 3) or min(shape) < 1:
        raise UserError(f"bad shape {text!r}; expected the grid's 2 or 3 positive sizes, e.g. 20x20 or 52x52x34")
    return shape


def _human(value: float, unit: str = "") -> str:
    for prefix in ("", "K", "M", "G", "T"):
        if abs(value) < 1000:
            return f"{value:.3g}{prefix}{unit}"
        value /= 1000
    return f"{value:.3g}P{unit}"


@app.command()
def models(
    problem: Annotated[Optional[str], typer.Option(help="Take shapes and spec from this problem (e.g. 2d-block).")] = None,
    data: Annotated[
        Optional[Path], typer.Option(help="Take shapes and spec from this dataset file's problem (`sidechannel import` or `generate`).")
    ] = None,
    main: Annotated[Optional[str], typer.Option(help="Grid shape, no channel axis: e.g. 20x20 or 52x52x34.")] = None,
    side: Annotated[Optional[int], typer.Option(help="Side-channel size d.")] = None,
    spec: Annotated[
        Optional[str],
        typer.Option(
            help="Layers in the paper's notation, e.g. C3/50-M2-C4/30-M2-F100-F100, or with --problem a name of its networks (efficient)."
        ),
    ] = None,
    out_dim: Annotated[int, typer.Option(help="Outputs: classes, or 1 for regression.")] = 2,
    arch: Annotated[
        Optional[list[str]], typer.Option(help="Architectures with options, e.g. activation:hidden=10 (repeatable; default all).")
    ] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Also write the table as JSON here.", parser=output_path)] = None,
) -> None:
    """Print parameters, forward+backward FLOPs and activation memory per example, for a
    problem (--problem), a dataset file's problem (--data) or a grid (--main, --side, --spec)."""
    import torch

    from sidechannel.fsio import write_text
    from sidechannel.models import build_model, list_models
    from sidechannel.models.registry import model_class, warn_flat_grid
    from sidechannel.models.spec import resolve_spec
    from sidechannel.models.summary import model_size
    from sidechannel.outputs import check_output

    if json_out is not None:
        check_output(json_out)

    if problem is not None and data is not None:
        raise UserError("give --problem or --data, not both: a dataset file names its problem")
    if (problem is not None or data is not None) and (main is not None or side is not None):
        raise UserError("--main and --side come from the problem with --problem or --data; give either, not both")
    if problem is not None or data is not None:
        from sidechannel.problems import get_problem, problem_spec

        if data is not None:
            from sidechannel.data import open_dataset

            with open_dataset(data) as ds:
                p = ds.problem
        else:
            p = get_problem(problem)
        side_dim, out_dim = p.side_dim, p.out_dim
        grid, spec = p.grid_shape, problem_spec(p, spec)
        title = f"{p.id}: grid {'x'.join(map(str, grid))}, side {side_dim}, {spec}"
    else:
        if main is None or side is None or spec is None:
            raise UserError("give --problem, --data FILE, or all of --main, --side and --spec")
        grid, side_dim = parse_shape(main), side
        title = f"grid {main}, side {side_dim}, {spec}"
    main_shape = (1, *grid)  # the module's input, channel first
    torch.manual_seed(0)
    # All of them: those that need a convolution (sidechannel.models.base) only where the spec has one.
    convolves = resolve_spec(spec, main_shape).has_conv
    rows = []
    for name in arch or [n for n in list_models() if convolves or not model_class(n).needs_conv]:
        model = build_model(name, main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        rows.append({"arch": name, **model_size(model).as_dict()})
    warn_flat_grid(main_shape, spec)
    table = Table(title=title)
    for col in ("architecture", "parameters", "FLOPs/example (fwd+bwd)", "activation memory/example"):
        table.add_column(col, justify="left" if col == "architecture" else "right")
    for r in rows:
        table.add_row(r["arch"], f"{r['params']:,}", _human(r["flops_per_example"]), _human(r["activation_bytes_per_example"], "B"))
    console().print(table)
    if json_out is not None:
        write_text(json_out, json.dumps({"title": title, "rows": rows}, indent=2) + "\n")
        typer.echo(f"wrote {json_out}")


@app.command()
def problems() -> None:
    """List the registered problems: shapes, task, target range, the paper's network and
    the names of the problem's other networks (`--spec NAME`)."""
    from sidechannel.problems import get_problem, list_problems

    table = Table(title="problems (paper Table I)")
    for col in ("id", "name", "main channel", "side", "task", "target range", "network (Table I)", "named (--spec NAME)"):
        table.add_column(col)
    for pid in list_problems():
        p = get_problem(pid)
        lo, hi = p.target_range
        table.add_row(
            pid,
            p.name,
            "x".join(map(str, p.grid_shape)),
            str(p.side_dim),
            p.task.name,
            f"{p.num_classes} classes" if p.task.classification else f"[{lo:g}, {hi:g}]",
            p.spec,
            ", ".join(p.specs) or "-",
        )
    console().print(table)


@app.command()
def architectures() -> None:
    """List the registered architectures and their options with defaults."""
    from sidechannel.models import list_models, model_options
    from sidechannel.models.registry import model_class

    table = Table(title="architectures")
    for col in ("name", "options (defaults)", "summary"):
        table.add_column(col)
    for name in list_models():
        doc = sys.modules[model_class(name).__module__].__doc__ or ""
        summary = " ".join(doc.split("\n\n")[0].split())
        opts = ", ".join(f"{k}={v!r}" for k, v in model_options(name).items()) or "-"
        table.add_row(name, opts, summary)
    console().print(table)
