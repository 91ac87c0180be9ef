"""Several runs side by side: the paper's Table 1 with measured columns."""

from __future__ import annotations

from ilctrack.plotting import LABELS
from ilctrack.results import finite_or_none
from ilctrack.runner import MODEL_REQUIRED, RunResult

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
    if result.status == "diverged":
        return "diverged"
    if result.status == "solver_failed":
        return "solver failed"
    return "no convergence"


def table_rows(results: list[RunResult]) -> list[dict]:
    rows = []
    for result in results:
        kind = result.config.controller.kind
        paper_model, paper_speed = PAPER_TABLE.get(kind, ("", ""))
        rows.append(
            {
                "name": result.config.name,
                "controller": LABELS.get(kind, kind),
                "kind": kind,
                "model_required": MODEL_REQUIRED.get(kind, ""),
                "paper_model_required": paper_model,
                "paper_convergence": paper_speed,
                "convergence": convergence_text(result),
                "status": result.status,
                "iterations": result.iterations,
                "final_error": finite_or_none(result.error_history[-1])
                if result.error_history
                else None,
                "norm": result.config.controller.norm,
                "tolerance": result.config.controller.tolerance,
                "plant_trials": result.plant_trials,
            }
        )
    return rows


def table_markdown(rows: list[dict]) -> str:
    header = (
        "| Controller | Model required | Paper: model | Paper: convergence "
        "| Measured: convergence | Final error | Trials on the plant |\n"
        "|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for row in rows:
        final = "n/a" if row["final_error"] is None else f"{row['final_error']:.3g}"
        lines.append(
            f"| {row['controller']} | {row['model_required']} | {row['paper_model_required']} "
            f"| {row['paper_convergence']} | {row['convergence']} "
            f"| {final} ({row['norm']}-norm) | {row['plant_trials']} |"
        )
    return header + "\n".join(lines) + "\n"
