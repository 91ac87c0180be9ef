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

import io
import json
import os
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
from ilctrack.core.csvio import write_atomic as _write_atomic
from ilctrack.sessions.exchange import SessionError, issue as _issue, issued_input, read_answer
from ilctrack.sessions.exchange import measured_copy
from ilctrack.sessions import guard

SESSION_FILE = "session.json"
FORMAT = 2  # 2: session.json seals the files it relies on (sessions.guard)


@dataclass(frozen=True)
class Issued:
    """What the session wants run next: ``path`` (an input or a request file) and ``kind``
    (``trial`` for the next learning trial, else the request's kind)."""

    path: Path
    kind: str
    trial: int


# --------------------------------------------------------------------------- files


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
    meta = guard.seal(folder, meta)
    _write_atomic(folder / SESSION_FILE, json.dumps(meta, indent=2, allow_nan=False) + "\n")


def load(folder: Path) -> tuple[ExperimentConfig, dict]:
    """The session in ``folder``: its config and its ``session.json``."""
    from ilctrack.config.load import ConfigError, load_config

    meta_path = folder / SESSION_FILE
    if not meta_path.exists():
        raise SessionError(f"{folder}: not a learning session (no {SESSION_FILE})")
    meta = guard.read_meta(meta_path, FORMAT)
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


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array, dtype=float), allow_pickle=False)
    return buffer.getvalue()


def _load_npy(path: Path) -> np.ndarray:
    return np.load(path, allow_pickle=False)


def step(
    folder: Path,
    measured: Path,
    *,
    resample: bool = False,
    columns: dict[str, str] | None = None,
    units_row: bool = False,
) -> tuple[Issued, float | None, list[str]]:
    """Accept the measured answer to the pending file and issue the next one. Returns what
    to run next, the error norm of the trial just measured (None for a request's answer),
    and warnings. Nothing is written until the answer is accepted and the next file is
    computed; ``session.json``, written last, is the commit point, so a step cut short by a
    kill can be repeated with the same file. ``columns`` (``{output: file column}``) is kept
    in the session for the steps after this one; ``units_row``: the row after the header
    holds units."""
    cfg, meta = load(folder)
    pending = meta["pending"]
    if columns is not None:
        meta["columns"] = dict(columns)
    answer_read = read_answer(
        measured,
        cfg,
        pending["file"],
        pending["sha256"],
        resample=resample,
        columns=meta.get("columns"),
        units_row=units_row,
    )
    y = answer_read.y
    trial = int(meta["trial"])
    answer = folder / ("measured-" + pending["file"].split("-", 1)[1])
    copy = measured_copy(cfg, y)
    if answer.exists() and answer.read_text() != copy:  # never overwrite a measured trial
        raise SessionError(f"{answer}: already holds another measurement of {pending['file']}")
    experiment, law = _law(cfg)
    problem = experiment.problem
    state = load_state(folder / meta["state"])
    writes: list[tuple[Path, str | bytes]] = []  # done in this order once all is computed
    size = None
    fresh: dict[int, np.ndarray] = {}  # request inputs made in this step, by index
    if pending["kind"] == "trial":
        u = issued_input(folder, cfg, pending["file"], pending["sha256"])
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
    warnings: list[str] = list(answer_read.warnings)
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

    from ilctrack.plots.runs import NORM_NAMES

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
    ax.set_ylabel(NORM_NAMES[cfg.controller.norm])
    ax.set_title(f"learning session: {cfg.name}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig
