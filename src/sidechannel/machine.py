"""What machine this is, in the words a report uses: the CPU model, its cores, the vector
and bf16 units a step's speed depends on, and the GPU; and the torch threads a run takes
of its cores. A leaf: it imports only torch, `sidechannel.precision`'s flag reader,
`UserError` and the bound on threads (`sidechannel.limits.MAX_THREADS`)."""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
import os
import platform
import re
from collections.abc import Iterator

import torch

from sidechannel.errors import UserError
from sidechannel.limits import MAX_THREADS
from sidechannel.precision import cpu_flags

# The CPU flags that decide a training step's speed, as lscpu spells them, and as a report names them.
SPEED_FLAGS = {"avx2": "AVX2", "avx512f": "AVX-512", "avx512_bf16": "AVX512-BF16", "amx_bf16": "AMX-BF16"}


def cpu_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def check_threads(threads: int | None) -> None:
    """`--threads` as given: None (not given) or a whole number from 1 to MAX_THREADS."""
    if threads is not None and (not isinstance(threads, int) or isinstance(threads, bool) or not 1 <= threads <= MAX_THREADS):
        raise UserError(f"--threads {threads}: threads per run must be an integer >= 1 and <= {MAX_THREADS}")


def omp_threads() -> int | None:
    """OMP_NUM_THREADS, the variable torch and every OpenMP program read for their thread
    count, or None where it is unset or empty. Read as torch reads it (its leading number:
    `4,2`, OpenMP's nested form, is 4); a value that is no such number is a UserError, where
    torch would only warn and take all the cores."""
    text = os.environ.get("OMP_NUM_THREADS", "").strip()
    if not text:
        return None
    found = re.fullmatch(r"(\d{1,9})(,.*)?", text)
    if found is None or not 1 <= int(found[1]) <= MAX_THREADS:
        raise UserError(f"OMP_NUM_THREADS={text[:40]!r}: not a number of threads; give a whole number from 1 to {MAX_THREADS}, or unset it")
    return int(found[1])


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Torch's intra-op threads at `threads` for the block (None: left as they are), and the
    caller's count again after it, however it ends: a run trained in the caller's process
    (a test, a notebook, `isolate=False`) must not leave it changed."""
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if threads:
            torch.set_num_threads(before)


@functools.cache
def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), or what the platform says."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_features() -> str:
    """The speed-deciding flags this CPU has: "AVX2, AVX-512, AVX512-BF16" (or "none of AVX2, ...")."""
    flags = cpu_flags()
    have = [name for flag, name in SPEED_FLAGS.items() if flag in flags]
    return ", ".join(have) if have else "none of " + ", ".join(SPEED_FLAGS.values())


def machine_description() -> str:
    """ "AMD EPYC, 2 cores" (", GPU ..." where CUDA has one): the line compare.json keeps."""
    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ""
    return f"{cpu_model()}, {multiprocessing.cpu_count()} cores{gpu}"
