"""Learning sessions on a real machine (``ilctrack learn``): the trial loop of
:mod:`ilctrack.experiment.runner`, cut at every experiment so that a person (or a machine's own
software) runs each one and hands back what was measured.

A session is a folder:

* ``config.yaml``: the resolved config (the NOMINAL model, the reference, the law; no plant
  is needed, and none is simulated);
* ``session.json``: where the session stands: the file issued last, its hash, the error
  norm of every measured trial;
* ``state-NNN.npz``: the law's state before update NNN (plain data,
  :func:`~ilctrack.controllers.base.save_state`; one file per update, never rewritten);
* ``input-NNN.csv``: the input of trial NNN, to apply; ``request-NNN-J-KIND.csv``: an extra
  experiment the law asks for before its next update (model-free ILC's time-reversed trial,
  KIND says which);
* ``measured-NNN.csv`` / ``measured-NNN-J-KIND.csv``: the measured answers, copied in when
  accepted, never overwritten; ``trial-NNN.npz``: the trial an update is waiting on;
* ``progress.png``: the error norm of every measured trial (``learn status``).

An issued file's first line is ``# ilctrack issued: <file> sha256=<12 hex>``. A measured
file answers it when its first line is ``# ilctrack answers: <file> sha256=<the same>``, or
when its own name holds ``<file stem>-<hash>``; any other file is refused, so an answer to an
older input cannot be taken for the current one. Every file is written atomically.

CSV layout: a header line of column names, then one row per sample. Inputs: ``t`` then one
column per input (``signals.inputs`` names, else ``u0, u1, ...``), ``t = k dt`` for
``k = 0 ... N-1`` (``u[k]`` is held over ``[t, t + dt)``). Measured outputs: ``t`` then one
column per output (``signals.outputs`` names, else ``y0, ...``), ``t = (k+1) dt`` (see
:mod:`ilctrack.core.signals`).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from typing import Any

from ilctrack.config.experiment import ExperimentConfig
from ilctrack.controllers import REGISTRY
from ilctrack.experiment.build import build_experiment
from ilctrack.experiment.loop import Ask, LoopError, TrialLoop
from ilctrack.experiment.runner import law_loop, law_of, stop_rules
from ilctrack.results.metrics import config_dump

SESSION_FILE = "session.json"
FORMAT = 2  # 2: the trial loop's snapshot (loop-NNN.npz); 1 kept a law state only


class SessionError(ValueError):
    """A session or a measured file that cannot be used; ``str()`` is one line."""


@dataclass(frozen=True)
class Issued:
    """What the session wants run next: ``path`` (an input or a request file) and ``kind``
    (``trial`` for the next learning trial, else the request's kind)."""

    path: Path
    kind: str
    trial: int


# --------------------------------------------------------------------------- files


def _write_atomic(path: Path, text: str | bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    data = text.encode() if isinstance(text, str) else text
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _names(cfg: ExperimentConfig, which: str) -> list[str]:
    given = getattr(cfg.signals, which)
    if given is not None:
        return [s.name for s in given]
    width = cfg.nominal.ninputs if which == "inputs" else cfg.nominal.noutputs
    return [f"{'u' if which == 'inputs' else 'y'}{i}" for i in range(width)]


def _table(t: np.ndarray, values: np.ndarray, names: list[str]) -> str:
    out = io.StringIO()
    out.write(",".join(["t", *names]) + "\n")
    for time, row in zip(t, values, strict=True):
        out.write(",".join(repr(float(x)) for x in (time, *row)) + "\n")
    return out.getvalue()


def _digest(body: str) -> str:
    return hashlib.sha256(body.encode()).hexdigest()[:12]


def _issue(folder: Path, name: str, cfg: ExperimentConfig, u: np.ndarray) -> str:
    """Write the input ``u`` ``(N, ninputs)`` as ``folder/name``; return its hash."""
    body = _table(cfg.dt * np.arange(len(u)), u, _names(cfg, "inputs"))
    digest = _digest(body)
    _write_atomic(folder / name, f"# ilctrack issued: {name} sha256={digest}\n{body}")
    return digest


def read_measured(
    path: Path, cfg: ExperimentConfig, answers: str, digest: str, *, resample: bool = False
) -> np.ndarray:
    """The measured outputs ``(N, noutputs)`` in ``path``, checked against the config (its
    columns, length, sample times, finite values) and against the file it must answer."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise SessionError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SessionError(f"{path}: cannot read: {exc}") from None
    lines = text.splitlines()
    stem = Path(answers).stem
    if lines and lines[0].startswith("#"):
        match = re.fullmatch(r"#\s*ilctrack answers:\s*(\S+)\s+sha256=([0-9a-f]+)\s*", lines[0])
        if match is None:
            raise SessionError(
                f"{path}: line 1: expected '# ilctrack answers: {answers} sha256={digest}'"
            )
        if (match.group(1), match.group(2)) != (answers, digest):
            raise SessionError(
                f"{path}: answers {match.group(1)} sha256={match.group(2)}, but the session "
                f"waits for {answers} sha256={digest} (an answer to another input?)"
            )
        lines = lines[1:]
        first = 2
    elif f"{stem}-{digest}" in path.name:
        first = 1
    else:
        raise SessionError(
            f"{path}: does not say which input it answers: its first line must be "
            f"'# ilctrack answers: {answers} sha256={digest}' (or its name hold "
            f"'{stem}-{digest}')"
        )
    want = ["t", *_names(cfg, "outputs")]
    if not lines:
        raise SessionError(f"{path}: line {first}: no header; expected {','.join(want)}")
    header = [h.strip() for h in lines[0].split(",")]
    if header != want:
        missing = [h for h in want if h not in header]
        extra = [h for h in header if h not in want]
        why = (
            (f"missing {', '.join(missing)}" if missing else f"unknown {', '.join(extra)}")
            if (missing or extra)
            else "columns in another order"
        )
        raise SessionError(
            f"{path}: line {first}: columns {','.join(header)}; expected {','.join(want)} ({why})"
        )
    rows = []
    for number, line in enumerate(lines[1:], start=first + 1):
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != len(want):
            raise SessionError(
                f"{path}: line {number}: {len(cells)} values, expected {len(want)} (truncated?)"
            )
        try:
            values = [float(c) for c in cells]
        except ValueError:
            raise SessionError(
                f"{path}: line {number}: not a number: {line.strip()[:60]}"
            ) from None
        if not all(math.isfinite(v) for v in values):
            raise SessionError(f"{path}: line {number}: a value is not finite (NaN or inf)")
        rows.append((number, values))
    N, dt = cfg.steps, cfg.dt
    t_y = dt * np.arange(1, N + 1)
    data = np.array([v for _, v in rows]) if rows else np.zeros((0, len(want)))
    if resample:
        return _resampled(path, data, t_y)
    if len(rows) != N:
        raise SessionError(
            f"{path}: {len(rows)} samples, expected N = {N} (t = {dt:g} ... {N * dt:g} s); "
            "--resample interpolates a trial sampled otherwise"
        )
    for (number, values), expected in zip(rows, t_y, strict=True):
        if abs(values[0] - expected) > 1e-6 * dt:
            raise SessionError(
                f"{path}: line {number}: t = {values[0]:g}, expected {expected:g} (sample time "
                f"dt = {dt:g}; --resample interpolates a trial sampled otherwise)"
            )
    return data[:, 1:]


def _resampled(path: Path, data: np.ndarray, t_y: np.ndarray) -> np.ndarray:
    """Linear interpolation of the measured columns onto the config's output times."""
    if len(data) < 2:
        raise SessionError(f"{path}: {len(data)} samples: too few to resample")
    t = data[:, 0]
    if np.any(np.diff(t) <= 0):
        raise SessionError(f"{path}: the time column must increase to be resampled")
    tolerance = 1e-9 * max(1.0, abs(t_y[-1]))
    if t[0] > t_y[0] + tolerance or t[-1] < t_y[-1] - tolerance:
        raise SessionError(
            f"{path}: covers t = {t[0]:g} ... {t[-1]:g} s; resampling needs "
            f"{t_y[0]:g} ... {t_y[-1]:g} s"
        )
    return np.column_stack([np.interp(t_y, t, data[:, j]) for j in range(1, data.shape[1])])


# --------------------------------------------------------------------------- the session


def _experiment(cfg: ExperimentConfig):
    """The built experiment of a session's config, refused when its law cannot learn from
    measured open-loop trials."""
    experiment = build_experiment(cfg)
    spec = experiment.spec
    if not spec.learning:
        raise SessionError(
            f"controller.kind: {spec.kind} does not learn from trial to trial; a learning "
            f"session needs one of {', '.join(k for k, s in REGISTRY.items() if s.learning)}"
        )
    if spec.closed_loop:
        raise SessionError(
            f"controller.kind: {spec.kind} learns around a feedback loop (its trials are "
            "closed loop, with the MPC in the loop), which a session of measured open-loop "
            "trials cannot run (ilctrack.Session can, in process)"
        )
    return experiment


def _save_meta(folder: Path, meta: dict) -> None:
    _write_atomic(folder / SESSION_FILE, json.dumps(meta, indent=2, allow_nan=False) + "\n")


def load(folder: Path) -> tuple[ExperimentConfig, dict]:
    """The session in ``folder``: its config and its ``session.json``."""
    from ilctrack.config.load import ConfigError, load_config

    meta_path = folder / SESSION_FILE
    if not meta_path.is_file():
        raise SessionError(f"{folder}: not a learning session (no {SESSION_FILE})")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise SessionError(f"{meta_path}: cannot read: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SessionError(f"{meta_path}: not a session file of format {FORMAT}")
    try:
        cfg = load_config(folder / "config.yaml")
    except ConfigError as exc:
        raise SessionError(str(exc)) from None
    return cfg, meta


def _save_loop(folder: Path, step: int, loop: TrialLoop) -> tuple[str, dict, bytes]:
    """The loop where it stands: the name of its arrays file ``loop-<step>.npz`` (one per
    step, never rewritten), its JSON part (for session.json) and the file's bytes."""
    loop_meta, arrays = loop.snapshot()
    name = f"loop-{step:03d}.npz"
    buffer = io.BytesIO()
    np.savez(buffer, **{k: np.asarray(v, dtype=float) for k, v in arrays.items()})
    return name, loop_meta, buffer.getvalue()


def _restore_loop(folder: Path, cfg: ExperimentConfig, meta: dict) -> tuple[Any, TrialLoop]:
    experiment = _experiment(cfg)
    law = law_of(experiment, cfg.controller)
    try:
        with np.load(folder / meta["loop"], allow_pickle=False) as data:
            arrays = {name: np.array(data[name]) for name in data.files}
    except (OSError, ValueError, KeyError) as exc:
        raise SessionError(f"{folder / str(meta.get('loop'))}: cannot read: {exc}") from None
    rules = stop_rules(experiment, cfg.controller)
    loop = TrialLoop.restore(law, experiment.problem.reference, rules, meta["loop_state"], arrays)
    return experiment, loop


def _file_for(ask: Ask, meta: dict) -> str:
    if ask.is_trial:
        return f"input-{ask.trial:03d}.csv"
    index = meta.setdefault("request_files", {}).setdefault(str(ask.trial), {})
    if ask.key not in index:
        index[ask.key] = len(index)
    return f"request-{ask.trial:03d}-{index[ask.key]}-{ask.kind}.csv"


def _outcome(loop: TrialLoop) -> dict:
    return {
        "status": None if loop.status is None else loop.status.value,
        "message": loop.message,
        "held": loop.held,
    }


def _issue_next(
    folder: Path, cfg: ExperimentConfig, loop: TrialLoop, meta: dict, writes: list
) -> Issued | None:
    """The next file to apply (added to ``writes``), or None when the loop asks nothing:
    it stopped (``meta["status"]``) or holds its next input back (``meta["held"]``)."""
    meta.update(_outcome(loop))
    asks = loop.ask()
    if not asks:
        meta["pending"] = None
        return None
    ask = asks[0]
    name = _file_for(ask, meta)
    body = _table(cfg.dt * np.arange(cfg.steps), np.asarray(ask.plan), _names(cfg, "inputs"))
    digest = _digest(body)
    writes.append((folder / name, f"# ilctrack issued: {name} sha256={digest}\n{body}"))
    meta["pending"] = {"file": name, "kind": ask.kind, "key": ask.key, "sha256": digest}
    return Issued(folder / name, ask.kind, ask.trial)


def _commit(folder: Path, writes: list, meta: dict) -> None:
    """Every file of a step, then session.json last: the commit point. A step cut short
    before it leaves the session where it was, and can be repeated with the same file."""
    for path, data in writes:
        _write_atomic(path, data)
    _save_meta(folder, meta)


def init(
    cfg: ExperimentConfig, folder: Path, *, clip: bool = False
) -> tuple[Issued, list[str]]:
    """Start a session in the new (or empty) ``folder``: write the first input to apply."""
    if folder.exists() and any(folder.iterdir()):
        raise SessionError(f"{folder}: exists and is not empty; a session starts in a new folder")
    experiment = _experiment(cfg)
    loop = law_loop(experiment, cfg.controller, limit_action="clip" if clip else "hold")
    if loop.held is not None:
        raise SessionError(
            f"{loop.held}: not issued (start the session with --clip to clip such inputs "
            "instead)"
        )
    if loop.done:  # the initial input is not finite
        raise SessionError(f"the first input: {loop.message}")
    folder.mkdir(parents=True, exist_ok=True)
    meta: dict = {"format": FORMAT, "law": cfg.controller.kind, "step": 0, "notes": []}
    writes: list = [
        (folder / "config.yaml", yaml.safe_dump(config_dump(cfg), sort_keys=False)),
    ]
    issued = _issue_next(folder, cfg, loop, meta, writes)
    assert issued is not None
    name, meta["loop_state"], data = _save_loop(folder, 0, loop)
    writes.append((folder / name, data))
    meta["loop"] = name
    meta["errors"] = meta["loop_state"]["errors"]
    _commit(folder, writes, meta)
    return issued, list(loop.warnings)


def step(
    folder: Path, measured: Path, *, resample: bool = False
) -> tuple[Issued | None, float | None, list[str]]:
    """Accept the measured answer to the pending file and issue the next one. Returns what
    to run next (None when the session stopped or holds its next input back: see
    ``load(folder)[1]["status"]`` and ``["held"]``), the error norm of the trial just
    measured (None for a request's answer), and the warnings of this step. The answer
    goes to the one trial loop (:class:`~ilctrack.experiment.loop.TrialLoop`), whose
    stopping rules, filters and limits are those of ``ilctrack run``."""
    cfg, meta = load(folder)
    pending = meta.get("pending")
    if pending is None:
        why = meta.get("held") or (
            f"the session has ended: {meta.get('status')}"
            + (f" ({meta['message']})" if meta.get("message") else "")
        )
        raise SessionError(f"{folder}: nothing is waiting for a measurement: {why}")
    y = read_measured(measured, cfg, pending["file"], pending["sha256"], resample=resample)
    answer = folder / ("measured-" + pending["file"].split("-", 1)[1])
    copy = _table(cfg.dt * np.arange(1, cfg.steps + 1), y, _names(cfg, "outputs"))
    if answer.exists() and answer.read_text() != copy:  # never overwrite a measured trial
        raise SessionError(f"{answer}: already holds another measurement of {pending['file']}")
    _, loop = _restore_loop(folder, cfg, meta)
    before = len(loop.warnings)
    try:
        loop.tell({pending["key"]: y})
    except LoopError as exc:
        raise SessionError(f"{measured}: {exc}") from None
    size = loop.history.errors[-1] if pending["kind"] == "trial" else None
    writes: list = [(answer, copy)]
    issued = _issue_next(folder, cfg, loop, meta, writes)
    meta["step"] = int(meta["step"]) + 1
    name, meta["loop_state"], data = _save_loop(folder, meta["step"], loop)
    writes.append((folder / name, data))
    meta["loop"] = name
    meta["errors"] = meta["loop_state"]["errors"]  # strict JSON: a non-finite one by name
    _commit(folder, writes, meta)
    return issued, size, loop.warnings[before:]


def progress_figure(cfg: ExperimentConfig, errors: list[float]):
    """The error norm of every measured trial (a matplotlib Figure)."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    from ilctrack.plots.runs import NORM_NAMES, signal_unit

    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot()
    if errors:
        ax.semilogy(range(len(errors)), errors, "o-", ms=3, label=cfg.controller.kind)
    ax.axhline(
        cfg.controller.tolerance,
        color="k",
        ls=":",
        lw=1,
        label=f"tolerance {cfg.controller.tolerance:g}",
    )
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlim(left=-0.5)
    ax.set_xlabel("measured trial")
    ax.set_ylabel(NORM_NAMES[cfg.controller.norm] + signal_unit(cfg.signals))
    ax.set_title(f"learning session: {cfg.name}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig
