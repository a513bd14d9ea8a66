"""Paths as typed on the command line: the parser of every output option."""

from __future__ import annotations

import os
from pathlib import Path


class _TypedPath(type(Path())):
    """A path as typed on the command line. pathlib drops a trailing separator (`zz/`
    becomes `zz`), which named a folder; `names_folder` keeps that for
    `sidechannel.outputs.check_output`. Paths derived from one (`.parent`, `/`) say False."""

    names_folder = False


def output_path(text: str) -> Path:
    """The parser of every output option (`typer.Option(parser=output_path)`): the path,
    remembering a trailing separator."""
    path = _TypedPath(text)
    path.names_folder = text.endswith(tuple({os.sep, os.altsep or os.sep}))
    return path
