"""The architecture registry: `register_model`, `build_model`, `list_models`.

Every architecture is built by one factory from (name, main shape, side dim, output
dim, layer spec, options). Options are the keyword-only arguments of the class, so the
registry can list them and reject unknown ones. On the command line an architecture
with options reads `activation:hidden=1000,depth=2`.

Only subclasses of `SideChannelNet` register, under a name of letters, digits, `.`,
`_` and `-`. While a model is built, the tensors it creates are counted, and the one
that would take them past `sidechannel.limits.MAX_MODEL_BYTES` (4 GiB) is refused
before it is allocated: a spec, grid, class count or option too large is one line.

A network without a convolution on a grid with room for one reads the grid as a flat
vector: allowed, but said once per command on stderr (`warn_flat_grid`), since which
cells are neighbours, what every network of the paper's Table I reads with its
convolutions, is then lost.
"""

from __future__ import annotations

import inspect
import math
import os
import sys
from typing import Any

import torch
from torch import nn
from torch.overrides import TorchFunctionMode

from sidechannel.errors import UserError
from sidechannel.limits import MAX_MODEL_BYTES, short
from sidechannel.models.spec import default_spec, resolve_spec
from sidechannel.plugins import DuplicateError, track, valid_name, what
from sidechannel.values import parse_value

_REGISTRY: dict[str, type[nn.Module]] = track({})
_COMMON = {"self", "main_shape", "side_dim", "out_dim", "spec"}


def register_model(name: str):
    """Class decorator: add an architecture (a `SideChannelNet` subclass) under `name`;
    a duplicate name, a malformed one or another class is an error."""

    def deco(cls: type[nn.Module]) -> type[nn.Module]:
        from sidechannel.models.base import SideChannelNet

        if name in _REGISTRY:
            raise DuplicateError(
                f"architecture {name!r} is registered twice: the architecture registry already holds "
                f"{what(_REGISTRY[name])} under that name"
            )
        if not valid_name(name):
            raise ValueError(f"architecture name {short(str(name))} must be letters, digits, '.', '_' and '-', at most 64 characters")
        if not (isinstance(cls, type) and issubclass(cls, SideChannelNet)):
            raise TypeError(f"{what(cls)} is not an architecture: register_model takes subclasses of sidechannel.models.SideChannelNet")
        cls.arch_name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def list_models() -> list[str]:
    """Registered architecture names, in registration order."""
    return list(_REGISTRY)


def model_class(arch: str) -> type[nn.Module]:
    """The class registered under `arch` (a UserError listing the known names if none)."""
    if arch not in _REGISTRY:
        raise UserError(f"unknown architecture {arch!r}; known: {', '.join(_REGISTRY)}")
    return _REGISTRY[arch]


def model_options(arch: str) -> dict[str, Any]:
    """The options of an architecture with their defaults."""
    params = inspect.signature(model_class(arch).__init__).parameters
    return {k: p.default for k, p in params.items() if k not in _COMMON and p.kind is p.KEYWORD_ONLY}


def arch_family(text: str) -> str:
    """The registered name an architecture string is built from:
    `"activation:hidden=1000"` -> `"activation"` (not checked against the registry)."""
    return text.partition(":")[0]


def parse_arch(text: str) -> tuple[str, dict[str, Any]]:
    """`"activation:hidden=1000,depth=2"` -> `("activation", {"hidden": 1000, "depth": 2})`."""
    name, rest = arch_family(text), text.partition(":")[2]
    defaults = model_options(name)
    options: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise UserError(f"architecture option {item!r} in {text!r} is not key=value")
        if key not in defaults:
            raise UserError(f"{name} has no option {key!r}; its options: {', '.join(defaults) or '(none)'}")
        # Commas separate options here, so tuple values are written 2x2x3.
        options[key] = parse_value(f"option {key} of {name}", value, defaults[key], tuple_sep="x")
    return name, options


def build_model(
    arch: str,
    *,
    main_shape: tuple[int, ...],
    side_dim: int,
    out_dim: int,
    spec: str | None = None,
    **options: Any,
) -> nn.Module:
    """Build architecture `arch` for inputs main (B, *main_shape) and side (B, side_dim);
    its output is (B, out_dim): logits for classification, the scaled value for regression.

    main_shape is the module's input without the batch axis, channel first: (1, h, w) or
    (1, l, w, h) for a grid (h, w) or (l, w, h), what `Problem.main_shape` gives. Only the
    module has that channel axis; grids in arrays, dataset files, the Predictor and
    exported files have none (docs/guides/using-a-model.md, "Shapes"). spec: the layer
    string; None gives `default_spec` of the grid. `arch` may carry options
    (`"activation:hidden=10"`); keyword options override them."""
    if len(main_shape) == 2:
        grid = "x".join(map(str, main_shape))
        raise UserError(
            f"main_shape {tuple(main_shape)} has no channel axis: the module takes (B, 1, *grid); "
            f"for a {grid} grid give main_shape=(1, {', '.join(map(str, main_shape))}) (Problem.main_shape)"
        )
    if spec is None:
        spec = default_spec(tuple(main_shape[1:]))
    name, parsed = parse_arch(arch)
    known = model_options(name)
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise UserError(f"{name} has no option {', '.join(unknown)}; its options: {', '.join(known) or '(none)'}")
    cls = model_class(name)
    with _SizeCap(f"{arch} for main {tuple(main_shape)}, side {side_dim}, output {out_dim}, spec {spec}"):
        return cls(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec, **{**parsed, **options})


# The (grid, spec) pairs warned about, kept in this process's environment: the processes
# it starts afterwards (a comparison's runs, each in a fresh process) inherit it and stay
# silent, so a command says it once however many runs it has.
_FLAT_SAID = "SIDECHANNEL_FLAT_GRID_SAID"


def flat_grid_warning(main_shape: tuple[int, ...], spec: str) -> str | None:
    """The warning for a network without a convolution on a grid that has room for one
    (every side at least 3 cells, the default network's first kernel), or None: a grid
    whose side is below 3 can only take such a network (`default_spec` asks for one), and
    a spec that does not resolve is the builder's error to report. main_shape: the
    module's (1, *grid)."""
    grid = tuple(int(v) for v in main_shape[1:])
    if len(grid) not in (2, 3) or min(grid) < 3:
        return None
    try:
        if resolve_spec(spec, tuple(main_shape)).has_conv:
            return None
    except UserError:
        return None
    shape = "x".join(map(str, grid))
    return (
        f"warning: spec {spec} has no convolution, so the {shape} grid is read as a flat vector of {math.prod(grid):,} cells "
        f"(which cells are neighbours is lost); for a convolutional network give a spec that starts with a C layer, "
        f"e.g. --spec {default_spec(grid)} (this grid's default)"
    )


def warn_flat_grid(main_shape: tuple[int, ...], spec: str) -> None:
    """Print `flat_grid_warning` on stderr, once per command for each grid and spec: not
    again in this process, nor in the processes it starts after it (`_FLAT_SAID`)."""
    message = flat_grid_warning(main_shape, spec)
    key = f"{'x'.join(map(str, main_shape[1:]))}:{spec}"
    said = [k for k in os.environ.get(_FLAT_SAID, "").split(";") if k]
    if message is None or key in said:
        return
    os.environ[_FLAT_SAID] = ";".join([*said, key])
    print(message, file=sys.stderr, flush=True)


# The functions that create a tensor of a size given by their arguments: what a layer's
# constructor allocates its weights with (nn.Linear and nn.ConvNd call torch.empty).
_FACTORIES = {torch.empty, torch.zeros, torch.ones, torch.full, torch.rand, torch.randn, torch.randint, torch.empty_strided}
_METHODS = {torch.Tensor.new_empty, torch.Tensor.new_zeros, torch.Tensor.new_ones, torch.Tensor.new_full}
# Matrix products, whose result can be far larger than their inputs (an initializer's
# probe through a wide layer): (function, index of the first factor).
_PRODUCTS = {
    torch.mm: 0,
    torch.matmul: 0,
    torch.bmm: 0,
    torch.addmm: 1,
    torch.baddbmm: 1,
    torch.Tensor.matmul: 0,
    torch.Tensor.__matmul__: 0,
}


class _SizeCap(TorchFunctionMode):
    """Refuse, before it is allocated, the tensor that takes the tensors created while a
    model is built past MAX_MODEL_BYTES (sidechannel.limits): a spec, grid, class count
    or option too large for any machine is one line instead of a terabyte allocation."""

    def __init__(self, label: str):
        super().__init__()
        self.label, self.total = label, 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _FACTORIES or func in _METHODS or func in _PRODUCTS:
            size = _product(func, args) if func in _PRODUCTS else _requested(func, args, kwargs)
            if size is not None:
                self.total += size
                if self.total > MAX_MODEL_BYTES:
                    raise UserError(
                        f"building {self.label} would allocate more than {MAX_MODEL_BYTES / 2**30:g} GiB "
                        f"(sidechannel.limits.MAX_MODEL_BYTES; its next tensor alone is {size / 2**30:,.1f} GiB); "
                        "use a smaller spec, grid, number of classes or option"
                    )
        return func(*args, **kwargs)


def _product(func, args) -> int | None:
    """Bytes of a matrix product's result, from its factors' shapes."""
    a, b = args[_PRODUCTS[func] : _PRODUCTS[func] + 2] if len(args) >= _PRODUCTS[func] + 2 else (None, None)
    if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)) or a.dim() < 2 or b.dim() < 2:
        return None
    try:
        batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    except RuntimeError:
        return None  # the product itself reports the mismatch
    return math.prod(batch) * a.shape[-2] * b.shape[-1] * a.element_size()


def _requested(func, args, kwargs) -> int | None:
    """Bytes a factory call asks for, or None where its arguments are not a plain size."""
    sequence = (tuple, list, torch.Size)
    if func in _METHODS:
        args = args[1:]  # the tensor the method is called on
    if "size" in kwargs:
        shape = kwargs["size"]
    elif func in (torch.full, torch.Tensor.new_full, torch.empty_strided):
        shape = args[0] if args else None
    elif func is torch.randint:  # randint(high, size) or randint(low, high, size)
        shape = next((a for a in args if isinstance(a, sequence)), None)
    elif len(args) == 1 and isinstance(args[0], sequence):
        shape = args[0]
    else:
        shape = args
    if not isinstance(shape, sequence) or not all(isinstance(v, int) for v in shape):
        return None
    dtype = kwargs.get("dtype")
    if not isinstance(dtype, torch.dtype):
        dtype = torch.int64 if func is torch.randint else torch.get_default_dtype()
    return math.prod(shape) * dtype.itemsize
