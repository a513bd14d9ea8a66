"""The `sidechannel` command line.

Each sub-command lives in its own module of this package and registers itself on `app`.
A `UserError` becomes one line on stderr and exit status 2, without a traceback; so does
a value typer itself refuses (`--steps abc`, an unknown or missing option), instead of
its usage box.

The import rule of this package: a command module imports at its top only what its
options are built from (typer, the TrainConfig dataclass, the presets, numpy); the
library's heavy modules (torch, matplotlib, h5py, the trainer, compare, plots) are
imported inside the command function that uses them. `sidechannel --help` then loads
none of them (tests/core/test_structure.py keeps them out; the start-up time it saves is
in docs/guides/speed.md). The problems (numpy and numba) are imported here, so that
plugins load, and a broken one is reported, as the command line starts. Nothing below
the command line imports it, so these imports inside functions close no import circle.

Every value of every command is checked here, once typer has parsed them and before the
command runs, against its row of `sidechannel.options.OPTIONS` (`_CheckedCommand`,
given to each registered command): a command module declares an option and the table
says what it may hold; neither repeats the other.
"""

from __future__ import annotations

import os
import sys

import typer
from typer.core import TyperCommand

import sidechannel.problems  # noqa: F401  (loads the plugins; see above)
from sidechannel.errors import UserError
from sidechannel.options import Text, check_option, rule

try:  # typer's own command-line errors: from its vendored click (0.2x), else from click
    from typer import TyperException as _TyperError
except ImportError:
    from click.exceptions import ClickException as _TyperError

app = typer.Typer(
    help="CNNs with side-channel inputs (Zhou & Hauser, ICRA 2017): models, problems, comparisons.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


WIDE = 200  # columns of tables and --help when the output is not a terminal (a file, a pipe)


def console():
    """A rich console; when output is not a terminal, wide enough that tables are not cut."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=WIDE)


def _wide_help() -> None:
    """--help into a file or a pipe as wide as the tables (`WIDE`), not cut to 80 columns
    with its defaults truncated: typer's help is drawn by rich, which takes the width from
    COLUMNS when there is no terminal to ask. A COLUMNS of the user's own is kept."""
    if not sys.stdout.isatty() and not os.environ.get("COLUMNS", "").isdigit():
        os.environ["COLUMNS"] = str(WIDE)


@app.callback()
def _root() -> None:
    """CNNs with side-channel inputs (Zhou & Hauser, ICRA 2017)."""


# Sub-command modules register on `app` when imported, in the order --help lists them.
# isort: off
from sidechannel.cli import models_cmd, train_cmd  # noqa: E402,F401
from sidechannel.cli import compare_cmd  # noqa: E402,F401  (compare, reproduce, plot)
from sidechannel.cli import data_cmd  # noqa: E402,F401  (generate, show)
from sidechannel.cli import recipes_cmd  # noqa: E402,F401
from sidechannel.cli import scaling_cmd  # noqa: E402,F401
from sidechannel.cli import tune_cmd  # noqa: E402,F401
from sidechannel.cli import predict_cmd  # noqa: E402,F401  (predict, evaluate, export, plan)
# isort: on


class _CheckedCommand(TyperCommand):
    """A command whose values (given or default) are checked against `sidechannel.options`'
    table once typer has parsed them, before the command runs; the first refused is a
    UserError naming its flag."""

    def parse_args(self, ctx, args: list[str]) -> list[str]:
        # The strings as typed, from a parse of a copy of the arguments: a path option's value
        # is a Path once parsed, and Path("") is ".", so a Text row reads what was typed.
        typed, _, _ = self.make_parser(ctx).parse_args(args=list(args))
        rest = super().parse_args(ctx, args)
        command = command_name(ctx)
        for param in self.params:
            value = ctx.params.get(param.name)
            if param.name in typed and isinstance(rule(command, param.name), Text):
                value = typed[param.name]
            check_option(command, param.name, option_label(param), value)
        return rest


def command_name(ctx) -> str:
    """The command's words below the program's name: `train`, `plot maps`."""
    names = []
    while ctx.parent is not None:
        names.append(ctx.info_name)
        ctx = ctx.parent
    return " ".join(reversed(names))


def option_label(param) -> str:
    """How a message names an option or argument: `--batch-size`, `PROBLEM`."""
    return param.opts[0] if param.param_type_name == "option" else param.name.upper()


def _check_every_command(typer_app: typer.Typer) -> None:
    for info in typer_app.registered_commands:
        if info.cls not in (None, TyperCommand):
            raise TypeError(f"command {info.name!r} has its own class {info.cls!r}; its values would go unchecked")
        info.cls = _CheckedCommand
    for group in typer_app.registered_groups:
        _check_every_command(group.typer_instance)


_check_every_command(app)


def main() -> None:
    try:
        _check_utf8(sys.argv[1:])
        _wide_help()
        # Not standalone: typer's own errors come here instead of printing a usage box.
        status = app(standalone_mode=False)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(getattr(err, "exit_code", 2))  # 2, or 130 / 143 for a command SIGINT or SIGTERM stopped
    except _TyperError as err:
        sys.exit(_one_line(err))
    except typer.Abort:
        print("aborted", file=sys.stderr)
        sys.exit(1)
    sys.exit(status if isinstance(status, int) else 0)  # typer.Exit(n) and Ctrl-C (130) give their status


def _one_line(err: _TyperError) -> int:
    """Print a command-line error of typer's (a bad value, an unknown or missing option) as
    one line naming the command's --help; return its exit status (2)."""
    if type(err).__name__ == "NoArgsIsHelpError":  # a bare group (`sidechannel`): the help is printed
        return err.exit_code
    ctx = getattr(err, "ctx", None)
    where = f" (see {ctx.command_path} --help)" if ctx is not None else ""
    print("error: " + " ".join(err.format_message().split()) + where, file=sys.stderr)
    return err.exit_code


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
