"""Transparent huge pages for torch's large CPU buffers.

glibc hands large allocations (every one over 32 MB) to the kernel with their own mmap and
gives them back on free, so a training step whose activations are that large (the paper's
Table I networks on the 3D grids, Col Arm's above all) faults in every 4 KB page of them
afresh at every step:
on the 2-core EPYC the Table I FiLM step on Col Arm spent more than half its CPU seconds in
the kernel. Torch's CPU allocator asks for huge pages (2 MB) on buffers of 2 MB or more where
THP_MEM_ALLOC_ENABLE=1, which makes those faults 512 times fewer
(benchmarks/huge_pages.py measures the steps). Torch reads the variable once, at its first
allocation, so `request` must run before torch is imported: `import sidechannel` calls it.

A leaf: it imports nothing of torch or of sidechannel.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV = "THP_MEM_ALLOC_ENABLE"
KERNEL_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def kernel_mode(path: Path = KERNEL_MODE) -> str | None:
    """The kernel's THP mode ("always", "madvise" or "never"; the bracketed word of the
    file), or None where the kernel has no such file (not Linux, THP not built in)."""
    try:
        text = path.read_text()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else None


def request(path: Path = KERNEL_MODE) -> bool:
    """Set THP_MEM_ALLOC_ENABLE=1 for this process and the ones it starts, where the kernel
    grants huge pages on request, torch is not imported yet (it would not read it) and the
    user has not set the variable (THP_MEM_ALLOC_ENABLE=0 turns this off). True if set."""
    if ENV in os.environ or "torch" in sys.modules or kernel_mode(path) not in ("always", "madvise"):
        return False
    os.environ[ENV] = "1"
    return True


def requested() -> bool:
    """Whether this process asked torch for huge pages (what a run's summary records)."""
    return os.environ.get(ENV, "").strip().lower() in ("1", "true", "yes", "on")
