"""The `sidechannel` command line.

Each sub-command lives in its own module of this package and registers itself on `app`.
A `UserError` becomes one line on stderr and exit status 2, without a traceback.
"""

from __future__ import annotations

import sys

import typer

from sidechannel.errors import UserError

app = typer.Typer(
    help="CNNs with side-channel inputs (Zhou & Hauser, ICRA 2017): models, problems, comparisons.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)



def console():
    """A rich console; when output is not a terminal, wide enough that tables are not cut."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=200)


@app.callback()
def _root() -> None:
    """CNNs with side-channel inputs (Zhou & Hauser, ICRA 2017)."""


# Sub-command modules register on `app` when imported.
from sidechannel.cli import models_cmd, train_cmd  # noqa: E402,F401
from sidechannel.cli import compare_cmd  # noqa: E402,F401  (compare, reproduce, plot)
from sidechannel.cli import data_cmd  # noqa: E402,F401  (generate, show)
from sidechannel.cli import recipes_cmd  # noqa: E402,F401
from sidechannel.cli import tune_cmd  # noqa: E402,F401
from sidechannel.cli import predict_cmd  # noqa: E402,F401  (predict, evaluate, export, plan)


def main() -> None:
    try:
        app()
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
