"""Numeric precision of training and inference: fp32, or bf16/fp16 autocast.

Weights and optimizer state stay fp32; under autocast the convolutions and matrix
products run in the low precision and the loss is computed in fp32 by the caller.
`auto` means bf16 where the device runs it natively (CUDA with bf16 support; a CPU with
AMX-BF16 or AVX512-BF16, read from the CPU's flags at run time), fp32 elsewhere.

Memory format: channels-last (2D) or channels-last-3d through the conv/pool stages.
`auto` uses it always, since it sped up every network measured, in fp32 and in bf16; the
choice stays a setting for devices where it is not faster. What each buys on the
reference CPU: docs/guides/speed.md (benchmarks/train_speed.py).

The device a run names (`pick_device`) is here too, beside what it computes natively.
"""

from __future__ import annotations

import contextlib
import functools
import os
import warnings

import torch

from sidechannel.config import INFERENCE_PRECISIONS, MEMORY_FORMATS, PRECISIONS
from sidechannel.errors import UserError

_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (Linux /proc/cpuinfo); empty where unknown."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def cpu_native_bf16(flags: frozenset[str] | None = None) -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX-BF16 or AVX512-BF16)."""
    flags = cpu_flags() if flags is None else flags
    return bool({"amx_bf16", "avx512_bf16"} & flags)


def native_bf16(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return cpu_native_bf16()
    return False


def resolve_precision(name: str, device: torch.device) -> str:
    """The precision a run on `device` uses for `name` (one of PRECISIONS): fp32, bf16 or fp16."""
    if name not in PRECISIONS:
        raise UserError(f"precision must be one of {', '.join(PRECISIONS)}, got {name!r}")
    if name == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    if name == "fp16" and device.type != "cuda":
        raise UserError(f"precision fp16 needs a CUDA device (this run is on {device.type}); use bf16 or fp32")
    if name == "bf16" and not native_bf16(device):
        warnings.warn(f"bf16 is emulated on this {device.type} (no native bf16 support): expect it to be slower than fp32", stacklevel=2)
    return name


def check_inference_precision(name: str) -> str:
    if name not in INFERENCE_PRECISIONS:
        raise UserError(f"unknown precision {name!r}; choose one of {', '.join(INFERENCE_PRECISIONS)}")
    return name


def autocast(precision: str, device: torch.device):
    """The autocast context of a resolved precision (a no-op for fp32)."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=_DTYPES[precision])


def grad_scaler(precision: str, device: torch.device) -> torch.amp.GradScaler:
    """A loss scaler that is active for fp16 only (bf16 has fp32's exponent range)."""
    return torch.amp.GradScaler(device.type, enabled=precision == "fp16")


def memory_format(name: str, ndim: int, precision: str) -> torch.memory_format:
    """The memory format of main-channel tensors and conv weights for a grid of `ndim` axes."""
    if name not in MEMORY_FORMATS:
        raise UserError(f"memory_format must be one of {', '.join(MEMORY_FORMATS)}, got {name!r}")
    last = torch.channels_last if ndim == 2 else torch.channels_last_3d
    return torch.contiguous_format if name == "contiguous" else last


def to_memory_format(model: torch.nn.Module, layout: torch.memory_format) -> torch.nn.Module:
    """Put the weights of every convolution of `model` in `layout` (in place). Only the
    convolutions: other 4D/5D tensors (e.g. CoordConv's coordinate maps) keep theirs."""
    if layout is torch.contiguous_format:
        return model
    for module in model.modules():
        if isinstance(module, (torch.nn.Conv2d, torch.nn.Conv3d, torch.nn.ConvTranspose2d, torch.nn.ConvTranspose3d)):
            if module.weight.dim() == (4 if layout is torch.channels_last else 5):
                module.to(memory_format=layout)
    return model


def pick_device(name: str) -> torch.device:
    """The torch device of `name` (`auto`: CUDA, then MPS, then CPU); one that is not there is a UserError."""
    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise UserError(f"unknown device {name!r}: {err}") from None
    there = {
        "cpu": True,
        "cuda": torch.cuda.is_available() and (device.index or 0) < torch.cuda.device_count(),
        "mps": getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available(),
    }.get(device.type, False)
    if not there:
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        raise UserError(f"device {name!r} is not available here (CUDA devices: {count}); use auto or cpu")
    return device
