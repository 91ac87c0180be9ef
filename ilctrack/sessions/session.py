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

The issued and measured files, their hash lines and the logger dialects read are those of
:mod:`ilctrack.sessions.exchange`; every file is written atomically. ``session.json`` holds
the hash of every file the session relies on and its own (:mod:`ilctrack.sessions.guard`);
``files/`` holds copies of the files the config refers to (:mod:`ilctrack.sessions.portable`).
"""

from __future__ import annotations

import io
import json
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
from ilctrack.core.csvio import read_text, write_atomic as _write_atomic
from ilctrack.sessions import guard
from ilctrack.sessions.exchange import SessionError, issued_text, measured_copy, read_answer
from ilctrack.sessions.exchange import signal_names

SESSION_FILE = "session.json"
FORMAT = 3  # 3: session.json seals its files (sessions.guard); 2: the trial loop's snapshot
# (loop-NNN.npz); 1 kept a law state only


@dataclass(frozen=True)
class Issued:
    """What the session wants run next: ``path`` (an input or a request file) and ``kind``
    (``trial`` for the next learning trial, else the request's kind)."""

    path: Path
    kind: str
    trial: int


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
    meta = guard.seal(folder, meta)  # the hash of every file it relies on, and its own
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
    text, digest = issued_text(
        name, cfg.dt * np.arange(cfg.steps), np.asarray(ask.plan), signal_names(cfg, "inputs")
    )
    writes.append((folder / name, text))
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
    folder: Path,
    measured: Path,
    *,
    resample: bool = False,
    columns: dict[str, str] | None = None,
    units_row: bool = False,
) -> tuple[Issued | None, float | None, list[str]]:
    """Accept the measured answer to the pending file and issue the next one. Returns what
    to run next (None when the session stopped or holds its next input back: see
    ``load(folder)[1]["status"]`` and ``["held"]``), the error norm of the trial just
    measured (None for a request's answer), and the warnings of this step. The answer
    goes to the one trial loop (:class:`~ilctrack.experiment.loop.TrialLoop`), whose
    stopping rules, filters and limits are those of ``ilctrack run``. The measured file is
    read as :func:`ilctrack.sessions.exchange.read_measured` reads: ``columns`` (``{output:
    file column}``) is kept in the session for the steps after this one; ``units_row``: the
    row after the header holds units."""
    cfg, meta = load(folder)
    pending = meta.get("pending")
    if pending is None:
        why = meta.get("held") or (
            f"the session has ended: {meta.get('status')}"
            + (f" ({meta['message']})" if meta.get("message") else "")
        )
        raise SessionError(f"{folder}: nothing is waiting for a measurement: {why}")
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
    answer = folder / ("measured-" + pending["file"].split("-", 1)[1])
    copy = measured_copy(cfg, y)
    if answer.exists() and read_text(answer) != copy:  # never overwrite a measured trial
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
    return issued, size, [*answer_read.warnings, *loop.warnings[before:]]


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
