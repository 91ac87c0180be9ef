"""The files a learning session exchanges with a machine: issued inputs and measured answers.

An issued file (an input, or a request: an extra experiment) is a CSV table
(:func:`ilctrack.core.csvio.format_table`) whose first line is
``# ilctrack issued: <file> sha256=<12 hex>``, the hash of the rest of the file
(:func:`ilctrack.core.csvio.digest`). Inputs: ``t`` then one column per input, ``t = k dt``
for ``k = 0 ... N-1`` (``u[k]`` is held over ``[t, t + dt)``).

A measured file answers it when one of its comment lines before the first row is
``# ilctrack answers: <file> sha256=<the same>``, or, for software that cannot write such a
line, when its own file name holds ``<file stem>-<hash>`` (``input-003-1f2e3d4c5b6a.csv``);
any other file is refused, so an answer to an older input cannot be taken for the current
one. Measured outputs: ``t`` then one column per output, ``t = (k+1) dt`` (see
:mod:`ilctrack.core.signals`), picked by name from the logger's columns (the others are
ignored, and listed in a warning) or through a column map ``{output: column}``; the
dialects of :mod:`ilctrack.core.csvio` (``,`` ``;`` tab, ``#`` comments, a marked units row).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ilctrack.core import csvio

ISSUED = "# ilctrack issued: {name} sha256={digest}"
_ISSUED = re.compile(r"#\s*ilctrack issued:\s*(\S+)\s+sha256=([0-9a-f]{12})\s*")
_ANSWERS = re.compile(r"#\s*ilctrack answers:\s*(\S+)\s+sha256=([0-9a-f]+)\s*")


class SessionError(ValueError):
    """A session or a measured file that cannot be used; ``str()`` is one line."""


class AnswersAnother(SessionError):
    """A measured file that answers another issued file (``answers``, ``digest``) than the
    one the session waits for."""

    def __init__(self, message: str, answers: str, digest: str) -> None:
        super().__init__(message)
        self.answers, self.digest = answers, digest


def issued_text(name: str, t: np.ndarray, u: np.ndarray, names: list[str]) -> tuple[str, str]:
    """The text of the issued file ``name`` holding ``u`` ``(N, ninputs)`` at times ``t``,
    and its hash."""
    body = csvio.format_table(["t", *names], np.column_stack([t, u]))
    digest = csvio.digest(body)
    return ISSUED.format(name=name, digest=digest) + "\n" + body, digest


def read_issued(path: Path, *, digest: str, names: list[str], N: int) -> np.ndarray:
    """The input ``(N, ninputs)`` of the issued file ``path``, refused unless its first line
    names it with ``digest`` and the rest of the file still has that hash (an issued file
    edited, or saved again by a spreadsheet, is not what the machine was told to run)."""
    try:
        text = csvio.read_text(path)
    except csvio.CsvError as exc:
        raise SessionError(str(exc)) from None
    first, _, body = text.partition("\n")
    match = _ISSUED.fullmatch(first.strip())
    expected = ISSUED.format(name=path.name, digest=digest)
    if match is None:
        raise SessionError(
            f"{path}: line 1: expected '{expected}' (the file was edited or saved again, by a "
            "spreadsheet?): it is not the input the session issued"
        )
    if (match.group(1), match.group(2)) != (path.name, digest) or csvio.digest(body) != digest:
        raise SessionError(
            f"{path}: changed since it was issued (sha256 {csvio.digest(body)}, issued "
            f"{digest}): it is not the input the session issued"
        )
    try:
        table = csvio.parse_table(body, source=str(path))
        values = csvio.select(table, ["t", *names]).values
    except csvio.CsvError as exc:
        raise SessionError(str(exc)) from None
    if values.shape[0] != N:
        raise SessionError(f"{path}: {values.shape[0]} samples, expected N = {N}")
    return values[:, 1:]


@dataclass(frozen=True)
class Measured:
    """A measured file, read: ``y`` ``(N, noutputs)`` and the warnings to show once."""

    y: np.ndarray
    warnings: tuple[str, ...]


def _answer_line(table: csvio.Table, path: Path, answers: str, digest: str) -> None:
    claims = [(n, text) for n, text in table.comments if "ilctrack answers" in text]
    if len(claims) > 1:
        raise SessionError(
            f"{path}: lines {claims[0][0]} and {claims[1][0]}: two answer lines; keep one"
        )
    if claims:
        number, text = claims[0]
        match = _ANSWERS.fullmatch(text)
        if match is None:
            raise SessionError(
                f"{path}: line {number}: expected '# ilctrack answers: {answers} sha256={digest}'"
            )
        if (match.group(1), match.group(2)) != (answers, digest):
            raise AnswersAnother(
                f"{path}: answers {match.group(1)} sha256={match.group(2)}, but the session "
                f"waits for {answers} sha256={digest} (an answer to another input?)",
                match.group(1),
                match.group(2),
            )
        return
    if f"{Path(answers).stem}-{digest}" in path.name:
        return
    raise SessionError(
        f"{path}: does not say which input it answers: a comment line before the header "
        f"'# ilctrack answers: {answers} sha256={digest}' (or the file's name holding "
        f"'{Path(answers).stem}-{digest}')"
    )


def read_measured(
    path: Path,
    *,
    names: list[str],
    units: list[str | None] | None,
    dt: float,
    N: int,
    answers: str,
    digest: str,
    resample: bool = False,
    columns: dict[str, str] | None = None,
    units_row: bool = False,
) -> Measured:
    """The measured outputs in ``path``, checked against what the session waits for: the
    answer line (``answers``, ``digest``), the columns ``t, *names`` (by name, or mapped by
    ``columns``), the units (when the file marks a units row and the config gives ``units``),
    N samples at ``t = dt ... N dt`` (``resample``: interpolated onto them), finite values."""
    try:
        table = csvio.read_table(path, units_row=units_row)
    except csvio.CsvError as exc:
        raise SessionError(str(exc)) from None
    _answer_line(table, path, answers, digest)
    if table.header_line is None:
        raise SessionError(f"{path}: no header; expected {','.join(['t', *names])}")
    try:
        picked = csvio.select(table, ["t", *names], columns=columns)
    except csvio.CsvError as exc:
        raise SessionError(str(exc)) from None
    if picked.units is not None:
        _check_units(path, table.units_line, ["t", *names], picked.units, ["s", *(units or [])])
    t, values = picked.values[:, 0], picked.values[:, 1:]
    t_y = dt * np.arange(1, N + 1)
    hint = "--resample interpolates a trial sampled otherwise"
    try:
        if resample:
            y = csvio.resample(table, t, values, t_y)
        else:
            csvio.check_times(table, t, picked.lines, t_y, hint=hint)
            y = values
    except csvio.CsvError as exc:
        raise SessionError(str(exc)) from None
    warnings = []
    if picked.ignored:
        shown = ", ".join(picked.ignored[:12]) + (" ..." if len(picked.ignored) > 12 else "")
        warnings.append(
            f"warning: {path.name}: ignored {len(picked.ignored)} other column"
            f"{'s' if len(picked.ignored) > 1 else ''}: {shown}"
        )
    return Measured(y=y, warnings=tuple(warnings))


def _check_units(
    path: Path, line: int | None, names: list[str], given: tuple[str, ...], wanted: list
) -> None:
    for name, unit, want in zip(names, given, wanted, strict=False):
        if unit and want and unit != want:
            raise SessionError(
                f"{path}: line {line}: {name} is in {unit!r}, the config's signals say {want!r}"
            )


def measured_text(dt: float, y: np.ndarray, names: list[str]) -> str:
    """The session's copy of an accepted measurement ``y`` ``(N, noutputs)``."""
    t = dt * np.arange(1, len(y) + 1)
    return csvio.format_table(["t", *names], np.column_stack([t, y]))


# --------------------------------------------------------------------------- from a config


def signal_names(cfg, which: str) -> list[str]:
    """The column names of ``which`` (``inputs`` or ``outputs``): the config's ``signals``
    names, else ``u0, u1, ...`` / ``y0, y1, ...``."""
    given = getattr(cfg.signals, which)
    if given is not None:
        return [s.name for s in given]
    width = cfg.nominal.ninputs if which == "inputs" else cfg.nominal.noutputs
    return [f"{'u' if which == 'inputs' else 'y'}{i}" for i in range(width)]


def signal_units(cfg, which: str) -> list[str | None] | None:
    given = getattr(cfg.signals, which)
    return None if given is None else [getattr(s, "unit", None) for s in given]


def issue(folder: Path, name: str, cfg, u: np.ndarray) -> str:
    """Write the input ``u`` ``(N, ninputs)`` as ``folder/name`` (atomically); its hash."""
    text, digest = issued_text(
        name, cfg.dt * np.arange(len(u)), np.asarray(u, dtype=float), signal_names(cfg, "inputs")
    )
    csvio.write_atomic(folder / name, text)
    return digest


def issued_input(folder: Path, cfg, name: str, digest: str) -> np.ndarray:
    """The input issued as ``folder/name`` with hash ``digest`` (see :func:`read_issued`)."""
    return read_issued(folder / name, digest=digest, names=signal_names(cfg, "inputs"), N=cfg.steps)


def read_answer(
    path: Path,
    cfg,
    answers: str,
    digest: str,
    *,
    resample: bool = False,
    columns: dict[str, str] | None = None,
    units_row: bool = False,
) -> Measured:
    """:func:`read_measured` with the names, units, dt and N of ``cfg``."""
    return read_measured(
        path,
        names=signal_names(cfg, "outputs"),
        units=signal_units(cfg, "outputs"),
        dt=cfg.dt,
        N=cfg.steps,
        answers=answers,
        digest=digest,
        resample=resample,
        columns=columns,
        units_row=units_row,
    )


def measured_copy(cfg, y: np.ndarray) -> str:
    return measured_text(cfg.dt, y, signal_names(cfg, "outputs"))
