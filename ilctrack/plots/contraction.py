"""The frequency-domain criterion of a law with a time-invariant learning filter
(:mod:`ilctrack.criterion.frequency`), drawn: its magnitude against frequency, with the
line at 1. Draws the data it is given and computes nothing; no pyplot (see
:mod:`ilctrack.plots.runs`)."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ilctrack.criterion.frequency import FrequencyCriterion


def plot_frequency_criterion(criterion: FrequencyCriterion, *, title: str = "", ax=None):
    """``criterion.magnitude`` against ``criterion.frequency_hz`` (log-log), the bound 1
    dashed, the peak marked. Returns the Figure."""
    if ax is None:
        fig = Figure(figsize=(7, 4), layout="constrained")
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    finite = np.isfinite(criterion.magnitude)
    ax.loglog(criterion.frequency_hz[finite], criterion.magnitude[finite], label=criterion.operator)
    ax.axhline(1.0, color="k", linestyle="--", linewidth=1, label="1: monotonic below")
    if np.isfinite(criterion.peak):
        ax.plot(
            [criterion.peak_hz],
            [criterion.peak],
            "o",
            color="C3",
            label=f"peak {criterion.peak:.3g}",
        )
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("magnitude")
    ax.set_title(title or "frequency-domain criterion")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    return fig
