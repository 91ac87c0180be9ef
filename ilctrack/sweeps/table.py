"""A sweep's table (``sweep.parquet``, ``sweep.csv``) and its ``summary.md``.

A row a point: ``key`` (the hash of the resolved config), the axis values (one column a
dotted key), then :data:`ilctrack.sweeps.spec.COLUMNS`.
"""

from __future__ import annotations

import csv
import json
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from ilctrack.sweeps.spec import COLUMNS, Sweep

CONVERGED = "converged"


def columns(rows: list[dict[str, Any]]) -> list[str]:
    """``key``, then the axes (in first-seen order), then the result columns."""
    seen: dict[str, None] = {"key": None}
    for row in rows:
        for name in row:
            if name not in COLUMNS:
                seen.setdefault(name, None)
    return [*seen, *COLUMNS]


def _arrow_column(values: list[Any]):
    import pyarrow as pa

    if any(isinstance(v, dict) for v in values):  # whole controllers: JSON, as given
        return pa.array([None if v is None else json.dumps(v) for v in values], pa.string())
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        # mixed types in one axis (a number and a string): JSON text, losslessly
        return pa.array([None if v is None else json.dumps(v) for v in values], pa.string())


def write_parquet(rows: list[dict[str, Any]], path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    names = columns(rows)
    table = pa.table({n: _arrow_column([row.get(n) for row in rows]) for n in names})
    pq.write_table(table, path)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # round-trips exactly
    if isinstance(value, list | dict):
        return json.dumps(value)
    return str(value)


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    names = columns(rows)
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(names)
        for row in rows:
            writer.writerow([_cell(row.get(n)) for n in names])


def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a sweep table: ``sweep.parquet`` (or ``sweep.csv``, its cells as
    text), or the one inside a sweep folder."""
    path = Path(path)
    if path.is_dir():
        parquet = path / "sweep.parquet"
        path = parquet if parquet.exists() else path / "sweep.csv"
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        return pq.read_table(path).to_pylist()
    with open(path, newline="") as f:
        return [{k: (v if v != "" else None) for k, v in r.items()} for r in csv.DictReader(f)]


def is_sweep_table(path: str | Path) -> bool:
    path = Path(path)
    if path.is_dir():
        return (path / "sweep.parquet").exists() or (path / "sweep.csv").exists()
    return path.name in ("sweep.parquet", "sweep.csv") and path.is_file()


def _number(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def criterion_of(row: dict[str, Any]) -> tuple[float | None, float | None, str]:
    """``(2-norm, spectral radius, which)`` of the operator e_{k+1} = M e_k of the row's
    law: the law's own ``I - G_actual L`` when it has a linear update (ILC-LQR, ILC-PD),
    eq. 47's ``I - G_actual G_nominal^-1`` for ILC-QP (whose L is G_nominal^-1), none
    for the others (MPC does not learn; ILC-MF's step is not a fixed L)."""
    if _number(row.get("law_norm_2")) is not None:
        return _number(row["law_norm_2"]), _number(row.get("law_spectral_radius")), "law"
    if row.get("controller") == "ilc_qp":
        return _number(row.get("eq47_norm_2")), _number(row.get("eq47_spectral_radius")), "eq47"
    return None, None, ""


def _truthy(value: Any) -> bool:
    return value is True or value == "True" or value == "true"


def surprises(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Where the criterion and the iteration disagree in the direction a user may not
    expect: ``conservative`` (2-norm >= 1, a sufficient condition only, yet the run
    converged) and ``transient`` (spectral radius < 1, yet the error grew first: some
    trial's error exceeded the first trial's, peak transient > 1)."""
    out: dict[str, list[dict[str, Any]]] = {"conservative": [], "transient": []}
    for row in rows:
        norm_2, radius, _ = criterion_of(row)
        if norm_2 is not None and norm_2 >= 1 and row.get("status") == CONVERGED:
            out["conservative"].append(row)
        peak = _number(row.get("peak_transient"))
        if radius is not None and radius < 1 and peak is not None and peak > 1:
            out["transient"].append(row)
    return out


def _axis_range(rows: list[dict[str, Any]], key: str) -> str:
    values = sorted(v for v in (_number(r.get(key)) for r in rows) if v is not None)
    if not values:
        return "none"
    return f"{values[0]:.4g} .. {values[-1]:.4g} ({len(values)} points)"


def summary_markdown(rows: list[dict[str, Any]], sweep: Sweep) -> str:
    from ilctrack.sweeps.spec import numeric_axes

    mismatch = numeric_axes(sweep)
    lines = [
        f"# Sweep {sweep.name}",
        "",
        f"Base config: `{sweep.base_path}`; {len(rows)} points over "
        f"{', '.join(f'`{a}`' for a in sweep.axes)}.",
        "",
        "## Outcomes",
        "",
        "| controller | points | " + " | ".join(_statuses(rows)) + " |",
        "|---|---|" + "---|" * len(_statuses(rows)),
    ]
    by_law: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        by_law[str(row.get("label") or row.get("controller"))].append(row)
    for law, law_rows in by_law.items():
        counts = Counter(r["status"] for r in law_rows)
        cells = " | ".join(str(counts.get(s, 0)) for s in _statuses(rows))
        lines.append(f"| {law} | {len(law_rows)} | {cells} |")
    if mismatch:
        lines += ["", "## Where learning converged", ""]
        for law, law_rows in by_law.items():
            if all(r["status"] == "completed" for r in law_rows):
                continue  # a controller that does not learn (MPC): nothing to converge
            ok = [r for r in law_rows if r["status"] == CONVERGED]
            for key in mismatch:
                lines.append(f"- {law}: `{key}` {_axis_range(ok, key)}")
            guaranteed = [r for r in law_rows if _below_one(criterion_of(r)[0])]
            if any(criterion_of(r)[2] for r in law_rows):
                for key in mismatch:
                    lines.append(
                        f"- {law}: criterion 2-norm < 1 for `{key}` {_axis_range(guaranteed, key)}"
                    )
    found = surprises(rows)
    lines += [
        "",
        "## Criterion vs. reality",
        "",
        f"- 2-norm >= 1 but the run converged: {len(found['conservative'])} points "
        "(eq. 47 is sufficient, not necessary)",
        f"- spectral radius < 1 but the error grew first: {len(found['transient'])} points "
        "(the spectral radius promises convergence in the end, not at every trial)",
    ]
    for what, found_rows in found.items():
        for row in found_rows[:10]:
            values = ", ".join(
                [str(row.get("controller"))] + [f"{k}={row.get(k)}" for k in mismatch]
            )
            norm_2, radius, _ = criterion_of(row)
            lines.append(
                f"  - {what}: {values}: 2-norm {norm_2:.3g}, spectral radius "
                f"{radius if radius is None else f'{radius:.3g}'}, peak transient "
                f"{row.get('peak_transient')}, status {row['status']}"
            )
    # completed: a controller that does not learn ran its trials, a result like any other
    outcomes = (CONVERGED, "max_iterations", "diverged", "completed")
    failed = [r for r in rows if r["status"] not in outcomes]
    if failed:
        lines += ["", "## Points without a result", ""]
        for row in failed[:20]:
            lines.append(f"- `{row['key'][:12]}` {row['status']}: {row.get('message') or ''}")
    return "\n".join(lines) + "\n"


def _below_one(value: float | None) -> bool:
    return value is not None and value < 1


def _statuses(rows: list[dict[str, Any]]) -> list[str]:
    order = ["converged", "max_iterations", "diverged", "solver_failed"]
    extra = sorted({r["status"] for r in rows} - set(order))
    return order + extra
