"""The output policy of every command that writes (dataset files, predictions, exports,
figures, reports, run and comparison folders), checked before the command does any work.
Not in the paper; it keeps a long experiment from losing data to a typo in a path, a link
or a command that would overwrite what another one owns.

`check_output` refuses, with one line saying why:

- a file output that is a folder, a device, a pipe (FIFO), a socket or a symbolic link,
  one given with a trailing separator (`zz/` names a folder; `sidechannel.cli.paths`
  keeps that from the command line), and one under something that is not a folder
  (`sidechannel.fsio.check_file_target`);
- an output that is one of the command's inputs (the same file, however named);
- a file that a run or comparison folder owns (`RUN/checkpoint.pt`, `CMP/table.json`;
  `sidechannel.runs.owner_of` knows them): only train writes a run's files and only
  compare and report a comparison's, through `sidechannel.fsio` directly.

The writers check the path again at write time and replace the file atomically
(`sidechannel.fsio`), since a path may have changed since. This module sits above
`runs`, whose file names it asks about; `fsio` below both knows no folder layout.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from sidechannel.errors import UserError
from sidechannel.fsio import check_file_target, check_folder_target
from sidechannel.runs import owner_of


def check_output(path: str | Path, *, inputs: Iterable[str | Path | None] = (), kind: str = "file") -> Path:
    """The output policy (module docstring), checked before any work: `path` as an output
    `kind` "file" or "folder" of a command that reads `inputs` (paths; None skipped).

    A file output must be missing or a regular file, not a symbolic link, not given with a
    trailing separator, not one of `inputs` (os.path.samefile, else the resolved path), and
    not a file a run or comparison folder owns. A folder output must be missing or a
    folder (a link to a folder is followed). Anything else is a `UserError`; returns `path`."""
    if kind == "folder":
        return check_folder_target(path)
    if kind != "file":
        raise ValueError(f"kind must be 'file' or 'folder', not {kind!r}")
    if getattr(path, "names_folder", False):  # set by sidechannel.cli.paths.output_path
        raise UserError(f"{path}{os.sep} ends in {os.sep}, which names a folder; give a file path")
    path = check_file_target(path)
    for item in inputs:
        if item is not None and _same_file(path, Path(item)):
            named = "" if str(item) == str(path) else f" (given as {item})"
            raise UserError(f"{path} is an input of this command{named}; write the output to another file")
    owner = owner_of(path)
    if owner is not None:
        raise UserError(f"{path} is a file of {owner}; refusing to replace it: write the output to another file")
    return path


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them is missing
        return os.path.realpath(a) == os.path.realpath(b)
