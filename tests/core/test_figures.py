"""The figures' shared helpers (sidechannel/figures.py)."""

from __future__ import annotations

from sidechannel.figures import label_log_axis, pyplot


def tick_labels(low: float, high: float) -> list[str]:
    """The numbers a log y axis from `low` to `high` shows, major and minor ticks."""
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.set_yscale("log")
    ax.set_ylim(low, high)
    label_log_axis(ax.yaxis, *ax.get_ylim())
    fig.canvas.draw()
    shown = [t.get_text() for t in ax.yaxis.get_ticklabels(which="both") if t.get_text() and low <= t.get_position()[1] <= high]
    plt.close(fig)
    return shown


def test_an_axis_within_one_decade_names_every_multiple():
    # Col 2D V's scaling figure: its RMSE from 2.2 to 4.6 had no number on the axis at all.
    assert tick_labels(2.15, 4.8) == ["3", "4"]


def test_an_axis_over_decades_names_the_decades_and_two_and_five():
    assert tick_labels(150, 25000) == ["1000", "10000", "200", "500", "2000", "5000", "20000"]


def test_an_axis_of_a_few_times_names_two_three_and_five():
    # Simulation's CPU seconds, 225 to 1,800 with the margins: every multiple crowded 900 into 1000.
    assert tick_labels(205, 1980) == ["1000", "300", "500"]
