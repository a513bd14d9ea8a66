"""matplotlib for the figures that plots, recipes and tune reports draw.

A leaf: nothing of sidechannel is imported here. Figures are saved through
`sidechannel.fsio.save_figure`, the output policy's atomic writer.
"""

from __future__ import annotations

import math


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only; no display is needed or assumed),
    imported on first use: its second or two of start-up is paid by the commands that draw,
    not by every command (a refused argument is answered before it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def label_log_axis(axis, low: float, high: float) -> None:
    """Plain numbers on a log axis running from `low` to `high` (20 and 0.5, not 2 x 10^1
    and 5 x 10^-1): the decades and, between them, 2 and 5 where the axis spans a decade or
    more, 2, 3 and 5 where it spans 3 to 10 times, and every multiple where it spans less
    (which would otherwise carry no number at all, or one)."""
    from matplotlib.ticker import FuncFormatter

    keep = (2, 5) if high >= 10 * low else (2, 3, 5) if high >= 3 * low else tuple(range(2, 10))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}" if v > 0 and round(v / 10 ** math.floor(math.log10(v))) in keep else ""))
