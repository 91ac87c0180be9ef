"""The figure of a learning session (``learn status``): the error of every measured trial
with its unit and the tolerance, and the last measured output against the reference.

It draws what it is given and computes nothing (beyond r - y); no pyplot, so no backend is
chosen (see :mod:`ilctrack.plots.runs`).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from ilctrack.plots.runs import NORM_NAMES


def _unit(cfg) -> str:
    given = cfg.signals.outputs
    units = {s.unit for s in given} if given else set()
    return units.pop() if len(units) == 1 and "" not in units else ""


def _names(cfg) -> list[str]:
    given = cfg.signals.outputs
    return [s.name for s in given] if given else [f"y{i}" for i in range(cfg.nominal.noutputs)]


def session_figure(
    cfg,
    errors: list[float],
    *,
    reference: np.ndarray,
    last_measured: np.ndarray | None,
    last_trial: int | None,
    status: str | None,
) -> Figure:
    """Left: the error norm of every measured trial (log scale, in the outputs' unit when
    they share one) and the tolerance. Right: the last measured output ``(N, noutputs)``
    (trial ``last_trial``) against the ``reference`` ``(N, noutputs)``: the x-y path when
    ``signals.planar``, else each output over time ``t = dt ... N dt``."""
    fig = Figure(figsize=(11, 4.2))
    ax_error, ax_path = fig.subplots(1, 2)
    unit = _unit(cfg)
    shown = f" [{unit}]" if unit else ""
    finite = [(k, e) for k, e in enumerate(errors) if np.isfinite(e) and e > 0]
    if finite:
        ks, es = zip(*finite, strict=True)
        ax_error.semilogy(ks, es, "o-", ms=3, label=cfg.controller.kind)
    ax_error.axhline(
        cfg.controller.tolerance,
        color="k",
        ls=":",
        lw=1,
        label=f"tolerance {cfg.controller.tolerance:g}{' ' + unit if unit else ''}",
    )
    ax_error.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_error.set_xlim(left=-0.5)
    ax_error.set_xlabel("measured trial")
    ax_error.set_ylabel(NORM_NAMES[cfg.controller.norm] + shown)
    state = status or "learning"
    ax_error.set_title(f"learning session {cfg.name}: {state}")
    ax_error.grid(True, which="both", alpha=0.3)
    ax_error.legend(fontsize=8)

    names = _names(cfg)
    t = cfg.dt * np.arange(1, len(reference) + 1)
    measured_label = "no trial measured yet" if last_trial is None else f"trial {last_trial}"
    if cfg.signals.planar and reference.shape[1] == 2:
        ax_path.plot(reference[:, 0], reference[:, 1], "k--", lw=1, label="reference")
        if last_measured is not None:
            ax_path.plot(last_measured[:, 0], last_measured[:, 1], lw=1.2, label=measured_label)
        ax_path.set_xlabel(names[0] + shown)
        ax_path.set_ylabel(names[1] + shown)
        ax_path.set_aspect("equal", adjustable="datalim")
    else:
        for i, name in enumerate(names):
            line = ax_path.plot(t, reference[:, i], "--", lw=1, label=f"{name} reference")
            if last_measured is not None:
                ax_path.plot(
                    t,
                    last_measured[:, i],
                    color=line[0].get_color(),
                    lw=1.2,
                    label=f"{name}, {measured_label}",
                )
        ax_path.set_xlabel("t [s]")
        ax_path.set_ylabel("output" + shown)
    ax_path.set_title(f"last measured output: {measured_label}")
    ax_path.grid(True, alpha=0.3)
    ax_path.legend(fontsize=8)
    return fig
