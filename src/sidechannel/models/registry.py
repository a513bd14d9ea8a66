"""The architecture registry: `register_model`, `build_model`, `list_models`.

Every architecture is built by one factory from (name, main shape, side dim, output
dim, layer spec, options). Options are the keyword-only arguments of the class, so the
registry can list them and reject unknown ones. On the command line an architecture
with options reads `activation:hidden=1000,depth=2`.
"""

from __future__ import annotations

import inspect
from typing import Any

from torch import nn

from sidechannel.errors import UserError
from sidechannel.values import parse_value

_REGISTRY: dict[str, type[nn.Module]] = {}
_COMMON = {"self", "main_shape", "side_dim", "out_dim", "spec"}


def register_model(name: str):
    """Class decorator: add an architecture under `name`; a duplicate name is an error."""

    def deco(cls: type[nn.Module]) -> type[nn.Module]:
        if name in _REGISTRY:
            raise ValueError(f"architecture {name!r} is registered twice")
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
    spec: str,
    **options: Any,
) -> nn.Module:
    """Build architecture `arch` for inputs main (B, *main_shape) and side (B, side_dim).

    `arch` may carry options (`"activation:hidden=10"`); keyword options override them."""
    name, parsed = parse_arch(arch)
    known = model_options(name)
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise UserError(f"{name} has no option {', '.join(unknown)}; its options: {', '.join(known) or '(none)'}")
    return model_class(name)(main_shape=main_shape, side_dim=side_dim, out_dim=out_dim, spec=spec, **{**parsed, **options})
