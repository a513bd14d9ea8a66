"""Checkpoint files that cannot lie: a checksum of the stored state, verified on load,
and the previous checkpoint kept beside the current one as a fallback. Not in the paper;
it guards the resume of Section V-A runs (train.py) against rotted or foreign files.

A checkpoint is `torch.save` of plain data and tensors, read back with
`weights_only=True` (no code runs while loading). Its "sha256" entry (required: a file
without one is refused, as one whose entry is wrong) is the SHA-256 of
everything else in a canonical order: dict entries sorted by key, each tensor as its
dtype, shape and raw bytes, every other value by its `repr`. torch's zip container
does not check its own CRCs on load, so without this a flipped bit in a weight loads
silently and a run "resumes" into another model.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pickle
import shutil
from pathlib import Path
from typing import Any

import torch

from sidechannel.errors import UserError
from sidechannel.fsio import atomic_write, check_file_target, os_error


def state_digest(state: Any) -> str:
    """SHA-256 (hex) of plain data and tensors in a canonical order (module docstring)."""
    h = hashlib.sha256()
    _feed(h, state)
    return h.hexdigest()


def _feed(h, obj: Any) -> None:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}:".encode())
        h.update(memoryview(t.reshape(-1).view(torch.uint8).numpy()))
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}:".encode())
        for key in sorted(obj, key=repr):
            _feed(h, key)
            _feed(h, obj[key])
    elif isinstance(obj, (list, tuple)):
        h.update(f"{type(obj).__name__[0]}{len(obj)}:".encode())
        for item in obj:
            _feed(h, item)
    else:
        text = repr(obj).encode()
        h.update(f"P{len(text)}:".encode() + text)


def previous_path(path: Path) -> Path:
    """Where the checkpoint before `path` is kept: checkpoint.pt -> checkpoint.prev.pt."""
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def save(path: str | Path, state: dict) -> None:
    """Write `state` with its checksum to `path` atomically, keeping the checkpoint it
    replaces as `previous_path(path)` (a hard link, so no copy where links work)."""
    path = check_file_target(path)  # before the previous one is kept: a link there is refused, not followed
    state = {**state, "sha256": state_digest(state)}
    if path.is_file():
        prev = previous_path(path)
        tmp = prev.with_name(f".{prev.name}.{os.getpid()}.tmp")
        try:
            tmp.unlink(missing_ok=True)
            try:
                os.link(path, tmp)
            except OSError:  # a file system without hard links
                shutil.copyfile(path, tmp)
            os.replace(tmp, prev)
        except OSError as err:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            raise os_error(prev, err) from None
    atomic_write(path, lambda f: torch.save(state, f))


def read(path: str | Path) -> dict:
    """Load and verify one checkpoint file; any problem is a one-line `UserError`."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(f"no checkpoint at {path}") from None
    except pickle.UnpicklingError as err:
        if "global" not in str(err).lower():  # garbage, not an object that would run code
            raise UserError(f"{path} is not a readable sidechannel checkpoint (UnpicklingError: {_first_line(err)})") from None
        raise UserError(
            f"{path} holds objects other than tensors and plain data; refused without running any of it "
            "(weights_only load: it is not a sidechannel checkpoint, or it was tampered with)"
        ) from None
    except Exception as err:  # a truncated or foreign file
        raise UserError(f"{path} is not a readable sidechannel checkpoint ({type(err).__name__}: {_first_line(err)})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise UserError(f"{path} is not a sidechannel checkpoint (no model state in it)")
    stored = state.pop("sha256", None)
    if stored is None:  # removed, or never written: either way nothing vouches for the weights
        raise UserError(f"{path} has no sha256 checksum entry, so its contents cannot be verified; refused as a corrupted one is")
    if stored != state_digest(state):
        raise UserError(f"{path} is corrupted: its sha256 checksum does not match its contents")
    return state


def _first_line(err: Exception) -> str:
    return str(err).strip().split("\n")[0]


def load(path: str | Path) -> dict:
    """`read`, naming the last good alternative (the previous checkpoint, when it is
    intact) in the message when `path` is corrupted or unreadable."""
    path = Path(path)
    try:
        return read(path)
    except UserError as err:
        if str(err).startswith("no checkpoint at"):
            raise
        prev = previous_path(path)
        if not prev.is_file():
            raise UserError(f"{err}; no earlier checkpoint is kept beside it") from None
        try:
            step = read(prev).get("step")
        except UserError:
            raise UserError(f"{err}; the earlier one, {prev}, is damaged too") from None
        raise UserError(f"{err}; the last good checkpoint is {prev} (step {step}): copy it over {path.name} to resume from there") from None
