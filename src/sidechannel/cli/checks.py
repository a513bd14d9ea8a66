"""Argument checks shared by the sub-commands: one line naming the flag, the value
and the allowed range (typer's own `min=`/`max=` print a multi-line box instead)."""

from __future__ import annotations

import math

from sidechannel.config import SEED_MAX  # noqa: F401  (the commands' bound on --seed)
from sidechannel.errors import UserError


def in_range(flag: str, value, low: float, high: float = math.inf):
    """`value` if `low <= value <= high` (and finite), else a UserError naming `flag`."""
    if value is None:
        return value
    if not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
        upper = "" if high == math.inf else f" and <= {high:,}"
        raise UserError(f"{flag} must be >= {low:,}{upper}, got {value!r}")
    return value
