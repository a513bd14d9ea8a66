"""The `sidechannel` command line.

Each sub-command lives in its own module of this package and registers itself on `app`.
A `UserError` becomes one line on stderr and exit status 2, without a traceback.

The import rule of this package: a command module imports at its top only what its
options are built from (typer, the TrainConfig dataclass, the presets, numpy); the
library's heavy modules (torch, matplotlib, h5py, the trainer, compare, plots) are
imported inside the command function that uses them. `sidechannel --help` then loads
none of them (tests/test_structure.py keeps them out). The problems (numpy and numba)
are imported here, so that plugins load, and a broken one is reported, as the command
line starts. Measured on the 2-core reference machine under load: `sidechannel --help`
0.6-0.8 s, against 3.4-4.1 s when every command module imported its library at the top.
"""

from __future__ import annotations

import os
import sys

import typer

import sidechannel.problems  # noqa: F401  (loads the plugins; see above)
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


# Sub-command modules register on `app` when imported, in the order --help lists them.
# isort: off
from sidechannel.cli import models_cmd, train_cmd  # noqa: E402,F401
from sidechannel.cli import compare_cmd  # noqa: E402,F401  (compare, reproduce, plot)
from sidechannel.cli import data_cmd  # noqa: E402,F401  (generate, show)
from sidechannel.cli import recipes_cmd  # noqa: E402,F401
from sidechannel.cli import tune_cmd  # noqa: E402,F401
from sidechannel.cli import predict_cmd  # noqa: E402,F401  (predict, evaluate, export, plan)
# isort: on


def main() -> None:
    try:
        _check_utf8(sys.argv[1:])
        app()
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


def _check_utf8(args: list[str]) -> None:
    """Refuse an argument that is not UTF-8 (a file name in another encoding, which
    Python passes on as surrogate escapes): it would fail later, in a report, a dataset
    attribute or a plot title, after work was done."""
    for i, arg in enumerate(args, 1):
        try:
            arg.encode("utf-8")
        except UnicodeEncodeError:
            shown = os.fsencode(arg).decode("utf-8", "backslashreplace")
            raise UserError(
                f"argument {i} '{shown}' is not valid UTF-8; sidechannel takes UTF-8 names only: rename the file or folder"
            ) from None
