"""Keep a training process's freed memory in its heap, so that a large network stops
faulting its activations in afresh at every step.

glibc serves every request over its mmap threshold (at most 32 MB on 64-bit) with its own
`mmap` and hands it back with `munmap` on free, and trims the heap's top once it has more than
M_TRIM_THRESHOLD free. A step of the paper's Table I network on a 100x100 or a 32^3 grid frees
and asks again for buffers of hundreds of MB each step, so the kernel zeroes and maps their
4 KB pages anew every time: Col Arm's Table I FiLM step spent 50% of its CPU seconds in the
kernel (docs/guides/speed.md#page-faults). `keep_freed_memory` sets, through `mallopt`,
M_MMAP_MAX to 0 (every buffer from the heap) and M_TRIM_THRESHOLD to -1 (never trimmed): the
pages a step freed serve the next. The cost: the process keeps its peak heap until it exits,
which a training run reaches at its first step anyway, plus what the heap's fragments hold (the
peak grew 0-47% in benchmarks/page_faults.py). Every run takes it (`apply`) unless
SIDECHANNEL_HEAP=default: the trainer's `Run` takes it, so runs, probes and benchmarks step alike;
its summary.json says which (`heap`).

Only glibc has these settings; elsewhere (macOS, Windows, musl) nothing is changed and the
function says so. A leaf: it imports only `UserError`, where a setting is refused."""

from __future__ import annotations

import ctypes
import os
import sys

# mallopt's parameter numbers, from glibc's <malloc.h>.
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4


def _glibc():
    """The C library this process runs on, where it is glibc; else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version.restype = ctypes.c_char_p  # glibc's alone: musl has no such symbol
        libc.gnu_get_libc_version()
    except (OSError, AttributeError):
        return None
    return libc


def keep_freed_memory() -> bool:
    """Set this process's allocator to keep what it frees (module docstring); True where glibc
    took both settings, False where there is no glibc or it refused one."""
    libc = _glibc()
    if libc is None:
        return False
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    libc.mallopt.restype = ctypes.c_int
    return libc.mallopt(M_MMAP_MAX, 0) == 1 and libc.mallopt(M_TRIM_THRESHOLD, -1) == 1


# The setting a run asks for: `keep`, or `default` (the allocator as it comes). Read at each run's
# start (`apply`). Keep is the default: benchmarks/page_faults.py found it 1.01-2.28x faster a step
# on every network it timed, the same losses, peak memory 0-47% higher (docs/guides/speed.md#page-faults).
ENV = "SIDECHANNEL_HEAP"
SETTINGS = ("keep", "default")
DEFAULT = "keep"
_kept = False  # glibc's settings last for the process: once taken, they are in force for every later run


def setting() -> str:
    """The setting SIDECHANNEL_HEAP asks for (unset or empty: DEFAULT); any other word is a UserError."""
    from sidechannel.errors import UserError

    text = os.environ.get(ENV, "").strip() or DEFAULT
    if text not in SETTINGS:
        raise UserError(f"{ENV}={text[:40]!r}: give keep (freed memory stays in the process's heap) or default, or unset it")
    return text


def apply() -> str:
    """Take `setting()` for this process where it asks to keep; the setting in force after it,
    as a run's summary records it: keep (from the first run that asked, for the process) or default."""
    global _kept
    wanted = setting()  # checked every time: a bad value is refused even where the heap is kept already
    if not _kept and wanted == "keep":
        _kept = keep_freed_memory()
    return in_force()


def in_force() -> str:
    """keep where this process keeps its freed memory (`apply` took it), else default."""
    return "keep" if _kept else "default"
