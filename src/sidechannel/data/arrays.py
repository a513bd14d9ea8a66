"""Importing the user's own arrays (`sidechannel import`): .npy/.npz files checked before
they are read (header, size, room on disk), described as a self-describing problem, and
written in the dataset layout."""

from __future__ import annotations

import json
import math
import warnings
import zipfile
from pathlib import Path

import numpy as np

from sidechannel import limits
from sidechannel.data.format import available_memory, failure_reason
from sidechannel.data.generate import write_batch
from sidechannel.errors import UserError
from sidechannel.problems.imported import ImportedProblem, check_name, from_arrays, registered_like


def load_arrays(
    main: str | Path | None = None, side: str | Path | None = None, target: str | Path | None = None, npz: str | Path | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(main, side, target) from three .npy files, or from one .npz holding arrays with
    those names; a missing or unreadable file is a UserError. Each array's header is read
    and checked first: numbers only (no Python objects), and a shape whose bytes the
    file holds, so an absurd header is refused before anything is allocated."""
    if npz is not None:
        if any(p is not None for p in (main, side, target)):
            raise UserError("give either --npz or all of --main, --side and --target, not both")
        z = _load(npz)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise UserError(f"{npz} is a single .npy array; give it with --main, --side or --target, or save all three with np.savez")
        with z:
            missing = [k for k in ("main", "side", "target") if k not in z.files]
            if missing:
                raise UserError(
                    f"{npz} has no array {', '.join(missing)}; it holds {', '.join(z.files) or 'nothing'} "
                    "(save with np.savez(FILE, main=..., side=..., target=...))"
                )
            # Members are read into memory (a zip cannot be mapped): their sizes first.
            need = 0
            for key in ("main", "side", "target"):
                info = z.zip.getinfo(f"{key}.npy")
                with z.zip.open(info) as member:
                    need += _check_header(f"{npz} (array {key})", member, info.file_size)
            _check_room(need, f"{npz}: its arrays")
            try:
                return z["main"], z["side"], z["target"]
            except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
                raise UserError(f"{npz}: not a NumPy .npz file of numbers ({failure_reason(err)})") from None
    if any(p is None for p in (main, side, target)):
        raise UserError("give all of --main, --side and --target (.npy files), or --npz")
    arrays = []
    for key, path in (("main", main), ("side", side), ("target", target)):
        arrays.append(_load(path))
        if isinstance(arrays[-1], np.lib.npyio.NpzFile):
            raise UserError(f"--{key} {path} is an .npz archive; give it with --npz, or one array per .npy file")
    return tuple(arrays)


def _load(path: str | Path):
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            if f.read(6) == np.lib.format.MAGIC_PREFIX:
                f.seek(0)
                _check_header(str(path), f, path.stat().st_size)
        # A memory map: the checks read the arrays once, nothing is copied until written.
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except UserError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise UserError(f"{path}: not a NumPy .npy/.npz file of numbers ({failure_reason(err)})") from None


def _check_header(what: str, f, size: int) -> int:
    """Read and check the header of the .npy stream `f` of `size` bytes: a version this
    reads, a dtype of numbers, and a shape whose bytes the stream holds after the header.
    Returns the array's bytes. The data is not read."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise UserError(
                f"{what}: .npy format version {version[0]}.{version[1]} is not one of 1.0 and 2.0 that np.save writes for numbers"
            )
    except (ValueError, EOFError, SyntaxError) as err:
        raise UserError(f"{what}: not a NumPy .npy array ({failure_reason(err)})") from None
    if dtype.hasobject:
        raise UserError(f"{what}: holds Python objects (dtype {dtype}), which are never loaded; save an array of numbers")
    if dtype.kind not in "biuf":
        raise UserError(f"{what}: has dtype {dtype}; expected numbers")
    nbytes = math.prod(shape) * dtype.itemsize
    held = size - f.tell()
    if nbytes > held:
        raise UserError(
            f"{what}: its header claims shape {shape} of {dtype}, {nbytes:,} bytes, but the file holds {max(held, 0):,} after the header "
            "(truncated, or a forged header)"
        )
    return nbytes


def _check_room(need: int, what: str) -> None:
    free = available_memory()
    if free is not None and need > free // 2:
        raise UserError(
            f"{what} need {need / 2**30:,.1f} GiB in memory, more than half of the {free / 2**30:,.1f} GiB available; "
            "import fewer examples at a time"
        )


def import_arrays(path: str | Path, main: np.ndarray, side: np.ndarray, target: np.ndarray, *, name: str, **describe) -> ImportedProblem:
    """Check the user's arrays, describe them (`problems.imported.from_arrays`, whose
    keyword arguments `describe` takes) and write a self-describing dataset file.

    Everything is checked before the file is created: the name must not be a registered
    problem's, ignoring letter case and version (`2D-BLOCK` and `2d-block-v9` are
    `2d-block-v1`'s); the memory the checks and the file's rows need must be available;
    a `--spec` must fit the grid. A numeric warning (an overflow in a cast) is part of the
    one-line error, never printed beside it. Returns the problem."""
    check_name(name)
    taken = registered_like(name)
    if taken is not None:
        raise UserError(
            f"name {name!r} is taken by the registered problem {taken}; choose another --name (names are compared ignoring case and version)"
        )
    # The network (`--spec`, or the default for the grid) is the models' notation; the
    # models package loads torch, here rather than under the strict warnings below.
    from sidechannel.models.spec import resolve_spec

    arrays = [np.asarray(a) for a in (main, side, target)]
    cells = math.prod(arrays[0].shape[1:])
    if all(a.ndim >= 1 for a in arrays) and cells <= limits.MAX_GRID_CELLS:  # (larger grids: from_arrays says so)
        # The checks make a mask and a copy of the grids, and the file's writer packs them.
        n = len(arrays[0])
        side_entries = math.prod(arrays[1].shape[1:])
        _check_room(n * (2 * cells + cells // 8 + 8 * side_entries + 16), f"import: {n:,} examples of {cells:,} cells")
    try:
        # Underflow is no error: a side value of 1e-300 is 0 as a float32, as it should be.
        with warnings.catch_warnings(), np.errstate(over="raise", invalid="raise", divide="raise", under="ignore"):
            warnings.simplefilter("error", RuntimeWarning)
            problem, batch = from_arrays(*arrays, name=name, **describe)
    except (FloatingPointError, RuntimeWarning) as err:
        raise UserError(
            f"the arrays do not convert to the dataset's types ({failure_reason(err)}); check them for values out of range"
        ) from None
    if describe.get("spec"):
        resolve_spec(problem.spec, problem.main_shape)  # a bad token or a kernel larger than its input: one line
    write_batch(Path(path), problem, batch, {"problem": json.dumps(problem.describe())})
    return problem
