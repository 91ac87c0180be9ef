"""CSV files of signals: the one reader, writer and hash of the package.

Every CSV that ilctrack reads (a session's measured trials and issued inputs, a ``csv``
reference, disturbance samples) goes through :func:`read_table`, and every CSV it writes (a
session's issued inputs and measured copies, ``export``) through :func:`format_table`.

The dialect read, as data loggers write it:

* the separator is ``,``, ``;`` or a tab, sniffed from the header line (the first line that
  is neither blank nor a comment): the one of the three it holds; a header holding two of
  them is refused, since which one separates the columns cannot be told;
* lines starting with ``#`` are comments, wherever they are; blank lines are skipped;
* a header line of column names (cells may be quoted, ``"t";"x"``); a trailing separator
  (``t;x;y;``) is allowed if every row has one too;
* a units row, if marked: either a comment line ``# units: s,m,m`` (one cell per column, in
  the file's separator) before the first row, or, when the reader is told so
  (``units_row=True``, ``--units-row``), the first row after the header;
* one row per sample, every row as many cells as the header. Only the columns asked for are
  read as numbers; the others may hold anything and are returned as ``ignored``.

Anything else is refused with the file and the line: :class:`CsvError`, one line.

Written: a header, then one row per sample with every float as ``repr`` (the shortest text
that reads back to the same double), comma separated; :func:`digest` is the hash a session
puts on its first line. Files are read through :func:`read_bytes`: a regular file only, at most
``MAX_CSV_BYTES``, within ``READ_DEADLINE_S`` overall, so ``/dev/zero``, a FIFO or a 2 GB file
is a one-line refusal, never a hang or a MemoryError.

numpy only.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ilctrack.core.files import write_atomic  # noqa: F401 - the one atomic write, used with the CSVs

# A logger with 100 channels at N = 100,000 writes some 200 MB; more is not a trial.
MAX_CSV_BYTES = 256 * 2**20
# Lines of one file: counted before the text is split (256 MB of line breaks would be a
# list of 2 GB); 100,000-sample trials and their comments fit many times over.
MAX_CSV_LINES = 2_000_000
# Overall, for one file (a slow network file system; a regular file on a local disk takes ms).
READ_DEADLINE_S = 60.0
SEPARATORS = (",", ";", "\t")
_SEPARATOR_NAMES = {",": "','", ";": "';'", "\t": "tab"}
_UNITS = re.compile(r"#\s*units\s*:(.*)", re.IGNORECASE)
_DECIMAL_COMMA = re.compile(r"\s*[-+]?\d+,\d+\s*")


class CsvError(ValueError):
    """A CSV file that cannot be used; ``str()`` is one line naming the file (and the line)."""


# --------------------------------------------------------------------------- bounded reading


def read_bytes(
    path: str | Path, *, max_bytes: int = MAX_CSV_BYTES, deadline_s: float = READ_DEADLINE_S
) -> bytes:
    """The bytes of the regular file ``path``, read by the package's one bounded reader
    (:func:`ilctrack.core.files.read_bytes`): refused (CsvError, one line) when it is not a
    regular file (a FIFO would wait for a writer for ever, ``/dev/zero`` never ends), larger
    than ``max_bytes`` (by its size, before reading), or not read within ``deadline_s``."""
    from ilctrack.core.files import UnreadableFile
    from ilctrack.core.files import read_bytes as bounded

    try:
        return bounded(
            path, limit=max_bytes, what="CSV file", deadline_s=deadline_s, regular_only=True
        )
    except UnreadableFile as exc:
        raise CsvError(str(exc)) from None


def read_text(path: str | Path, **bounds) -> str:
    """:func:`read_bytes` decoded as UTF-8 (a byte-order mark is dropped); a byte that is not
    UTF-8 is refused with its line and column."""
    raw = read_bytes(path, **bounds)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        column = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise CsvError(
            f"{path}: not UTF-8 text: line {line}, column {column} (a binary file?)"
        ) from None


def _mb(size: int) -> str:
    return f"{size / 2**20:.1f} MB"


# --------------------------------------------------------------------------- parsing


@dataclass(frozen=True)
class Table:
    """A parsed CSV file. ``columns``: the header's names (empty without a header);
    ``rows``: ``(line number, cells)`` of every data row, cells as text; ``comments``:
    ``(line number, text)`` of every comment line before the first row; ``units``: one per
    column when the file marks a units row, else None."""

    source: str
    separator: str
    header_line: int | None
    columns: tuple[str, ...]
    rows: list[tuple[int, list[str]]]
    comments: tuple[tuple[int, str], ...] = ()
    units: tuple[str, ...] | None = None
    units_line: int | None = None
    width: int = field(default=0)

    def fail(self, line: int | None, why: str) -> CsvError:
        where = f"line {line}: " if line is not None else ""
        return CsvError(f"{self.source}: {where}{why}")

    def numbers(self, indices: list[int], names: list[str] | None = None) -> np.ndarray:
        """The cells of columns ``indices`` of every row as floats ``(rows, len(indices))``,
        each finite; the first cell that is not is refused with its line."""
        names = names or [f"{i + 1}" for i in indices]
        try:  # all at once; a failure is looked for cell by cell, for its line
            out = np.array([[cells[i] for i in indices] for _, cells in self.rows], dtype=float)
            out = out.reshape(len(self.rows), len(indices))
        except ValueError:
            out = None
        if out is not None and np.all(np.isfinite(out)):
            return out
        slow = np.empty((len(self.rows), len(indices)))
        for r, (number, cells) in enumerate(self.rows):
            for c, index in enumerate(indices):
                text = cells[index]
                try:
                    value = float(text)
                except ValueError:
                    hint = (
                        " (a decimal comma? write decimal points)"
                        if _DECIMAL_COMMA.fullmatch(text)
                        else " (a units row? mark it '# units: ...' or pass --units-row)"
                        if r == 0 and self.header_line is not None and self.units is None
                        else ""
                    )
                    shown = text.strip()[:40] or "an empty cell"
                    raise self.fail(
                        number, f"not a number in column {names[c]}: {shown!r}{hint}"
                    ) from None
                if not math.isfinite(value):
                    raise self.fail(
                        number, f"a value is not finite (NaN or inf) in column {names[c]}"
                    )
                slow[r, c] = value
        return slow


def _unquote(cell: str) -> str:
    cell = cell.strip()
    if len(cell) >= 2 and cell[0] == cell[-1] == '"':
        return cell[1:-1].strip()
    return cell


def _split(line: str, separator: str, trailing: bool) -> list[str]:
    cells = line.split(separator)
    if trailing and len(cells) > 1 and not cells[-1].strip():
        cells.pop()
    if '"' in line:
        cells = [_unquote(c) for c in cells]
    return cells


def sniff_separator(line: str, *, source: str, number: int) -> str:
    """The separator of ``line``: the one of ``,`` ``;`` tab it holds (``,`` when none: one
    column); refused when it holds more than one."""
    present = [s for s in SEPARATORS if s in line]
    if len(present) > 1:
        names = " and ".join(_SEPARATOR_NAMES[s] for s in present)
        raise CsvError(
            f"{source}: line {number}: holds both {names}: which one separates the columns? "
            "(use one of ',' ';' tab)"
        )
    return present[0] if present else ","


def parse_table(
    text: str, *, source: str, header: bool | None = True, units_row: bool = False
) -> Table:
    """Parse ``text`` (see the module docstring). ``header``: True, a header line is required;
    False, none (every line is data); None, a header if the first line's first cell is not a
    number. ``units_row``: the first line after the header holds the units."""
    count = text.count("\n") + 1  # count first, split after
    if count > MAX_CSV_LINES:
        raise CsvError(
            f"{source}: {count} lines; a CSV file of ilctrack has at most {MAX_CSV_LINES}"
        )
    lines = text.splitlines()
    comments: list[tuple[int, str]] = []
    separator = None
    trailing = False
    header_line = None
    columns: tuple[str, ...] = ()
    units: tuple[str, ...] | None = None
    units_line = None
    rows: list[tuple[int, list[str]]] = []
    width = 0
    units_text: tuple[int, str] | None = None
    for number, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            if not rows:
                comments.append((number, stripped))
                if _UNITS.fullmatch(stripped):
                    if units_text is not None:
                        raise CsvError(f"{source}: line {number}: a second units line")
                    units_text = (number, _UNITS.fullmatch(stripped).group(1))
            continue
        if separator is None:  # the first line that holds cells: the header, or a row
            separator = sniff_separator(line, source=source, number=number)
            trailing = line.rstrip(" \r").endswith(separator) and line.count(separator) > 0
            cells = _split(line, separator, trailing)
            is_header = header if header is not None else not _is_number(cells[0])
            width = len(cells)
            if is_header:
                header_line, columns = number, tuple(cells)
                for i, name in enumerate(columns):
                    if not name:
                        raise CsvError(f"{source}: line {number}: column {i + 1} has no name")
                seen = set()
                for name in columns:
                    if name in seen:
                        raise CsvError(f"{source}: line {number}: column {name} appears twice")
                    seen.add(name)
                continue
        cells = _split(line, separator, trailing)
        if len(cells) != width:
            raise CsvError(
                f"{source}: line {number}: {len(cells)} values, expected {width} (truncated?)"
            )
        if units_row and header_line is not None and units is None and not rows:
            units, units_line = tuple(cells), number
            continue
        rows.append((number, cells))
    if units_text is not None:
        if units is not None:
            raise CsvError(
                f"{source}: line {units_text[0]}: a '# units:' line and a units row "
                f"(line {units_line}): keep one"
            )
        number, cells_text = units_text
        if header_line is None:
            raise CsvError(f"{source}: line {number}: a units line but no header")
        cells = [c.strip() for c in _split(cells_text, separator, trailing)]
        if len(cells) != width:
            raise CsvError(f"{source}: line {number}: {len(cells)} units for {width} columns")
        units, units_line = tuple(cells), number
    if units_row and units is None:
        raise CsvError(f"{source}: a units row was announced (--units-row) but there is none")
    return Table(
        source=source,
        separator=separator or ",",
        header_line=header_line,
        columns=columns,
        rows=rows,
        comments=tuple(comments),
        units=units,
        units_line=units_line,
        width=width,
    )


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_table(
    path: str | Path,
    *,
    header: bool | None = True,
    units_row: bool = False,
    source: str | None = None,
    **bounds,
) -> Table:
    """:func:`parse_table` of the file ``path``, read through :func:`read_text`."""
    return parse_table(
        read_text(path, **bounds),
        source=str(path) if source is None else source,
        header=header,
        units_row=units_row,
    )


@dataclass(frozen=True)
class Selected:
    """Columns picked out of a table by name: ``values`` ``(rows, len(names))`` in the order
    asked; ``lines`` the line number of every row; ``ignored`` the header's other columns;
    ``units`` the file's unit of each picked column (None without a units row)."""

    values: np.ndarray
    lines: np.ndarray
    ignored: tuple[str, ...]
    units: tuple[str, ...] | None


def select(table: Table, names: list[str], *, columns: dict[str, str] | None = None) -> Selected:
    """The columns ``names`` of ``table``, each read from the header's column of that name,
    or of the name ``columns`` maps it to (``{"x": "pos_x"}``). A missing column is refused
    with the header's line, naming every missing one."""
    columns = columns or {}
    unknown = [k for k in columns if k not in names]
    if unknown:
        raise table.fail(
            None, f"the column map names {', '.join(unknown)}, not one of {', '.join(names)}"
        )
    wanted = [columns.get(n, n) for n in names]
    header = list(table.columns)
    missing = [
        f"{n}" if columns.get(n) is None else f"{n} (mapped to {columns[n]})"
        for n, w in zip(names, wanted, strict=True)
        if w not in header
    ]
    if missing:
        raise table.fail(
            table.header_line,
            f"columns {','.join(header)}; expected {','.join(names)} (missing "
            f"{', '.join(missing)}); --columns NAME=COLUMN reads a column named otherwise",
        )
    indices = [header.index(w) for w in wanted]
    labels = [n if n == w else f"{n} ({w})" for n, w in zip(names, wanted, strict=True)]
    values = table.numbers(indices, labels)
    ignored = tuple(c for i, c in enumerate(header) if i not in indices)
    units = None if table.units is None else tuple(table.units[i] for i in indices)
    return Selected(
        values=values,
        lines=np.array([n for n, _ in table.rows], dtype=int),
        ignored=ignored,
        units=units,
    )


def parse_column_map(text: str) -> dict[str, str]:
    """``"x=pos_x,y=pos_y"`` as ``{"x": "pos_x", "y": "pos_y"}``; ValueError (one line) on
    anything else."""
    mapping: dict[str, str] = {}
    for item in text.split(","):
        name, sep, column = item.partition("=")
        name, column = name.strip(), column.strip()
        if not sep or not name or not column:
            raise ValueError(f"--columns: {item.strip()!r} is not NAME=COLUMN")
        if name in mapping:
            raise ValueError(f"--columns: {name} is mapped twice")
        mapping[name] = column
    if len(set(mapping.values())) != len(mapping):
        raise ValueError("--columns: two names are mapped to one column")
    return mapping


# --------------------------------------------------------------------------- times


def check_times(
    table: Table, t: np.ndarray, lines: np.ndarray, expected: np.ndarray, *, hint: str
) -> None:
    """``t`` (the file's times, one per row at ``lines``) equals ``expected`` to 1e-6 of the
    sample time; refused with the count or the first line that differs."""
    N = len(expected)
    dt = float(expected[1] - expected[0]) if N > 1 else float(expected[0]) or 1.0
    if len(t) != N:
        raise table.fail(
            None,
            f"{len(t)} samples, expected N = {N} (t = {expected[0]:g} ... {expected[-1]:g} s)"
            f"; {hint}",
        )
    bad = np.flatnonzero(np.abs(t - expected) > 1e-6 * abs(dt))
    if bad.size:
        k = int(bad[0])
        raise table.fail(
            int(lines[k]),
            f"t = {t[k]:g}, expected {expected[k]:g} (sample time dt = {dt:g}; {hint})",
        )


def resample(table: Table, t: np.ndarray, values: np.ndarray, onto: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` ``(rows, k)`` at times ``t`` onto the times
    ``onto``; the file's times must increase and cover ``onto``."""
    if len(t) < 2:
        raise table.fail(None, f"{len(t)} samples: too few to resample")
    with np.errstate(over="ignore"):
        step = np.diff(t)
    if np.any(~(step > 0)):
        raise table.fail(None, "the time column must increase to be resampled")
    if not np.all(np.isfinite(step)):
        # np.interp would take the slope over an infinite step as 0: silently wrong values
        raise table.fail(None, f"times {t[0]:g} ... {t[-1]:g} s: too far apart to interpolate")
    span = float(onto[-1] - onto[0]) if len(onto) > 1 else abs(float(onto[0])) or 1.0
    tolerance = 1e-9 * max(1.0, abs(float(onto[-1])), span)
    if t[0] > onto[0] + tolerance or t[-1] < onto[-1] - tolerance:
        raise table.fail(
            None,
            f"covers t = {t[0]:g} ... {t[-1]:g} s; resampling needs {onto[0]:g} ... {onto[-1]:g} s",
        )
    out = np.column_stack([np.interp(onto, t, values[:, j]) for j in range(values.shape[1])])
    if not np.all(np.isfinite(out)):
        raise table.fail(None, "resampling gave non-finite values (times too large?)")
    return out


# --------------------------------------------------------------------------- writing


def format_table(columns: list[str], data: np.ndarray, *, first_line: str | None = None) -> str:
    """``columns`` as a header, then one row per row of ``data`` ``(rows, len(columns))``,
    comma separated, every value as ``repr(float)`` (reads back to the same double);
    ``first_line`` (a ``#`` comment) before the header."""
    data = np.asarray(data, dtype=float)
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise ValueError(f"format_table: {len(columns)} columns but data of shape {data.shape}")
    for name in columns:
        if any(s in name for s in SEPARATORS) or "\n" in name or "\r" in name:
            raise ValueError(f"format_table: column name {name!r} holds a separator")
    lines = [] if first_line is None else [first_line]
    lines.append(",".join(columns))
    lines.extend(",".join(map(repr, row)) for row in data.tolist())
    return "\n".join(lines) + "\n"


def digest(text: str) -> str:
    """The hash a session writes on a file's first line: the first 12 hex digits of the
    SHA-256 of ``text`` (UTF-8)."""
    return hashlib.sha256(text.encode()).hexdigest()[:12]
