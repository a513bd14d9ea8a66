"""Argument checks shared by the sub-commands: one line naming the flag, the value
and the allowed range (typer's own `min=`/`max=` print a multi-line box instead)."""

from __future__ import annotations

import math

from sidechannel.errors import UserError

SEED_MAX = 2**63 - 1  # torch.manual_seed and numpy SeedSequence both take it


def in_range(flag: str, value, low: float, high: float = math.inf):
    """`value` if `low <= value <= high` (and finite), else a UserError naming `flag`."""
    if value is None:
        return value
    if not (isinstance(value, (int, float)) and math.isfinite(value) and low <= value <= high):
        upper = "" if high == math.inf else f" and <= {high:,}"
        raise UserError(f"{flag} must be >= {low:,}{upper}, got {value!r}")
    return value
