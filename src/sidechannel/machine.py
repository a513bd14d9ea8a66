"""What machine this is, in the words a report uses: the CPU model, its cores, the vector
and bf16 units a step's speed depends on, and the GPU. A leaf: it imports only torch and
`sidechannel.precision`'s flag reader."""

from __future__ import annotations

import functools
import multiprocessing
import os
import platform

import torch

from sidechannel.precision import cpu_flags

# The CPU flags that decide a training step's speed, as lscpu spells them, and as a report names them.
SPEED_FLAGS = {"avx2": "AVX2", "avx512f": "AVX-512", "avx512_bf16": "AVX512-BF16", "amx_bf16": "AMX-BF16"}


def cpu_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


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
