"""Reading a command-line string as the type of a default value, for problem
parameters (`key=value`) and architecture options (`activation:hidden=10`)."""

from __future__ import annotations

from typing import Any

from sidechannel.errors import UserError


def parse_value(key: str, text: str, default: Any, *, tuple_sep: str = ",") -> Any:
    """`text` as the type of `default`: int, float, bool (true/false, 1/0, yes/no), str,
    or a tuple of those written with `tuple_sep` between the values ("2,6")."""
    text = text.strip()
    if isinstance(default, tuple):
        parts = [p for p in text.strip("()[] ").split(tuple_sep) if p.strip()]
        if len(parts) != len(default):
            raise UserError(f"{key} takes {len(default)} {tuple_sep!r}-separated values, got {text!r}")
        return tuple(parse_value(key, p, d) for p, d in zip(parts, default))
    if isinstance(default, bool):
        lowered = text.lower()
        if lowered in ("true", "1", "yes"):
            return True
        if lowered in ("false", "0", "no"):
            return False
        raise UserError(f"{key} is true or false, got {text!r}")
    kind = type(default) if default is not None else str
    try:
        return kind(text)
    except ValueError:
        raise UserError(f"{key} takes a value of type {kind.__name__} like {default!r}, got {text!r}") from None
