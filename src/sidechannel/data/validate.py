"""The checks a dataset file from anywhere passes before it is read: its metadata (types,
sizes, JSON, text) and its layout (shapes, dtypes, chunks that are really stored), each
refused in one line naming the file and what is wrong."""

from __future__ import annotations

import json
import math
import re
from dataclasses import fields
from pathlib import Path

import h5py
import numpy as np

from sidechannel import limits
from sidechannel.data.format import FORMAT_VERSION, cells, failure_reason
from sidechannel.errors import UserError
from sidechannel.problems import Problem, get_problem
from sidechannel.problems.base import problem_class
from sidechannel.problems.imported import ImportedProblem


def problem_of(path: Path, f: h5py.File, problem_id: str | None) -> Problem:
    attrs = f.attrs
    if "format_version" not in attrs:
        raise UserError(f"{path}: not a sidechannel dataset (no format_version attribute; layout in sidechannel.data)")
    version = _int_attr(path, attrs, "format_version")
    if version > FORMAT_VERSION:
        raise UserError(f"{path}: format version {version} is newer than this sidechannel reads ({FORMAT_VERSION}); upgrade sidechannel")
    if version < 1:
        raise UserError(f"{path}: format_version {version} is not a format version (this sidechannel reads 1 to {FORMAT_VERSION})")
    complete = attrs.get("complete", False)
    if not (_scalar(complete) and isinstance(complete, (bool, np.bool_, int, np.integer)) and complete):
        raise UserError(f"{path}: incomplete file (its writer did not finish, no complete=True attribute); write it again")
    if "problem" in attrs:
        return _described_problem(path, attrs, problem_id)
    if "problem_id" not in attrs:
        raise UserError(f"{path}: no problem_id attribute; it says which problem the rows belong to")
    pid = _text_attr(path, attrs, "problem_id", limit=200)
    try:
        cls = problem_class(pid)
    except UserError as err:
        raise UserError(f"{path}: {err}") from None
    if problem_id is not None and problem_class(problem_id) is not cls:
        raise UserError(f"{path} holds problem {cls.id}, not {problem_id}")
    params = _json_attr(path, attrs, "params") if "params" in attrs else {}
    if not isinstance(params, dict):
        raise UserError(f"{path}: params attribute must be a JSON object, got {type(params).__name__}")
    defaults = {fd.name: fd.default for fd in fields(cls)}
    params = {k: _typed(path, cls.id, k, v, defaults[k]) if k in defaults else v for k, v in params.items()}
    try:
        return get_problem(cls.id, **params)
    except UserError as err:
        raise UserError(f"{path}: {err}") from None


def _typed(path: Path, pid: str, key: str, value, default):
    """A generator parameter from a file's params, of its default's type (as the command
    line's `key=value` is read): a JSON list for a tuple of as many values; else a UserError."""

    def bad() -> UserError:
        shown = json.dumps(list(default) if isinstance(default, tuple) else default)
        return UserError(f"{path}: params attribute: {pid}'s {key} takes a value like {shown}, got {_shown_attr(value)}")

    if isinstance(default, tuple):
        if not isinstance(value, list) or len(value) != len(default):
            raise bad()
        return tuple(_typed(path, pid, key, v, d) for v, d in zip(value, default))
    if isinstance(default, bool) or isinstance(value, bool):
        if not (isinstance(default, bool) and isinstance(value, bool)):
            raise bad()
        return value
    if isinstance(default, int):
        if not isinstance(value, int):
            raise bad()
        return value
    if isinstance(default, float):
        if not isinstance(value, (int, float)):
            raise bad()
        return float(value)
    if isinstance(default, str) and not isinstance(value, str):
        raise bad()
    return value


def _scalar(value) -> bool:
    return not isinstance(value, np.ndarray) or value.ndim == 0


def _int_attr(path: Path, attrs, key: str) -> int:
    """An integer attribute (a Python or NumPy integer, not a bool); else a UserError."""
    value = attrs[key]
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise UserError(f"{path}: the {key} attribute must be an integer, got {_shown_attr(value)}")
    return int(value)


def _text_attr(path: Path, attrs, key: str, limit: int) -> str:
    """A string attribute (str, or UTF-8 bytes) of at most `limit` characters."""
    value = attrs[key]
    if isinstance(value, (bytes, np.bytes_)):
        try:
            value = bytes(value).decode("utf-8")
        except UnicodeDecodeError:
            raise UserError(f"{path}: the {key} attribute is not UTF-8 text") from None
    if not isinstance(value, str):
        raise UserError(f"{path}: the {key} attribute must be a string, got {_shown_attr(value)}")
    if len(value) > limit:
        raise UserError(f"{path}: the {key} attribute holds {len(value):,} characters, more than the {limit:,} it may")
    return value


def _shown_attr(value) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} ({value.dtype})"
    text = repr(value)
    return f"{type(value).__name__} {text[:40]}{'...' if len(text) > 40 else ''}"


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def _json_attr(path: Path, attrs, key: str):
    """A JSON attribute, parsed defensively: at most MAX_ATTRIBUTE_BYTES of UTF-8 text,
    nested at most MAX_JSON_DEPTH deep, integers of at most MAX_JSON_DIGITS digits
    (sidechannel.limits); whatever is wrong is a one-line UserError."""
    text = _text_attr(path, attrs, key, limit=limits.MAX_ATTRIBUTE_BYTES)
    # The depth, outside strings, before the parser recurses into it.
    bare = np.frombuffer(_JSON_STRING.sub('""', text).encode(), dtype=np.uint8)
    depth = np.cumsum(np.isin(bare, (ord("["), ord("{"))).astype(np.int64) - np.isin(bare, (ord("]"), ord("}"))))
    if len(depth) and depth.max() > limits.MAX_JSON_DEPTH:
        raise UserError(
            f"{path}: the {key} attribute is JSON nested {int(depth.max()):,} deep, more than {limits.MAX_JSON_DEPTH} (sidechannel.limits.MAX_JSON_DEPTH)"
        )

    def integer(digits: str) -> int:
        if len(digits.lstrip("-")) > limits.MAX_JSON_DIGITS:
            raise UserError(
                f"{path}: the {key} attribute holds an integer of {len(digits):,} digits, more than {limits.MAX_JSON_DIGITS} (sidechannel.limits.MAX_JSON_DIGITS)"
            )
        return int(digits)

    try:
        return json.loads(text, parse_int=integer)
    except UserError:
        raise
    except (ValueError, RecursionError) as err:  # JSONDecodeError is a ValueError
        raise UserError(f"{path}: {key} attribute is not valid JSON ({failure_reason(err)})") from None


def _described_problem(path: Path, attrs, problem_id: str | None) -> ImportedProblem:
    """The problem a self-describing file (from `sidechannel import`) describes."""
    try:
        problem = ImportedProblem.from_description(_json_attr(path, attrs, "problem"))
    except UserError as err:
        message = str(err)
        raise UserError(message if message.startswith(f"{path}: ") else f"{path}: {message}") from None
    pid = _text_attr(path, attrs, "problem_id", limit=200) if "problem_id" in attrs else ""
    if pid != problem.id:
        raise UserError(f"{path}: problem_id {pid!r} is not the described problem's name {problem.id!r}")
    if problem_id is not None and problem_id != problem.id:
        raise UserError(f"{path} holds problem {problem.id} (imported data), not {problem_id}")
    return problem


def check_layout(path: Path, f: h5py.File, problem: Problem) -> None:
    target_dtype = problem.task.target_dtype
    grid = ", ".join(str(s) for s in problem.grid_shape)
    layout = f"main (n, {grid}) uint8, side (n, {problem.side_dim}) float32, target (n,) {target_dtype}"
    for name in ("main", "side", "target"):
        _check_stored(path, f, name, layout, problem)
    main, target = f["main"], f["target"]
    n = target.shape[0] if target.ndim else -1
    packed = bool(_int_attr(path, main.attrs, "packbits")) if "packbits" in main.attrs else False
    expect = {
        "main": ((n, math.ceil(cells(problem) / 8)) if packed else (n, *problem.grid_shape), np.dtype(np.uint8)),
        "side": ((n, problem.side_dim), np.dtype(np.float32)),
        "target": ((n,), target_dtype),
    }
    for name, (shape, dtype) in expect.items():
        ds = f[name]
        if ds.shape != shape:
            what = "bit-packed " if name == "main" and packed else ""
            raise UserError(f"{path}: {name} has shape {ds.shape}, expected {what}{shape} for {problem.id}")
        if ds.dtype != dtype:
            raise UserError(f"{path}: {name} has dtype {ds.dtype}, expected {dtype} for {problem.id}")
    if "n" in f.attrs and _int_attr(path, f.attrs, "n") != n:
        raise UserError(f"{path}: metadata says n = {_int_attr(path, f.attrs, 'n')} but the datasets hold {n} rows")
    for name in ("main", "side", "target"):
        _check_allocated(path, f[name], name)


def _check_stored(path: Path, f: h5py.File, name: str, layout: str, problem: Problem) -> None:
    """`name` is a dataset whose rows are in this file: not a link (external or soft),
    not a virtual dataset, not raw data kept in an external file. Such a file could make
    a dataset read another file (any file the user can read) or loop forever."""
    try:
        link = f.get(name, getlink=True)
    except (KeyError, OSError, RuntimeError):
        link = None
    if link is None:
        raise UserError(f"{path}: no dataset {name!r}; a {problem.id} file holds {layout}")
    if not isinstance(link, h5py.HardLink):
        kind = "an external link to another file" if isinstance(link, h5py.ExternalLink) else f"a {type(link).__name__}"
        raise UserError(f"{path}: {name!r} is {kind}; a dataset file must hold its datasets itself (links are refused)")
    obj = f[name]
    if not isinstance(obj, h5py.Dataset):
        raise UserError(f"{path}: no dataset {name!r}; a {problem.id} file holds {layout}")
    if obj.is_virtual:
        raise UserError(f"{path}: {name!r} is a virtual dataset (its rows are in other files); a dataset file must hold its rows itself")
    if obj.external:
        raise UserError(f"{path}: {name!r} keeps its rows in external files; a dataset file must hold its rows itself")


def _check_allocated(path: Path, ds: h5py.Dataset, name: str) -> None:
    """Every row of `ds` is stored: a chunked dataset has all its chunks, a contiguous one
    its bytes. A file that declares a trillion rows it does not hold is refused here,
    before a pass over them would read fill values for days."""
    if ds.size == 0:
        return
    try:
        if ds.chunks:
            need = math.prod(math.ceil(s / c) for s, c in zip(ds.shape, ds.chunks))
            have = ds.id.get_num_chunks()
        else:
            need, have = ds.size * ds.dtype.itemsize, ds.id.get_storage_size()
    except (OSError, RuntimeError, AttributeError):
        return  # an HDF5 library without the query: reading reports what is missing
    if have < need:
        unit = "chunks" if ds.chunks else "bytes"
        raise UserError(
            f"{path}: {name} stores {have:,} of its {need:,} {unit}; rows the file declares are not in it (truncated or forged)"
        )
