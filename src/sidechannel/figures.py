"""matplotlib for the figures that plots, recipes and tune reports draw.

A leaf: nothing of sidechannel is imported here. Figures are saved through
`sidechannel.fsio.save_figure`, the output policy's atomic writer.
"""

from __future__ import annotations


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only; no display is needed or assumed),
    imported on first use: its second or two of start-up is paid by the commands that draw,
    not by every command (a refused argument is answered before it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
