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

A folder belongs to the command that made it: `folder_kind` tells what a folder holds (a
run, a comparison, a reproduction, a recipe comparison, a scaling study, a tune study)
from the files each command writes first, and `check_folder_kind` refuses, before any
work, a command's output folder that holds what another command made (`compare --out`
a tune folder, `train --out` a comparison folder). The marker files a command writes at
the top of its folder are named here, once, and the commands take their names from here.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path

from sidechannel.errors import UserError
from sidechannel.fsio import check_file_target, check_folder_target
from sidechannel.runs import CHECKPOINT, COMPARISON_META, CONFIG, owner_of

TUNE_JSON = "tune.json"  # a tune study folder's record of what its study was started with
STUDY_DB = "study.db"  # a tune study folder's default Optuna database
RECIPE_PLAN = "plan.json"  # a recipe comparison's plan: budget, machine, architectures, seeds, probed costs
TABLE2 = "table2.md"  # a reproduction's Table II
SCALING_PREFIX = "cpu"  # a scaling study's budget folders: cpu60, cpu600, ...

# What each kind of folder is called in a message, and the command that makes it.
FOLDER_KINDS = {
    "run": ("a training run", "train"),
    "comparison": ("a comparison", "compare"),
    "reproduction": ("a reproduction", "reproduce"),
    "recipes": ("a recipe comparison", "recipes"),
    "scaling": ("a scaling study", "scaling"),
    "tune": ("a tune study", "tune"),
}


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


def folder_kind(folder: str | Path) -> str | None:
    """What `folder` holds, as a key of FOLDER_KINDS, from the files its command writes
    before any run starts; None for a missing folder, an empty one or one of other files.
    A reproduction is told by its problem folders (comparisons named after their problem),
    a scaling study by its budget folders (cpuN comparisons), before their reports exist."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    if (folder / TUNE_JSON).exists() or (folder / STUDY_DB).exists():
        return "tune"
    if (folder / RECIPE_PLAN).exists():
        return "recipes"
    if (folder / COMPARISON_META).exists():
        return "comparison"
    if (folder / CONFIG).exists() or (folder / CHECKPOINT).exists():
        return "run"
    if (folder / TABLE2).exists():
        return "reproduction"
    try:
        children = [c for c in folder.iterdir() if (c / COMPARISON_META).is_file()]
    except OSError:
        return None
    for child in children:
        if child.name.startswith(SCALING_PREFIX) and child.name[len(SCALING_PREFIX) :][:1].isdigit():
            return "scaling"
        try:
            if json.loads((child / COMPARISON_META).read_text()).get("problem") == child.name:
                return "reproduction"
        except (OSError, ValueError):
            continue
    return None


def folder_of(kind: str) -> Callable[[Path], None]:
    """`check_folder_kind` for the folders of command `kind`, as `fsio.locks_folder`'s check."""
    return functools.partial(check_folder_kind, kind=kind)


def check_folder_kind(folder: str | Path, kind: str, *, flag: str = "--out") -> None:
    """Refuse, in one line naming what it holds, an output folder of command `kind` (a key
    of FOLDER_KINDS) that holds what another command made."""
    held = folder_kind(folder)
    if held is not None and held != kind:
        what, maker = FOLDER_KINDS[held]
        command = FOLDER_KINDS[kind][1]
        raise UserError(f"{flag} {folder} holds {what} (made by `sidechannel {maker}`), not what `{command}` writes; give another {flag}")
