"""A sweep's figures. Like :mod:`ilctrack.plots.runs`: they draw rows and compute nothing
(beyond where the criterion's 2-norm crosses 1 between two points), take ``ax=`` and
return the matplotlib Figure, without pyplot.

* :func:`plot_convergence_map`: observed iterations against the mismatch axes, with
  where the criterion's 2-norm crosses 1.
* :func:`plot_criterion_vs_reality`: peak transient error against the 2-norm and the
  spectral radius, marking where they and the iteration disagree.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ilctrack.plots.runs import label
from ilctrack.sweeps.table import CONVERGED, _number, criterion_of, surprises


def _nan(value: float | None) -> float:
    return math.nan if value is None else value


def _axes(ax, figsize):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize)
    return fig, fig.add_subplot()


def _group_name(row: dict[str, Any], groups: list[str]) -> str:
    if not groups:
        return str(row.get("label") or label(str(row.get("controller"))))
    parts = []
    for key in groups:
        value = row.get(key)
        if isinstance(value, dict) and "kind" in value:  # an axis of whole controllers
            parts.append(str(row.get("label") or label(str(value["kind"]))))
            continue
        is_kind = key in ("controller.kind", "axis:controller.kind")
        parts.append(label(str(value)) if is_kind else f"{key}={value}")
    return ", ".join(parts)


def _grouped(rows, groups) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        out[_group_name(row, groups)].append(row)
    return out


def crossings(x: np.ndarray, norm_2: np.ndarray) -> list[float]:
    """Where ``norm_2 - 1`` changes sign along sorted ``x`` (linear interpolation)."""
    out = []
    d = norm_2 - 1.0
    for i in range(len(x) - 1):
        if not (np.isfinite(d[i]) and np.isfinite(d[i + 1])):
            continue
        if d[i] == 0:
            out.append(float(x[i]))
        elif d[i] * d[i + 1] < 0:
            out.append(float(x[i] - d[i] * (x[i + 1] - x[i]) / (d[i + 1] - d[i])))
    return out


def plot_convergence_map(
    rows: list[dict[str, Any]], mismatch: list[str], groups: list[str], ax=None
) -> Figure:
    """Observed iterations (the trial index at which the error fell below the tolerance)
    over one mismatch axis, a line a group (a law), runs that did not converge marked
    above the plot; dashed lines where the law's criterion 2-norm crosses 1. With two
    mismatch axes, a scatter over both, coloured by iterations, with the contour of the
    2-norm at 1."""
    if len(mismatch) >= 2:
        return _map_2d(rows, mismatch[:2], groups, ax)
    fig, ax = _axes(ax, (7, 4.5))
    if not mismatch:
        ax.text(0.5, 0.5, "no numeric axis to map over", ha="center", transform=ax.transAxes)
        return fig
    key = mismatch[0]
    iterations = [_number(r.get("iterations")) for r in rows]
    top = max([i for i in iterations if i is not None] + [1]) * 1.08 + 1
    for i, (name, group) in enumerate(_grouped(rows, groups).items()):
        color = f"C{i % 10}"
        group = sorted(group, key=lambda r: _nan(_number(r.get(key))))
        x = np.array([_number(r.get(key)) for r in group], dtype=float)
        its = np.array(
            [_number(r.get("iterations")) if r["status"] == CONVERGED else np.nan for r in group],
            dtype=float,
        )
        ax.plot(x, its, "o-", ms=3, color=color, label=name)
        failed = ~np.isfinite(its)
        if failed.any():
            ax.plot(x[failed], np.full(failed.sum(), top), "x", color=color, ms=5)
        norm_2 = np.array([_nan(criterion_of(r)[0]) for r in group], dtype=float)
        for j, at in enumerate(crossings(x, norm_2)):
            ax.axvline(
                at, color=color, ls="--", lw=1, label="criterion 2-norm = 1" if j == 0 else None
            )
    ax.axhline(top, color="0.6", lw=0.5)
    ax.text(ax.get_xlim()[0], top, " x: did not converge", va="bottom", fontsize=8, color="0.3")
    ax.set_xlabel(key)
    ax.set_ylabel("iterations to converge")
    ax.set_ylim(0, top * 1.08)
    ax.set_title("Convergence map: observed iterations vs. mismatch")
    ax.legend(fontsize=8)
    return fig


def _map_2d(rows, keys, groups, ax) -> Figure:
    named = _grouped(rows, groups)
    if ax is not None:
        fig, axes = ax.figure, [ax] * len(named)
    else:
        fig = Figure(figsize=(5 * len(named), 4.5))
        axes = fig.subplots(1, len(named), squeeze=False)[0]
    for ax, (name, group) in zip(axes, named.items(), strict=True):
        x = np.array([_number(r.get(keys[0])) for r in group], dtype=float)
        y = np.array([_number(r.get(keys[1])) for r in group], dtype=float)
        ok = np.array([r["status"] == CONVERGED for r in group])
        its = np.array([_nan(_number(r.get("iterations"))) for r in group], dtype=float)
        dots = ax.scatter(x[ok], y[ok], c=its[ok], cmap="viridis", s=18)
        ax.scatter(x[~ok], y[~ok], marker="x", color="0.5", s=18, label="did not converge")
        if ok.any():
            fig.colorbar(dots, ax=ax, label="iterations")
        norm_2 = np.array([_nan(criterion_of(r)[0]) for r in group], dtype=float)
        finite = np.isfinite(norm_2)
        if finite.sum() >= 3 and (norm_2[finite] < 1).any() and (norm_2[finite] > 1).any():
            try:
                ax.tricontour(x[finite], y[finite], norm_2[finite], levels=[1.0], colors="k")
                ax.plot([], [], "k-", label="criterion 2-norm = 1")
            except (RuntimeError, ValueError):  # points on a line: no triangulation
                pass
        ax.set_xlabel(keys[0])
        ax.set_ylabel(keys[1])
        ax.set_title(name)
        ax.legend(fontsize=8)
    return fig


def plot_criterion_vs_reality(rows: list[dict[str, Any]], axes=None) -> Figure:
    """Peak transient error (largest error over the first trial's) against the law's
    criterion 2-norm (left) and spectral radius (right). Circled: 2-norm >= 1, yet it
    converged. Triangles: spectral radius < 1, yet the error grew first."""
    if axes is None:
        fig = Figure(figsize=(11, 4.5))
        axes = fig.subplots(1, 2)
    else:
        fig = axes[0].figure
    found = surprises(rows)
    conservative = {id(r) for r in found["conservative"]}
    transient = {id(r) for r in found["transient"]}
    judged = [r for r in rows if criterion_of(r)[0] is not None]
    for ax, index, name in ((axes[0], 0, "2-norm"), (axes[1], 1, "spectral radius")):
        for converged, color, text in ((True, "C0", "converged"), (False, "C3", "did not")):
            chosen = [r for r in judged if (r["status"] == CONVERGED) == converged]
            x = [criterion_of(r)[index] for r in chosen]
            y = [_nan(_number(r.get("peak_transient"))) for r in chosen]
            ax.scatter(x, y, s=14, color=color, label=f"{text} ({len(chosen)})")
        marks = conservative if index == 0 else transient
        marked = [r for r in judged if id(r) in marks]
        if marked:
            what = "2-norm >= 1, converged" if index == 0 else "radius < 1, error grew first"
            ax.scatter(
                [criterion_of(r)[index] for r in marked],
                [_nan(_number(r.get("peak_transient"))) for r in marked],
                s=60,
                facecolors="none",
                edgecolors="k",
                marker="o" if index == 0 else "^",
                label=f"{what} ({len(marked)})",
            )
        ax.axvline(1.0, color="0.4", ls="--", lw=1)
        ax.axhline(1.0, color="0.4", ls=":", lw=1)
        ax.set_yscale("log")
        ax.set_xlabel(f"criterion {name} of e_(k+1) = M e_k")
        ax.set_ylabel("peak transient error (max_k ||e_k|| / ||e_0||)")
        ax.set_title(f"{name} vs. what the iteration did")
        ax.legend(fontsize=8)
    return fig
