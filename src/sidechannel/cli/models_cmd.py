"""`sidechannel models`: the architectures' size table for one network and input shape."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from sidechannel.cli import app, console
from sidechannel.cli.checks import in_range
from sidechannel.cli.paths import output_path
from sidechannel.errors import UserError


def parse_shape(text: str) -> tuple[int, ...]:
    """`"1x20x20"` -> (1, 20, 20)."""
    try:
        shape = tuple(int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"bad shape {text!r}; expected channels x sizes, e.g. 1x20x20 or 1x20x20x20") from None
    if len(shape) not in (3, 4) or min(shape) < 1:
        raise UserError(f"bad shape {text!r}; expected 3 or 4 positive sizes, e.g. 1x20x20 or 1x52x52x34")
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
    main: Annotated[Optional[str], typer.Option(help="Main-channel shape, e.g. 1x20x20 or 1x20x20x20.")] = None,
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
    """Print parameters, forward+backward FLOPs and activation memory per example."""
    import torch

    from sidechannel.fsio import write_text
    from sidechannel.models import build_model, list_models
    from sidechannel.models.summary import model_size
    from sidechannel.outputs import check_output

    in_range("--side", side, 1, 10**6)
    in_range("--out-dim", out_dim, 1, 10**6)
    if json_out is not None:
        check_output(json_out)

    if problem is not None:
        from sidechannel.problems import get_problem, problem_spec

        p = get_problem(problem)
        main_shape, side_dim, out_dim = p.main_shape, p.side_dim, p.out_dim
        spec = problem_spec(p, spec)
        title = f"{p.id}: main {'x'.join(map(str, main_shape))}, side {side_dim}, {spec}"
    else:
        if main is None or side is None or spec is None:
            raise UserError("give --problem, or all of --main, --side and --spec")
        main_shape, side_dim = parse_shape(main), side
        title = f"main {main}, side {side_dim}, {spec}"
    torch.manual_seed(0)
    rows = []
    for name in arch or list_models():
        model = build_model(name, main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec)
        rows.append({"arch": name, **model_size(model).as_dict()})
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
