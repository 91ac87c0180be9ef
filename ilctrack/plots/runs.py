"""Plots. They draw results and compute nothing (beyond r - y for an error axis).

Every function takes an optional ``ax`` (or ``axes``) to draw into and returns the
matplotlib Figure. Figures are made without pyplot, so importing or calling this module
never chooses or changes a backend: a notebook keeps its own, and the command line saves
with whatever it set.

Trials longer than a figure has pixel columns are drawn through their M4 envelope
(:mod:`ilctrack.plots.decimate`): the same picture from a few thousand of the samples.
Short trials (the paper's 100 samples) are drawn sample for sample.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from ilctrack.controllers import REGISTRY
from ilctrack.experiment.runner import RunResult
from ilctrack.plots.decimate import envelope, envelope_indices

NORM_NAMES = {"inf": "max |e| (inf-norm)", "2": "||e||_2 (2-norm)", "rms": "rms of e"}


def label(kind: str) -> str:
    spec = REGISTRY.get(kind)
    return spec.label if spec is not None else kind


def as_text(text: str) -> str:
    """A user's text (a signal name or unit) as matplotlib draws it literally: each ``$``
    escaped, so ``$\\foo$`` is not parsed as mathtext (where it would fail, or render
    as something else)."""
    return text.replace("$", r"\$")


def _names(result: RunResult, which: str) -> list[str]:
    """'name [unit]' of each output or input, from the config's `signals` if given."""
    given = getattr(result.config.signals, which)
    width = result.reference.shape[1] if which == "outputs" else result.inputs.shape[2]
    letter = "y" if which == "outputs" else "u"
    if given is None:
        return [f"{letter}[{i}]" for i in range(width)]
    return [as_text(f"{s.name} [{s.unit}]" if s.unit else s.name) for s in given]


def signal_unit(signals, which: str = "outputs") -> str:
    """`` [unit]`` when every output (or input) of a config's ``signals`` has the same
    unit, else '' (no units given, or several); as text, not mathtext."""
    given = getattr(signals, which)
    units = {s.unit for s in given} if given else {""}
    return f" [{as_text(units.pop())}]" if len(units) == 1 and "" not in units else ""


def _common_unit(result: RunResult, which: str = "outputs") -> str:
    return signal_unit(result.config.signals, which)


def _shared_unit(results: list[RunResult]) -> str:
    """`` [unit]`` of the outputs when every run has one and the same, else ''."""
    units = {_common_unit(r) for r in results}
    return units.pop() if len(units) == 1 else ""


# What the x axis of an error plot counts: the run's trials, or the trials on the plant
# (a model-free law runs extra experiments between its trials).
AGAINST = ("trial", "plant_trial")


def _trial_axis(result: RunResult, against: str) -> np.ndarray:
    """The x value of each trial: its index, or the plant trials run up to it."""
    if against not in AGAINST:
        raise ValueError(f"against must be one of {AGAINST}, got {against!r}")
    if against == "plant_trial" and result.plant_trials_at:
        return np.asarray(result.plant_trials_at, dtype=float)
    return np.arange(len(result.error_history), dtype=float)


def _trials_text(count: int) -> str:
    return f"{count} trial" if count == 1 else f"{count} trials"


def _runs_extra_experiments(result: RunResult) -> bool:
    at = result.plant_trials_at
    return bool(at) and at != list(range(1, len(at) + 1))


def _axes(ax, figsize):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize)
    return fig, fig.add_subplot()


def _curves(result: RunResult) -> list:
    outputs = result.outputs
    curves = [("reference", result.reference, {"color": "k", "ls": "--", "lw": 1.5})]
    if result.planned_outputs is not None:
        curves.append(("planned (nominal model)", result.planned_outputs, {"color": "C2"}))
    if len(outputs):
        if len(outputs) > 1:
            curves.append(("trial 0", outputs[0], {"color": "C1", "alpha": 0.7}))
        curves.append((f"trial {len(outputs) - 1} (actual plant)", outputs[-1], {"color": "C0"}))
    return curves


def plot_path(result: RunResult, ax=None, title: str | None = None) -> Figure:
    """The planar output path against the reference (``signals.planar``: two outputs that
    are a position), first and last trial, and the planned nominal path if there is one."""
    fig, ax = _axes(ax, (5.5, 5))
    x_name, y_name = _names(result, "outputs")
    for name, y, style in _curves(result):
        # the path's envelope in time: per column of samples, the extremes of x and of y
        path = y[envelope_indices(y[:, :2])]
        ax.plot(path[:, 0], path[:, 1], label=name, **style)
    ax.set_xlabel(x_name)
    ax.set_ylabel(y_name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    kind = result.config.controller.kind
    ax.set_title(title or f"{label(kind)}: output path vs reference")
    return fig


def plot_outputs(
    result: RunResult, axes: Sequence | None = None, title: str | None = None
) -> Figure:
    """Each output against time, with the reference (first and last trial, planned path)."""
    p = result.reference.shape[1]
    if axes is None:
        fig = Figure(figsize=(7, 2 + 1.5 * p))
        axes = fig.subplots(p, 1, sharex=True, squeeze=False)[:, 0]
    fig = axes[0].figure
    names = _names(result, "outputs")
    for name, y, style in _curves(result):
        for i, ax in enumerate(axes):
            t, channel = envelope(result.t_y, y[:, i])
            ax.plot(t, channel, label=name if i == 0 else None, **style)
    for ax, name in zip(axes, names, strict=True):
        ax.set_ylabel(name)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(fontsize=8)
    kind = result.config.controller.kind
    axes[0].set_title(title or f"{label(kind)}: outputs vs reference")
    return fig


def _no_trials(ax, result: RunResult) -> bool:
    """Say so on the axes when the run ended before its first trial (a failed solve)."""
    if len(result.error_history):
        return False
    ax.text(
        0.5,
        0.5,
        f"no trial ran ({result.status})",
        ha="center",
        va="center",
        transform=ax.transAxes,
    )
    return True


def _iteration_axis(ax, against: str = "trial") -> None:
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    if against == "plant_trial":
        ax.set_xlim(left=0.5)  # the first trial is plant trial 1
        ax.set_xlabel("trials on the plant (requested experiments included)")
    else:
        ax.set_xlim(left=-0.5)  # trial 0 visible, off the frame
        ax.set_xlabel("trial (iteration)")
    ax.grid(True, which="both", alpha=0.3)


def _extended(x, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """np.interp, continued past both ends along the end segments (slope 1 for a single
    point), so an axis made with it is monotone beyond the data too."""
    x = np.asarray(x, dtype=float)
    if len(xp) < 2:
        return fp[0] + (x - xp[0])
    inside = np.interp(x, xp, fp)
    low = fp[0] + (x - xp[0]) * (fp[1] - fp[0]) / (xp[1] - xp[0])
    high = fp[-1] + (x - xp[-1]) * (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
    return np.where(x < xp[0], low, np.where(x > xp[-1], high, inside))


def _plant_trial_axis(ax, result: RunResult) -> None:
    """A second x axis, on top, counting trials on the plant (plant_trials_at)."""
    k = np.arange(len(result.plant_trials_at), dtype=float)
    at = np.asarray(result.plant_trials_at, dtype=float)
    top = ax.secondary_xaxis(
        "top", functions=(lambda x: _extended(x, k, at), lambda x: _extended(x, at, k))
    )
    top.xaxis.set_major_locator(MaxNLocator(integer=True))
    top.set_xlabel("trials on the plant (requested experiments included)")


def plot_error_history(
    result: RunResult, ax=None, title: str | None = None, against: str = "trial"
) -> Figure:
    """norm(e) per trial on a log axis, with the tolerance. ``against``: ``"trial"`` (the
    run's trials, with a second axis counting plant trials when the law runs extra
    experiments) or ``"plant_trial"`` (the trials on the plant)."""
    params = result.config.controller
    fig, ax = _axes(ax, (6, 4))
    x = _trial_axis(result, against)
    if not _no_trials(ax, result):
        errors = np.asarray(result.error_history, dtype=float)
        finite = np.isfinite(errors)  # a diverged trial's error may be nan or inf
        ax.semilogy(x[finite], errors[finite], "o-", ms=3, label=label(params.kind))
        if not finite.any():  # nothing to scale the axis on but the tolerance
            ax.set_ylim(params.tolerance / 10, params.tolerance * 10)
            ax.set_xlim(-0.5, x[-1] + 0.5 if len(x) else 0.5)
        if not finite.all():
            ax.text(
                0.98,
                0.02,
                _trials_text(int((~finite).sum())) + " with no finite error",
                ha="right",
                va="bottom",
                fontsize=8,
                transform=ax.transAxes,
            )
        ax.axhline(
            params.tolerance, color="k", ls=":", lw=1, label=f"tolerance {params.tolerance:g}"
        )
        ax.legend(fontsize=8)
        if against == "trial" and _runs_extra_experiments(result):
            _plant_trial_axis(ax, result)
    _iteration_axis(ax, against)
    ax.set_ylabel(f"{NORM_NAMES[params.norm]}{_common_unit(result)}")
    ax.set_title(title or f"{label(params.kind)}: tracking error over trials ({result.status})")
    return fig


def plot_inputs(result: RunResult, ax=None) -> Figure:
    """The last trial's inputs against time, with the input limits."""
    fig, ax = _axes(ax, (7, 3.5))
    if len(result.inputs):
        for i, name in enumerate(_names(result, "inputs")):
            t, channel = envelope(result.t_u, result.inputs[-1][:, i])
            ax.step(t, channel, where="post", label=name)
    limits = result.config.input_limits
    if limits is not None and len(result.inputs):
        # Limits far outside what the inputs reached would flatten the plot (or overflow it).
        reach = 10 * max(float(np.nanmax(np.abs(result.inputs[-1]), initial=0.0)), 1.0)
        for which, limit in zip(("min", "max"), limits, strict=True):
            if abs(limit) <= reach:
                ax.axhline(limit, color="k", ls=":", lw=1, label=f"input limit ({which}) {limit:g}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"input{_common_unit(result, 'inputs')}")
    ax.set_title(f"inputs of the last trial ({len(result.inputs)} trials)")
    if not _no_trials(ax, result):
        ax.legend(fontsize=8)
    return fig


def plot_run(result: RunResult) -> dict[str, Figure]:
    """The figures of one run: ``path`` (x-y when the outputs are planar, else outputs
    against time), ``error`` and ``inputs``."""
    planar = result.config.signals.planar
    return {
        "path": plot_path(result) if planar else plot_outputs(result),
        "error": plot_error_history(result),
        "inputs": plot_inputs(result),
    }


def plot_compare(
    results: list[RunResult], ax=None, title: str | None = None, against: str = "trial"
) -> Figure:
    """Error vs trial for several runs on one log axis; ``against="plant_trial"`` draws
    them against the trials on the plant (a model-free law's experiments included)."""
    fig, ax = _axes(ax, (7, 4.5))
    for result in results:
        errors = np.asarray(result.error_history, dtype=float)
        x = _trial_axis(result, against)
        params = result.config.controller
        name = REGISTRY[params.kind].label_for(params)
        (line,) = ax.semilogy(x, errors, "o-", ms=3, label=f"{name} ({result.config.name})")
        if result.noise_free_error_history:  # measured under noise: what the plant did, too
            clean = np.asarray(result.noise_free_error_history, dtype=float)
            ax.semilogy(
                x[: len(clean)],
                clean,
                "--",
                color=line.get_color(),
                lw=1,
                label=f"{name}, noise-free",
            )
    for tol in sorted({r.config.controller.tolerance for r in results}):
        ax.axhline(tol, color="k", ls=":", lw=1, label=f"tolerance {tol:g}")
    norms = {NORM_NAMES[r.config.controller.norm] for r in results}
    unit = _shared_unit(results)
    ax.set_ylabel(norms.pop() + unit if len(norms) == 1 else "tracking error (norms differ)")
    _iteration_axis(ax, against)
    ax.set_title(title or "tracking error over trials")
    ax.legend(fontsize=8)
    return fig


# PNG deflate level for figures: 1 (zlib's fastest) rather than Pillow's 6. On the three
# figures of the paper's ILC-QP run, 6 took 0.10 s of encoding and 1 a third of it, for files
# 16% larger (115 KB against 134 KB; measured, issue 21).
PNG_COMPRESS_LEVEL = 1
# A run folder's figures are a preview: 100 dpi (700 x 350 pixels for the inputs), readable,
# and a third fewer pixels to rasterise and encode than the paper figures' 120.
RUN_DPI = 100


def save_figure(fig: Figure, path: Path, *, tight: bool = True, dpi: int = 120) -> Path:
    """Save as PNG at ``dpi``. ``tight`` fits the margins to the labels (tight_layout: a
    whole extra draw, about as costly as the save); without it the margins are fixed in
    inches (:func:`fixed_margins`), enough for the labels ilctrack's own figures carry."""
    if tight:
        fig.tight_layout()
    else:
        fixed_margins(fig)
    fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    return path


# Margins in inches: room for a y label and its tick labels on the left, the x label
# below, the title above (the run figures' labels are at most this wide).
MARGINS_IN = {"left": 0.9, "right": 0.2, "bottom": 0.55, "top": 0.4, "between": 0.25}


def fixed_margins(fig: Figure) -> None:
    """Place the subplots with :data:`MARGINS_IN`, without drawing (tight_layout draws)."""
    width, height = fig.get_size_inches()
    rows = max(1, len(fig.axes))
    m = MARGINS_IN
    fig.subplots_adjust(
        left=m["left"] / width,
        right=1 - m["right"] / width,
        bottom=m["bottom"] / height,
        top=1 - m["top"] / height,
        hspace=m["between"] * rows / max(height - m["top"] - m["bottom"], 1e-3),
    )
    for ax in fig.axes:
        # A title over an axes with nothing on top sits at y = 1 (plus its pad), where
        # matplotlib's automatic placement puts it too (the same pixels; measured), without
        # the bounding boxes of every tick label it measures at each draw to find that out
        # (a tenth of a run figure's save). Over a second x axis on top (a model-free
        # law's plant trials, a secondary axes) the automatic placement stays.
        if not ax.child_axes and ax.get_title():
            ax.set_title(ax.get_title(), y=1.0)


# The files of a run folder, by figure name.
RUN_FIGURE_FILES = {"path": "trajectory.png", "error": "error.png", "inputs": "inputs.png"}


def save_run_figures(result: RunResult, folder: Path) -> list[Path]:
    """The three figures of a run folder, with fixed margins: a run's figures are a
    preview; the paper's figures (:mod:`ilctrack.paper.figures`) keep tight margins."""
    figures = plot_run(result)
    return [
        save_figure(figures[name], folder / file, tight=False, dpi=RUN_DPI)
        for name, file in RUN_FIGURE_FILES.items()
    ]
