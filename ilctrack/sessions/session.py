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
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ilctrack.config.experiment import ExperimentConfig
from ilctrack.controllers import REGISTRY
from ilctrack.core.csvio import read_text
from ilctrack.core.csvio import write_atomic as _write_atomic
from ilctrack.experiment.build import build_experiment
from ilctrack.experiment.loop import Ask, LoopError, TrialLoop
from ilctrack.experiment.runner import law_loop, law_of, stop_rules
from ilctrack.results.metrics import config_dump
from ilctrack.sessions import guard
from ilctrack.sessions.exchange import (
    SessionError,
    issued_text,
    measured_copy,
    read_answer,
    signal_names,
)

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
    meta = guard.read_meta(meta_path, FORMAT)  # config.yaml checked against its hash
    key = (str(Path(folder).resolve()), meta["files"].get("config.yaml"))
    cfg = _WARM_CONFIGS.get(key) if _WARM_CONFIGS else None
    if cfg is None:
        try:
            cfg = load_config(folder / "config.yaml")
        except ConfigError as exc:
            raise SessionError(str(exc)) from None
    return cfg, meta


def last_meta(folder: Path) -> dict:
    """``session.json`` as the step that holds the session's lock has just written it (no
    second check of what that step checked and sealed)."""
    return json.loads((folder / SESSION_FILE).read_text(encoding="utf-8"))


def _save_loop(folder: Path, step: int, loop: TrialLoop) -> tuple[str, dict, bytes]:
    """The loop where it stands: the name of its arrays file ``loop-<step>.npz`` (one per
    step, never rewritten), its JSON part (for session.json) and the file's bytes."""
    loop_meta, arrays = loop.snapshot()
    name = f"loop-{step:03d}.npz"
    buffer = io.BytesIO()
    np.savez(buffer, **{k: np.asarray(v, dtype=float) for k, v in arrays.items()})
    return name, loop_meta, buffer.getvalue()


# The experiment and law a session's config builds, built once by `learn serve`
# (ilctrack.sessions.server) before it forks a process per step: a forked step finds them
# here as a cold step would build them, untouched (each step's process has its own copy).
# Keyed by the config as it was validated and the recorded hashes of the files it refers
# to; a cold step finds this empty.
_WARM: dict[str, tuple[Any, Any]] = {}
# and the validated config of a session's config.yaml: (absolute folder, the file's recorded
# hash; read_meta has checked the file against it) -> ExperimentConfig
_WARM_CONFIGS: dict[tuple[str, str | None], ExperimentConfig] = {}


def _warm_key(cfg: ExperimentConfig, meta: dict) -> str:
    copied = sorted((n, h) for n, h in meta.get("files", {}).items() if n.startswith("files/"))
    return json.dumps([config_dump(cfg), copied], sort_keys=True, default=str)


def warm(folder: Path) -> None:
    """Validate the config and build the experiment and law of the session in ``folder``
    once, for every step of
    this process and of the processes it forks (``learn serve``); SessionError as a step
    would raise it."""
    cfg, meta = load(folder)
    experiment = _experiment(cfg)
    _WARM[_warm_key(cfg, meta)] = (experiment, law_of(experiment, cfg.controller))
    _WARM_CONFIGS[(str(Path(folder).resolve()), meta["files"].get("config.yaml"))] = cfg


def _restore_loop(folder: Path, cfg: ExperimentConfig, meta: dict) -> tuple[Any, TrialLoop]:
    built = _WARM.get(_warm_key(cfg, meta)) if _WARM else None
    if built is not None:
        experiment, law = built
    else:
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


def init(cfg: ExperimentConfig, folder: Path, *, clip: bool = False) -> tuple[Issued, list[str]]:
    """Start a session in the new (or empty) ``folder``: write the first input to apply."""
    if folder.exists() and any(folder.iterdir()):
        raise SessionError(f"{folder}: exists and is not empty; a session starts in a new folder")
    experiment = _experiment(cfg)
    loop = law_loop(experiment, cfg.controller, limit_action="clip" if clip else "hold")
    if loop.held is not None:
        raise SessionError(
            f"{loop.held}: not issued (start the session with --clip to clip such inputs instead)"
        )
    if loop.done:  # the initial input is not finite
        raise SessionError(f"the first input: {loop.message}")
    folder.mkdir(parents=True, exist_ok=True)
    meta: dict = {
        "format": FORMAT,
        "id": uuid.uuid4().hex,  # which session a step server serves (sessions.served)
        "law": cfg.controller.kind,
        "step": 0,
        "notes": [],
    }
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


def progress_figure(cfg: ExperimentConfig, folder: Path, meta: dict):
    """The session's figure (:func:`ilctrack.plots.session.session_figure`): the error of
    every measured trial and the last measured output against the reference."""
    from ilctrack.plots.session import session_figure

    k, y = last_measured(folder, cfg, meta)
    reference = build_experiment(cfg).problem.reference
    return session_figure(
        cfg,
        [float(e) for e in meta["errors"]],
        reference=reference,
        last_measured=y,
        last_trial=k,
        status=meta.get("status"),
    )


# --------------------------------------------------------------------------- what is on disk


def session_files(folder: Path, meta: dict) -> dict[str, list[str] | str | None]:
    """The session's exchanged files: ``issued`` (inputs and requests, in order),
    ``accepted`` (the measured copies) and ``pending`` (the issued file waiting for its
    answer; None once the session stopped or holds its input back)."""
    names = sorted(meta.get("files", {}))
    pending = meta.get("pending")
    return {
        "issued": [n for n in names if n.startswith(("input-", "request-"))],
        "accepted": [n for n in names if n.startswith("measured-")],
        "pending": None if pending is None else pending["file"],
    }


@dataclass(frozen=True)
class FinalInput:
    """The learned input to keep on the machine: that of the measured trial ``trial`` with
    the smallest error (the last one when the session converged), from the issued file
    ``file``; ``u`` ``(N, ninputs)`` at ``t = k dt``."""

    trial: int
    file: str
    error: float
    u: np.ndarray
    t: np.ndarray


def final_input(folder: Path, cfg: ExperimentConfig, meta: dict) -> FinalInput:
    """The :class:`FinalInput` of the session, read from its issued file after checking that
    file against the hash the session recorded and its own first line."""
    from ilctrack.sessions.exchange import read_issued

    errors = [float(e) for e in meta["errors"]]
    finite = [(e, k) for k, e in enumerate(errors) if np.isfinite(e)]
    if not finite:
        raise SessionError(f"{folder}: no trial measured yet (or none with a finite error)")
    error, trial = min(finite, key=lambda item: (item[0], -item[1]))  # ties: the later trial
    name = f"input-{trial:03d}.csv"
    guard.verify(folder, meta, [name])
    first = read_text(folder / name).partition("\n")[0]
    digest = first.rpartition("sha256=")[2].strip()
    u = read_issued(folder / name, digest=digest, names=signal_names(cfg, "inputs"), N=cfg.steps)
    return FinalInput(trial=trial, file=name, error=error, u=u, t=cfg.dt * np.arange(cfg.steps))


def final_input_text(cfg: ExperimentConfig, meta: dict, final: FinalInput) -> str:
    """The CSV ``learn export`` writes: a comment naming where it comes from, then ``t`` and
    one column per input (as the issued files, without their hash line)."""
    from ilctrack.core.csvio import format_table

    status = meta.get("status") or "still learning"
    first = (
        f"# ilctrack final input: {final.file} (trial {final.trial} of {cfg.name}, "
        f"{cfg.controller.norm}-norm error {final.error:.6g}; session {status})"
    )
    return format_table(
        ["t", *signal_names(cfg, "inputs")], np.column_stack([final.t, final.u]), first_line=first
    )


def last_measured(folder: Path, cfg: ExperimentConfig, meta: dict) -> tuple[int | None, Any]:
    """The last measured trial ``(k, y (N, noutputs))``, from its copy in the session;
    ``(None, None)`` before the first."""
    from ilctrack.core import csvio

    k = len(meta["errors"]) - 1
    if k < 0:
        return None, None
    path = folder / f"measured-{k:03d}.csv"
    try:
        table = csvio.read_table(path)
        y = csvio.select(table, ["t", *signal_names(cfg, "outputs")]).values[:, 1:]
    except csvio.CsvError as exc:
        raise SessionError(str(exc)) from None
    return k, y


def go_on(
    folder: Path,
    *,
    clip: bool = False,
    limits: tuple[float, float] | None = None,
    trials: int | None = None,
    note: str = "",
) -> tuple[Issued | None, list[str]]:
    """Go on from where the session waits for a person, the choice recorded in
    ``session.json`` (``notes``): a next input held back at the input limits is issued
    clipped (``clip``), or as planned within new ``limits`` (clipped to them with ``clip``);
    a session that stopped (converged, diverged, max_iterations) runs ``trials`` more. The
    measured trials so far are kept either way (the loop's ``release`` and ``go_on``)."""
    cfg, meta = load(folder)
    _, loop = _restore_loop(folder, cfg, meta)
    before = len(loop.warnings)
    try:
        if loop.held is not None:
            if trials is not None:
                raise SessionError(
                    f"{folder}: the next input is held back ({loop.held}): go on with --clip "
                    "or --limits LOW,HIGH (--trials is for a session that stopped)"
                )
            if not clip and limits is None:
                raise SessionError(f"{folder}: held: say how to go on: --clip or --limits LOW,HIGH")
            loop.release(action="clip" if clip else "run", limits=limits)
            action = "clip" if clip else "limits"
        elif loop.done:
            if trials is None:
                raise SessionError(
                    f"{folder}: the session stopped ({loop.status.value}): --trials N runs N "
                    "more trials"
                )
            if trials < 1:
                raise SessionError(f"--trials: at least 1, got {trials}")
            loop.go_on(trials)
            action = "more_trials"
        else:
            pending = meta.get("pending") or {}
            raise SessionError(
                f"{folder}: nothing to go on from: the session waits for the answer to "
                f"{pending.get('file')}"
            )
    except LoopError as exc:
        raise SessionError(f"{folder}: {exc}") from None
    writes: list = []
    issued = _issue_next(folder, cfg, loop, meta, writes)
    meta["step"] = int(meta["step"]) + 1
    meta.setdefault("notes", []).append(
        {
            "step": meta["step"],
            "action": action,
            "limits": None if limits is None else [float(limits[0]), float(limits[1])],
            "trials": trials,
            "note": note,
        }
    )
    name, meta["loop_state"], data = _save_loop(folder, meta["step"], loop)
    writes.append((folder / name, data))
    meta["loop"] = name
    meta["errors"] = meta["loop_state"]["errors"]
    _commit(folder, writes, meta)
    return issued, loop.warnings[before:]
