"""Plots. They draw results and compute nothing (beyond r - y for an error axis)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ilctrack.runner import RunResult  # noqa: E402

LABELS = {"mpc": "MPC", "dc": "DC", "ilc_qp": "ILC-QP", "ilc_lqr": "ILC-LQR", "ilc_mf": "ILC-MF"}


def _time(result: RunResult) -> np.ndarray:
    return result.config.dt * np.arange(1, result.reference.shape[0] + 1)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_path(result: RunResult, path: Path, title: str | None = None) -> Path:
    """The output path against the reference: the x-y plane for two outputs, else vs time.
    Shows the first and the last trial, and the planned nominal path if there is one."""
    ref, outputs = result.reference, result.outputs
    kind = result.config.controller.kind
    curves = [("reference", ref, {"color": "k", "ls": "--", "lw": 1.5})]
    if result.planned_outputs is not None:
        curves.append(("planned (nominal model)", result.planned_outputs, {"color": "C2"}))
    if len(outputs):
        if len(outputs) > 1:
            curves.append(("trial 0", outputs[0], {"color": "C1", "alpha": 0.7}))
        curves.append((f"trial {len(outputs) - 1} (actual plant)", outputs[-1], {"color": "C0"}))
    if ref.shape[1] == 2:
        fig, ax = plt.subplots(figsize=(5.5, 5))
        for label, y, style in curves:
            ax.plot(y[:, 0], y[:, 1], label=label, **style)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal", adjustable="datalim")
    else:
        fig, axes = plt.subplots(ref.shape[1], 1, figsize=(7, 2 + 1.5 * ref.shape[1]), sharex=True)
        axes = np.atleast_1d(axes)
        t = _time(result)
        for label, y, style in curves:
            for i, ax in enumerate(axes):
                ax.plot(t, y[:, i], label=label if i == 0 else None, **style)
                ax.set_ylabel(f"y[{i}]")
        axes[-1].set_xlabel("t [s]")
        ax = axes[0]
    ax.legend(fontsize=8)
    ax.set_title(title or f"{LABELS.get(kind, kind)}: output vs reference")
    return _save(fig, path)


def plot_path_vs_time(result: RunResult, path: Path, title: str) -> Path:
    """Each output against time, with the reference (paper Fig. 3 plots against time)."""
    t, ref = _time(result), result.reference
    fig, axes = plt.subplots(ref.shape[1], 1, figsize=(7, 2 + 1.5 * ref.shape[1]), sharex=True)
    axes = np.atleast_1d(axes)
    for i, ax in enumerate(axes):
        ax.plot(t, ref[:, i], "k--", label="reference")
        if result.planned_outputs is not None:
            ax.plot(t, result.planned_outputs[:, i], color="C2", label="planned (nominal)")
        if len(result.outputs):
            ax.plot(t, result.outputs[-1][:, i], color="C0", label="actual plant")
        ax.set_ylabel(f"y[{i}] [m]")
    axes[0].legend(fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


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


def _error_axes(ax, result: RunResult, label: str | None = None):
    errors = np.asarray(result.error_history, dtype=float)
    ax.semilogy(np.arange(len(errors)), errors, "o-", ms=3, label=label)
    return errors


def plot_error_history(result: RunResult, path: Path, title: str | None = None) -> Path:
    """norm(e) per trial on a log axis, with the tolerance."""
    params = result.config.controller
    fig, ax = plt.subplots(figsize=(6, 4))
    if not _no_trials(ax, result):
        _error_axes(ax, result)
        ax.axhline(
            params.tolerance, color="k", ls=":", lw=1, label=f"tolerance {params.tolerance:g}"
        )
        ax.legend(fontsize=8)
    ax.set_xlabel("iteration (trial)")
    ax.set_ylabel(f"{params.norm}-norm of tracking error [m]")
    kind = LABELS.get(params.kind, params.kind)
    ax.set_title(title or f"{kind}: tracking error over iterations ({result.status})")
    ax.grid(True, which="both", alpha=0.3)
    return _save(fig, path)


def plot_inputs(result: RunResult, path: Path) -> Path:
    """The last trial's inputs against time, with the input limits."""
    t = _time(result) - result.config.dt
    fig, ax = plt.subplots(figsize=(7, 3.5))
    if len(result.inputs):
        for i in range(result.inputs.shape[2]):
            ax.step(t, result.inputs[-1][:, i], where="post", label=f"u[{i}]")
    if result.config.input_limits is not None and len(result.inputs):
        # Limits far outside what the inputs reached would flatten the plot (or overflow it).
        reach = 10 * max(float(np.nanmax(np.abs(result.inputs[-1]), initial=0.0)), 1.0)
        for limit in result.config.input_limits:
            if abs(limit) <= reach:
                ax.axhline(limit, color="k", ls=":", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("input [m/s^2]")
    ax.set_title(f"inputs of the last trial ({len(result.inputs)} trials)")
    if not _no_trials(ax, result):
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_run(result: RunResult, folder: Path) -> list[Path]:
    return [
        plot_path(result, folder / "trajectory.png"),
        plot_error_history(result, folder / "error.png"),
        plot_inputs(result, folder / "inputs.png"),
    ]


def plot_compare(results: list[RunResult], path: Path, title: str | None = None) -> Path:
    """Error vs iteration for several controllers on one log axis."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for result in results:
        kind = result.config.controller.kind
        _error_axes(ax, result, label=f"{LABELS.get(kind, kind)} ({result.config.name})")
    tolerances = {r.config.controller.tolerance for r in results}
    for tol in tolerances:
        ax.axhline(tol, color="k", ls=":", lw=1)
    ax.set_xlabel("iteration (trial)")
    ax.set_ylabel("tracking error [m]")
    ax.set_title(title or "tracking error over iterations")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)
