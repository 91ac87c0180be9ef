"""Several runs side by side: the paper's Table 1 with measured columns."""

from __future__ import annotations

from dataclasses import dataclass

from ilctrack.controllers import REGISTRY
from ilctrack.experiment.runner import RunResult, RunStatus, run_experiment
from ilctrack.results.metrics import Metrics, finite_or_none

# What the paper's Table 1 says (it has no ILC-MF row; section 4.1 calls it slower).
PAPER_TABLE = {
    "mpc": ("Most Accurate", "No Convergence"),
    "ilc_qp": ("Less Accurate", "< 10 iterations"),
    "ilc_lqr": ("Less Accurate", "< 10 iterations"),
    "ilc_mf": ("(not in Table 1)", "(slower than model-based, Fig. 7)"),
}


def convergence_text(result: RunResult) -> str:
    if result.converged:
        return f"{result.iterations} iterations"
    return {
        RunStatus.DIVERGED: "diverged",
        RunStatus.SOLVER_FAILED: "solver failed",
    }.get(result.status, "no convergence")


def _paper_cells(kind: str | None, paper: bool) -> dict:
    """The paper's Table 1 cells of a row: only when the rows are the paper's setup."""
    if not paper:
        return {}
    paper_model, paper_speed = PAPER_TABLE.get(kind, ("", ""))
    return {"paper_model_required": paper_model, "paper_convergence": paper_speed}


def table_rows(results: list[RunResult], *, paper: bool = True) -> list[dict]:
    """One row a run. ``paper``: add what the paper's Table 1 says for the law
    (``paper_model_required``, ``paper_convergence``): for the paper's setup only."""
    rows = []
    for result in results:
        kind = result.config.controller.kind
        spec = REGISTRY[kind]
        final = result.error_history[-1] if result.error_history else None
        metrics = Metrics.of(result)
        rows.append(
            {
                "name": result.config.name,
                "controller": spec.label_for(result.config.controller),
                "kind": kind,
                "model_required": spec.doc.model_required,
                **_paper_cells(kind, paper),
                "convergence": convergence_text(result),
                "status": result.status.value,
                "iterations": result.iterations,
                "final_error": None if final is None else finite_or_none(final),
                "norm": result.config.controller.norm,
                "tolerance": result.config.controller.tolerance,
                "plant_trials": result.plant_trials,
                "max_abs_input": metrics.max_abs_input,
                "limit_violation": metrics.limit_violation,
                # under measurement noise: what the plant really did (the output without n)
                "noise_free_final_error": None
                if not result.noise_free_error_history
                else finite_or_none(result.noise_free_error_history[-1]),
            }
        )
    return rows


def input_text(row: dict) -> str:
    if row.get("max_abs_input") is None:
        return "n/a"
    violation = row.get("limit_violation")
    return (
        f"{row['max_abs_input']:.3g} ({violation:.3g})"
        if violation
        else f"{row['max_abs_input']:.3g}"
    )


def table_markdown(rows: list[dict]) -> str:
    """The rows as a markdown table; the paper's columns when the rows have them."""
    noisy = any(row.get("noise_free_final_error") is not None for row in rows)
    paper = any("paper_convergence" in row for row in rows)
    header = (
        "| Controller | Model required "
        + ("| Paper: model | Paper: convergence " if paper else "")
        + "| Measured: convergence | Final error "
        + ("| Final error, noise-free " if noisy else "")
        + "| Trials on the plant | Max \\|u\\| (limit violation) |\n"
        + "|---" * (6 + 2 * paper + noisy)
        + "|\n"
    )
    lines = []
    for row in rows:
        final = "n/a" if row["final_error"] is None else f"{row['final_error']:.3g}"
        clean = row.get("noise_free_final_error")
        clean_cell = ("n/a" if clean is None else f"{clean:.3g}") if noisy else None
        paper_cells = (
            f"| {row.get('paper_model_required', '')} | {row.get('paper_convergence', '')} "
            if paper
            else ""
        )
        lines.append(
            f"| {row['controller']} | {row['model_required']} "
            + paper_cells
            + f"| {row['convergence']} "
            f"| {final} ({row['norm']}-norm) "
            + ("" if clean_cell is None else f"| {clean_cell} ")
            + f"| {row['plant_trials']} | {input_text(row)} |"
        )
    return header + "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Comparison:
    """Runs side by side: ``rows`` (one dict per run, the measured Table 1) and the
    results behind them."""

    results: list[RunResult]
    rows: list[dict]

    def markdown(self) -> str:
        return table_markdown(self.rows)

    def plot(self, against: str = "trial"):
        """Error against trial (``against="plant_trial"``: against trials on the plant)."""
        from ilctrack.plots.runs import plot_compare

        return plot_compare(self.results, against=against)


def compare(configs, *, run=run_experiment, paper: bool = False) -> Comparison:
    """Run every config (validated :class:`~ilctrack.config.experiment.ExperimentConfig`) and
    tabulate them; ``paper`` adds the paper's Table 1 columns (for the paper's setup:
    ``ilctrack.paper.configs.is_paper_setup`` decides)."""
    results = [run(cfg) for cfg in configs]
    return Comparison(results=results, rows=table_rows(results, paper=paper))


def _sweep_convergence(row: dict) -> str:
    if row.get("status") == RunStatus.CONVERGED.value:
        return f"{row.get('iterations')} iterations"
    return {
        RunStatus.DIVERGED.value: "diverged",
        RunStatus.SOLVER_FAILED.value: "solver failed",
        RunStatus.MAX_ITERATIONS.value: "no convergence",
    }.get(row.get("status"), str(row.get("status")))


def _int_or_none(value) -> int | None:
    return None if value in (None, "") else int(float(value))


def _float_or_none(value) -> float | None:
    return None if value in (None, "") else finite_or_none(float(value))


def sweep_table_rows(path, *, paper: bool = False) -> list[dict]:
    """The rows of a sweep's table (``sweep.parquet`` or ``sweep.csv``, or a sweep folder)
    as Table-1 rows (the keys of :func:`table_rows`), one a point, named by its axis
    values."""
    from ilctrack.sweeps.spec import COLUMNS
    from ilctrack.sweeps.table import axis_labels, read_table

    labels = axis_labels(path)  # an axis's label: names it, where the sweep file gave one
    rows = []
    for row in read_table(path):
        kind = row.get("controller")
        spec = REGISTRY.get(kind)
        axes = {k: v for k, v in row.items() if k not in COLUMNS and k != "key"}
        point = ", ".join(f"{labels.get(k, k)}={v}" for k, v in axes.items())
        rows.append(
            {
                "name": f"{row.get('name')} ({point})" if point else str(row.get("name")),
                "controller": row.get("label") or (spec.label if spec is not None else str(kind)),
                "kind": kind,
                "model_required": spec.doc.model_required if spec is not None else "",
                **_paper_cells(kind, paper),
                "convergence": _sweep_convergence(row),
                "status": row.get("status"),
                "iterations": _int_or_none(row.get("iterations")),
                "final_error": _float_or_none(row.get("final_error")),
                "norm": row.get("norm"),
                "tolerance": _float_or_none(row.get("tolerance")),
                "plant_trials": _int_or_none(row.get("plant_trials")),
            }
        )
    return rows
