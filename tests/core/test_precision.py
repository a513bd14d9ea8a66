"""Precision and memory format: selection logic (mocked CPU flags), bf16 and channels-last
outputs of every architecture against fp32 contiguous ones."""

from __future__ import annotations

import warnings

import pytest
import torch

from sidechannel import precision as P
from sidechannel.errors import UserError
from sidechannel.models import build_model, list_models

CPU = torch.device("cpu")


@pytest.mark.parametrize(
    "flags, expected",
    [({"avx512bw", "amx_bf16", "amx_tile"}, "bf16"), ({"avx512_bf16"}, "bf16"), ({"avx2", "avx512f"}, "fp32"), (set(), "fp32")],
)
def test_auto_is_bf16_exactly_where_the_cpu_has_it(monkeypatch, flags, expected):
    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset(flags))
    assert P.resolve_precision("auto", CPU) == expected


def test_explicit_precisions_on_a_cpu(monkeypatch):
    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"avx2"}))
    assert P.resolve_precision("fp32", CPU) == "fp32"
    with pytest.warns(UserWarning, match="bf16 is emulated"):
        assert P.resolve_precision("bf16", CPU) == "bf16"
    with pytest.raises(UserError, match="fp16 needs a CUDA device"):
        P.resolve_precision("fp16", CPU)
    with pytest.raises(UserError, match="precision must be one of auto, fp32, bf16, fp16"):
        P.resolve_precision("fp8", CPU)
    monkeypatch.setattr(P, "cpu_flags", lambda: frozenset({"amx_bf16"}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # native: no warning
        assert P.resolve_precision("bf16", CPU) == "bf16"


def test_the_cpu_flags_are_read_from_this_machine():
    # Whatever this machine is, the parser finds its flags (every x86/arm Linux lists some).
    flags = P.cpu_flags()
    assert isinstance(flags, frozenset)
    assert P.cpu_native_bf16(frozenset({"amx_bf16"})) and not P.cpu_native_bf16(frozenset({"sse2"}))


def test_memory_format_rule():
    assert P.memory_format("auto", 2, "bf16") is torch.channels_last
    assert P.memory_format("auto", 3, "fp32") is torch.channels_last_3d
    assert P.memory_format("auto", 3, "bf16") is torch.channels_last_3d
    assert P.memory_format("contiguous", 2, "fp32") is torch.contiguous_format
    with pytest.raises(UserError, match="memory_format must be one of"):
        P.memory_format("nchw", 2, "fp32")


SHAPES = {2: ((1, 14, 14), "C3/6-M2-C3/5-F16"), 3: ((1, 10, 10, 10), "C3/4-M2-F12")}


def _model(arch: str, ndim: int, regression: bool = False):
    torch.manual_seed(0)
    shape, spec = SHAPES[ndim]
    return build_model(arch, main_shape=shape, side_dim=4, out_dim=1 if regression else 2, spec=spec).eval(), shape


def _inputs(shape, n=64):
    g = torch.Generator().manual_seed(1)
    return (torch.rand(n, *shape, generator=g) < 0.3).float(), torch.rand(n, 4, generator=g) * 2 - 1


@pytest.mark.parametrize("ndim", [2, 3])
@pytest.mark.parametrize("arch", list_models())
def test_bf16_outputs_match_fp32(arch, ndim):
    # bf16 keeps 8 bits of mantissa (relative rounding 2^-9): through a few layers the
    # outputs agree to about 1% of their scale, which is the stated tolerance.
    model, shape = _model(arch, ndim)
    main, side = _inputs(shape)
    with torch.no_grad():
        ref = model(main, side)
        with P.autocast("bf16", CPU):
            low = model(main, side).float()
    scale = ref.abs().max().item() + 1e-3
    assert (low - ref).abs().max().item() <= 0.02 * scale, arch


@pytest.mark.parametrize("ndim", [2, 3])
@pytest.mark.parametrize("arch", list_models())
def test_channels_last_computes_the_same_function(arch, ndim):
    model, shape = _model(arch, ndim)
    main, side = _inputs(shape)
    fmt = torch.channels_last if ndim == 2 else torch.channels_last_3d
    with torch.no_grad():
        ref = model(main, side)
        P.to_memory_format(model, fmt)
        out = model(main.contiguous(memory_format=fmt), side)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
