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

from ilctrack.experiment.build import build_experiment
from ilctrack.config.experiment import ExperimentConfig
from ilctrack.controllers import REGISTRY
from ilctrack.core.protocol import Trial, load_state, save_state
from ilctrack.results.metrics import config_dump
from ilctrack.core.signals import error_norm

SESSION_FILE = "session.json"
FORMAT = 1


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


def _law(cfg: ExperimentConfig):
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
            "trials cannot run"
        )
    return experiment, spec.build(cfg.controller, experiment.problem)


def _limited(cfg: ExperimentConfig, u: np.ndarray, action: str) -> tuple[np.ndarray, str | None]:
    """Input limits on an issued input: clipped (with a warning) or refused."""
    limits = cfg.input_limits
    if limits is None:
        return u, None
    low, high = limits
    worst = float(max(low - u.min(), u.max() - high, 0.0))
    if worst == 0:
        return u, None
    if action == "error":
        raise SessionError(
            f"the next input leaves input_limits [{low:g}, {high:g}] by up to {worst:.3g}: "
            "not issued (start the session with --clip to clip such inputs instead)"
        )
    return np.clip(u, low, high), (
        f"warning: the next input left input_limits [{low:g}, {high:g}] by up to "
        f"{worst:.3g}; it was clipped"
    )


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


def init(cfg: ExperimentConfig, folder: Path, *, clip: bool = False) -> tuple[Issued, list[str]]:
    """Start a session in the new (or empty) ``folder``: write the first input to apply."""
    if folder.exists() and any(folder.iterdir()):
        raise SessionError(f"{folder}: exists and is not empty; a session starts in a new folder")
    folder.mkdir(parents=True, exist_ok=True)
    _, law = _law(cfg)
    u, state = law.start()
    u, warning = _limited(cfg, np.asarray(u, dtype=float), "clip" if clip else "error")
    _write_atomic(folder / "config.yaml", yaml.safe_dump(config_dump(cfg), sort_keys=False))
    save_state(folder / "state-000.npz", state)
    name = "input-000.csv"
    digest = _issue(folder, name, cfg, u)
    meta = {
        "format": FORMAT,
        "law": cfg.controller.kind,
        "limit_action": "clip" if clip else "error",
        "trial": 0,
        "state": "state-000.npz",
        "pending": {"file": name, "kind": "trial", "sha256": digest, "request": None},
        "requests": [],
        "errors": [],
    }
    _save_meta(folder, meta)
    return Issued(folder / name, "trial", 0), [warning] if warning else []


def _issued_input(folder: Path, cfg: ExperimentConfig, name: str) -> np.ndarray:
    lines = (folder / name).read_text().splitlines()[2:]
    return np.array([[float(x) for x in line.split(",")[1:]] for line in lines if line])


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array, dtype=float), allow_pickle=False)
    return buffer.getvalue()


def _load_npy(path: Path) -> np.ndarray:
    return np.load(path, allow_pickle=False)


def step(
    folder: Path, measured: Path, *, resample: bool = False
) -> tuple[Issued, float | None, list[str]]:
    """Accept the measured answer to the pending file and issue the next one. Returns what
    to run next, the error norm of the trial just measured (None for a request's answer),
    and warnings. Nothing is written until the answer is accepted and the next file is
    computed; ``session.json``, written last, is the commit point, so a step cut short by a
    kill can be repeated with the same file."""
    cfg, meta = load(folder)
    pending = meta["pending"]
    y = read_measured(measured, cfg, pending["file"], pending["sha256"], resample=resample)
    trial = int(meta["trial"])
    answer = folder / ("measured-" + pending["file"].split("-", 1)[1])
    copy = _table(cfg.dt * np.arange(1, cfg.steps + 1), y, _names(cfg, "outputs"))
    if answer.exists() and answer.read_text() != copy:  # never overwrite a measured trial
        raise SessionError(f"{answer}: already holds another measurement of {pending['file']}")
    experiment, law = _law(cfg)
    problem = experiment.problem
    state = load_state(folder / meta["state"])
    writes: list[tuple[Path, str | bytes]] = []  # done in this order once all is computed
    size = None
    fresh: dict[int, np.ndarray] = {}  # request inputs made in this step, by index
    if pending["kind"] == "trial":
        u = _issued_input(folder, cfg, pending["file"])
        y_trial = y
        size = error_norm(problem.reference - y, cfg.controller.norm)
        requests = law.requests(state, Trial(u=u, y=y, e=problem.reference - y))
        kinds = [r.kind for r in requests]
        fresh = {j: r.u for j, r in enumerate(requests)}
        answered: list[np.ndarray] = []
        writes.append((folder / f"trial-{trial:03d}-u.npy", _npy(u)))
        writes.append((folder / f"trial-{trial:03d}-y.npy", _npy(y)))
        errors = [*meta["errors"], size]
        followed = False
    else:
        u = _load_npy(folder / f"trial-{trial:03d}-u.npy")
        y_trial = _load_npy(folder / f"trial-{trial:03d}-y.npy")
        kinds = list(meta["requests"])
        done_before = int(pending["request"])
        answered = [_load_npy(folder / f".answer-{trial:03d}-{j}.npy") for j in range(done_before)]
        answered.append(y)
        writes.append((folder / f".answer-{trial:03d}-{done_before}.npy", _npy(y)))
        errors = meta["errors"]
        followed = bool(meta.get("followed", False))
    this_trial = Trial(u=u, y=y_trial, e=problem.reference - y_trial)
    follow_up = getattr(law, "follow_up", None)
    if len(answered) == len(kinds) and not followed and follow_up is not None:
        # experiments that depend on what the first ones measured (see controllers.base)
        followed = True
        for request in follow_up(state, this_trial, tuple(answered)):
            fresh[len(kinds)] = request.u
            kinds.append(request.kind)
    for j, request_u in fresh.items():
        writes.append((folder / f".request-{trial:03d}-{j}.npy", _npy(request_u)))
    done = len(answered)
    warnings: list[str] = []
    if done < len(kinds):  # the next extra experiment
        kind = kinds[done]
        name = f"request-{trial:03d}-{done}-{kind}.csv"
        u_next = (
            fresh[done] if done in fresh else _load_npy(folder / f".request-{trial:03d}-{done}.npy")
        )
        pending_next = {"file": name, "kind": kind, "request": done}
        next_trial, new_state = trial, None
    else:  # every experiment is in: the update
        update = law.update(state, this_trial, tuple(answered))
        u_next, warning = _limited(cfg, np.asarray(update.plan, dtype=float), meta["limit_action"])
        if warning:
            warnings.append(warning)
        next_trial, new_state = trial + 1, update.state
        kind, name = "trial", f"input-{trial + 1:03d}.csv"
        pending_next = {"file": name, "kind": "trial", "request": None}
    # the writes: the answer, the experiments' data, the state, the next file, then the meta
    _write_atomic(answer, copy)
    for path, data in writes:
        _write_atomic(path, data)
    if new_state is not None:
        state_name = f"state-{next_trial:03d}.npz"
        save_state(folder / f".{state_name}.tmp.npz", new_state)
        os.replace(folder / f".{state_name}.tmp.npz", folder / state_name)
        meta["state"] = state_name
    pending_next["sha256"] = _issue(folder, name, cfg, u_next)
    meta.update(
        trial=next_trial,
        requests=kinds if new_state is None else [],
        errors=errors,
        followed=followed if new_state is None else False,
    )
    meta["pending"] = pending_next
    _save_meta(folder, meta)
    return Issued(folder / name, kind, next_trial), size, warnings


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
