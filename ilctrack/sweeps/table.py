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


# The most bytes of a sweep table `compare` reads: 100,000 points (MAX_POINTS) of ~40
# columns are ~60 MB of csv.
MAX_TABLE_BYTES = 256 << 20
# Columns `compare` needs of a sweep table; integer and number columns (empty: none).
REQUIRED_COLUMNS = (
    "key",
    "name",
    "controller",
    "status",
    "iterations",
    "plant_trials",
    "final_error",
    "tolerance",
    "norm",
)
INTEGER_COLUMNS = ("iterations", "trials", "plant_trials")
NUMBER_COLUMNS = (
    "first_error",
    "final_error",
    "tolerance",
    "peak_transient",
    "wall_time_s",
    *(f"{p}_{c}" for p in ("eq47", "law") for c in ("norm_2", "norm_inf", "spectral_radius")),
)


class BadTable(ValueError):
    """A sweep table that is not what a sweep writes: one line naming the file."""


def _table_bytes(path: Path) -> bytes:
    from ilctrack.sweeps.spec import read_bounded

    try:
        return read_bounded(path, MAX_TABLE_BYTES)
    except FileNotFoundError:
        raise BadTable(f"{path}: no such file") from None
    except OSError as exc:
        raise BadTable(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise BadTable(f"{path}: {exc}") from None


def _parse_rows(path: Path, raw: bytes) -> tuple[list[str], list[dict[str, Any]]]:
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            table = pq.read_table(pa.BufferReader(raw))
            return list(table.column_names), table.to_pylist()
        except (pa.ArrowException, OSError, ValueError, TypeError, IndexError) as exc:
            why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise BadTable(f"{path}: not a readable parquet table ({why[:200]})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadTable(f"{path}: not UTF-8 text (byte {exc.start})") from None
    if "\x00" in text:
        raise BadTable(f"{path}: holds a NUL byte: not a csv table")
    try:
        reader = csv.reader(text.splitlines())
        header = next(reader, None)
        if not header:
            raise BadTable(f"{path}: empty (no header line)")
        if len(set(header)) != len(header):
            twice = next(n for n in header if header.count(n) > 1)
            raise BadTable(f"{path}: the column {twice!r} is given twice")
        rows = []
        for line, cells in enumerate(reader, start=2):
            if len(cells) != len(header):
                raise BadTable(
                    f"{path}: line {line} has {len(cells)} cells; the header has {len(header)}"
                )
            rows.append({k: (v if v != "" else None) for k, v in zip(header, cells, strict=True)})
    except csv.Error as exc:
        raise BadTable(f"{path}: not a csv table ({exc})") from None
    return header, rows


def _check_rows(path: Path, names: list[str], rows: list[dict[str, Any]]) -> None:
    """Every REQUIRED_COLUMNS present; integer and number cells parse as such (finite)."""
    missing = [c for c in REQUIRED_COLUMNS if c not in names]
    if missing:
        raise BadTable(f"{path}: not a sweep table: no column {', '.join(missing)}")
    for i, row in enumerate(rows, start=1):
        for column in INTEGER_COLUMNS + NUMBER_COLUMNS:
            value = row.get(column)
            if value is None:
                continue
            ok = True
            if column in INTEGER_COLUMNS:
                if isinstance(value, str):
                    ok = value.strip().lstrip("-").isdigit() and len(value) < 20
                else:
                    ok = isinstance(value, int) and not isinstance(value, bool)
            else:
                try:
                    number = float(value) if isinstance(value, str | int | float) else None
                except ValueError:
                    number = None
                ok = number is not None and not isinstance(value, bool) and math.isfinite(number)
            if not ok:
                shown = repr(value) if len(repr(value)) <= 40 else repr(value)[:40] + "..."
                raise BadTable(
                    f"{path}: row {i}, column {column}: {shown} is not "
                    f"{'an integer' if column in INTEGER_COLUMNS else 'a finite number'}"
                )
        if not isinstance(row.get("status"), str):
            raise BadTable(f"{path}: row {i}: no status")


def read_table(path: Path) -> list[dict[str, Any]]:
    """The rows of a sweep table: ``sweep.parquet`` (or ``sweep.csv``, its cells as
    text), or the one inside a sweep folder. BadTable (one line naming the file) for a
    file that is not a sweep's table: too large, not a regular file, not parquet or
    UTF-8 csv, a column :data:`REQUIRED_COLUMNS` missing, a cell that is not a number
    where a sweep writes one."""
    path = Path(path)
    if path.is_dir():
        parquet = path / "sweep.parquet"
        path = parquet if parquet.exists() else path / "sweep.csv"
    names, rows = _parse_rows(path, _table_bytes(path))
    _check_rows(path, names, rows)
    return rows


def axis_labels(path: str | Path) -> dict[str, str]:
    """Table column -> ``label:`` of the axes of the sweep a table belongs to, read from
    the sweep folder's ``sweep.yaml`` (beside the table); {} when there is none or it
    cannot be read (the table's rows stand without labels)."""
    from ilctrack.config.load import parse_yaml
    from ilctrack.sweeps.spec import axis_column, axis_label

    path = Path(path)
    sweep_file = (path if path.is_dir() else path.parent) / "sweep.yaml"
    try:
        axes = parse_yaml(sweep_file.read_text(encoding="utf-8-sig")).get("axes") or {}
        labels = {axis_column(key): axis_label(key, spec) for key, spec in axes.items()}
    except Exception:  # noqa: BLE001 - no sweep file, or not one this version can read
        return {}
    return {column: text for column, text in labels.items() if text is not None}


def is_sweep_table(path: str | Path) -> bool:
    path = Path(path)
    if path.is_dir():
        return (path / "sweep.parquet").exists() or (path / "sweep.csv").exists()
    # any file by that name, a FIFO too: read_table refuses what is not a regular file
    return path.name in ("sweep.parquet", "sweep.csv") and path.exists() and not path.is_dir()


def _number(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def criterion_of(row: dict[str, Any]) -> tuple[float | None, float | None, str]:
    """``(2-norm, spectral radius, which)`` of the operator e_{k+1} = M e_k of the row's
    law: the law's own ``I - G_actual L`` when it has a linear update (ILC-LQR, ILC-PD),
    eq. 47's ``I - G_actual G_nominal^-1`` for a law whose L is G_nominal^-1 (ILC-QP: its
    spec says so), none for the others (MPC does not learn; ILC-MF's step is not a fixed
    L)."""
    from ilctrack.controllers import REGISTRY

    if _number(row.get("law_norm_2")) is not None:
        return _number(row["law_norm_2"]), _number(row.get("law_spectral_radius")), "law"
    spec = REGISTRY.get(str(row.get("controller")))
    if spec is not None and spec.operator.inverts_nominal:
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
    from ilctrack.sweeps.spec import numeric_axes, versions, versions_text

    mismatch = numeric_axes(sweep)
    mixed = versions_text(rows)
    labels = sweep.column_labels()

    def named(column: str) -> str:  # an axis by its label:, with its key
        return f"{labels[column]} (`{column}`)" if column in labels else f"`{column}`"

    over = [f"{sweep.labels[a]} (`{a}`)" if a in sweep.labels else f"`{a}`" for a in sweep.axes]
    lines = [
        f"# Sweep {sweep.name}",
        "",
        f"Base config: `{sweep.base_path}`; {len(rows)} points over {', '.join(over)}; "
        f"computed by ilctrack {', '.join(sorted(versions(rows)))}.",
        "",
        *([f"**Note:** {mixed}.", ""] if mixed else []),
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
                lines.append(f"- {law}: {named(key)} {_axis_range(ok, key)}")
            guaranteed = [r for r in law_rows if _below_one(criterion_of(r)[0])]
            if any(criterion_of(r)[2] for r in law_rows):
                for key in mismatch:
                    lines.append(
                        f"- {law}: criterion 2-norm < 1 for {named(key)} "
                        f"{_axis_range(guaranteed, key)}"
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
                [str(row.get("controller"))]
                + [f"{labels.get(k, k)}={row.get(k)}" for k in mismatch]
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
