"""``ilctrack learn``: learning sessions on a machine, file by file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ilctrack.cli.common import (
    AsJson,
    Overrides,
    Quiet,
    _emit_json,
    _exit_on_interrupt,
    _load,
    app,
    err,
    fail,
    out,
)
from ilctrack.core.textsafe import printable

learn_app = typer.Typer(
    no_args_is_help=True,
    help="Learn on a real machine: issue inputs as CSV files, read the measured trials back.",
)


app.add_typer(learn_app, name="learn")

# The program a step of `learn serve` runs (ilctrack.cli.app.served_step): set by the app,
# which composes the program, so that this module need not import it back.
served_program = None


_REQUEST_TEXT = {
    "trial": "the next learning trial",
    "time_reversed_error": "an extra trial for the adjoint: apply this input (the last error, "
    "time-reversed) as it is",
    "zero_input": "an extra trial with zero input, to measure the free response",
    "gradient_direction": "an extra trial along the gradient direction, to check the step "
    "before it is taken",
}


def _say_next(issued, as_json: bool, quiet: bool, extra: dict | None = None) -> None:
    what = _REQUEST_TEXT.get(issued.kind, issued.kind)
    folder = issued.path.parent
    data = {"next": str(issued.path), "kind": issued.kind, "trial": issued.trial, **(extra or {})}
    if as_json:
        _emit_json(data)
    elif not quiet:
        out.print(
            f"next: apply {printable(str(issued.path))} ({what}; trial {issued.trial}); then "
            f"ilctrack learn step {printable(str(folder))} --measured FILE",
            markup=False,
            soft_wrap=True,
        )


@learn_app.command("init")
def learn_init(
    config: Annotated[str, typer.Argument(help="Experiment config (YAML); plant optional.")],
    session: Annotated[Path, typer.Option("--session", help="New folder for the session.")],
    clip: Annotated[
        bool, typer.Option("--clip", help="Clip issued inputs to input_limits (else refuse).")
    ] = False,
    set_: Overrides = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Start a learning session: write the first input to apply. The files the config
    refers to are copied into the session, so that it can be moved."""
    from ilctrack.sessions import portable
    from ilctrack.sessions import session as sessions

    cfg = _load(config, set_)
    try:
        issued, warnings = portable.start(cfg, session, clip=clip)
    except (sessions.SessionError, OSError) as exc:
        raise fail(str(exc)) from None
    for warning in warnings:
        err.print(warning, markup=False)
    _say_next(issued, as_json, quiet)


@learn_app.command("step")
def learn_step(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    measured: Annotated[Path, typer.Option("--measured", help="The measured trial (CSV).")],
    resample: Annotated[
        bool, typer.Option("--resample", help="Interpolate a trial sampled at other times.")
    ] = False,
    columns: Annotated[
        str | None,
        typer.Option(
            "--columns",
            help="Read outputs from columns named otherwise: x=pos_x,y=pos_y (t=time too); "
            "kept in the session for the next steps.",
        ),
    ] = None,
    units_row: Annotated[
        bool, typer.Option("--units-row", help="The row after the header holds units.")
    ] = False,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Read the measured answer to the last issued file; write the next one."""
    from ilctrack.core.csvio import parse_column_map
    from ilctrack.sessions import guard
    from ilctrack.sessions import session as sessions

    try:
        column_map = None if columns is None else parse_column_map(columns)
    except ValueError as exc:
        raise fail(str(exc)) from None
    with _exit_on_interrupt():
        try:
            with guard.locked(session):  # one step at a time (issue 22, item 3)
                issued, size, warnings = sessions.step(
                    session, measured, resample=resample, columns=column_map, units_row=units_row
                )
                meta = sessions.last_meta(session)
        except sessions.SessionError as exc:
            raise fail(guard.explain_answered(session, exc)) from None
        except OSError as exc:
            raise fail(str(exc)) from None
    for warning in warnings:
        err.print(printable(warning), markup=False)
    if size is not None and not quiet and not as_json:
        out.print(f"measured trial {len(meta['errors']) - 1}: error {size:.4g}", markup=False)
    if issued is None:
        _say_stopped(session, meta, as_json, quiet, {"error": size})
        return
    _say_next(issued, as_json, quiet, {"error": size, "status": None})


@learn_app.command("serve")
def learn_serve(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    idle_timeout: Annotated[
        float,
        typer.Option("--idle-timeout", help="Stop after this many seconds without a step.", min=0),
    ] = 3600.0,
    quiet: Quiet = False,
) -> None:
    """Serve `learn step` for this session from a warm process, in the foreground (run it in
    a terminal beside the machine's script; Ctrl-C stops it). Each step is the very program a
    cold `learn step` runs, with the same output and exit code, everything written before it
    answers; without a server, `learn step` runs on its own as ever."""
    from ilctrack.sessions import guard, server
    from ilctrack.sessions import session as sessions

    def say(line: str) -> None:
        if not quiet:
            out.print(
                f"learn serve: {printable(line)}", markup=False, highlight=False, soft_wrap=True
            )

    with _exit_on_interrupt():
        try:
            _, meta = sessions.load(session)
            guard.verify(session, meta)
            sessions.warm(session)  # the problem and law, built once for every step
            # what a step imports lazily, imported once here (forked steps find it loaded)
            import ilctrack.core.csvio  # noqa: F401
            import ilctrack.sessions.exchange  # noqa: F401
        except (sessions.SessionError, OSError) as exc:
            raise fail(str(exc)) from None
    try:
        reason = server.serve(session, run_step=served_program, idle_timeout=idle_timeout, say=say)
    except (sessions.SessionError, OSError) as exc:
        raise fail(str(exc)) from None
    say(f"stopped: {reason}")


def _say_stopped(folder: Path, meta: dict, as_json: bool, quiet: bool, extra: dict) -> None:
    """A session that issues nothing more: it stopped (converged, diverged, ...) or holds
    its next input back at the input limits."""
    data = {
        "next": None,
        "status": meta.get("status"),
        "message": meta.get("message"),
        "held": meta.get("held"),
        **extra,
    }
    if as_json:
        _emit_json(data)
        return
    if quiet:
        return
    if meta.get("held"):
        out.print(f"held: {printable(meta['held'])}: nothing issued", markup=False)
    else:
        why = f": {printable(meta['message'])}" if meta.get("message") else ""
        out.print(f"session {meta.get('status')}{why}; nothing more to apply", markup=False)


@learn_app.command("go-on")
def learn_go_on(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    clip: Annotated[
        bool, typer.Option("--clip", help="Issue the held input clipped to the limits.")
    ] = False,
    limits: Annotated[
        str | None,
        typer.Option("--limits", help="New input limits LOW,HIGH for the held input and after."),
    ] = None,
    trials: Annotated[
        int | None, typer.Option("--trials", help="After a stop: run this many more trials.")
    ] = None,
    note: Annotated[str, typer.Option("--note", help="Why; recorded in the session.")] = "",
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Go on where the session waits for a person: an input held back at the limits
    (--clip, --limits) or a session that stopped (--trials N); recorded in session.json."""
    from ilctrack.sessions import guard
    from ilctrack.sessions import session as sessions

    bounds = None
    if limits is not None:
        try:
            low, high = (float(v) for v in limits.split(","))
            if not (low < high) or not all(map(lambda v: abs(v) < float("inf"), (low, high))):
                raise ValueError
        except ValueError:
            raise fail(f"--limits: expected LOW,HIGH with LOW < HIGH, got {limits!r}") from None
        bounds = (low, high)
    with _exit_on_interrupt():
        try:
            with guard.locked(session):
                issued, warnings = sessions.go_on(
                    session, clip=clip, limits=bounds, trials=trials, note=note
                )
                _, meta = sessions.load(session)
        except (sessions.SessionError, OSError) as exc:
            raise fail(str(exc)) from None
    for warning in warnings:
        err.print(printable(warning), markup=False)
    if issued is None:
        _say_stopped(session, meta, as_json, quiet, {})
        return
    _say_next(issued, as_json, quiet, {"status": None})


@learn_app.command("status")
def learn_status(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """The error of every measured trial, the status, the files issued, accepted and
    pending, the final input; draws progress.png (the errors with their unit and the
    tolerance, the last measured output against the reference)."""
    from ilctrack.plots.runs import save_figure
    from ilctrack.sessions import guard
    from ilctrack.sessions import session as sessions

    try:
        cfg, meta = sessions.load(session)
        guard.verify(session, meta)  # every file, the measured copies too
        errors = [float(x) for x in meta["errors"]]  # a non-finite one is stored by name
        final = sessions.final_input(session, cfg, meta) if errors else None
        save_figure(sessions.progress_figure(cfg, session, meta), session / "progress.png")
    except (sessions.SessionError, OSError) as exc:
        raise fail(str(exc)) from None
    from ilctrack.sessions.served import probe

    hello = probe(str(session))
    served = None if hello is None else hello.get("pid")
    pending = meta.get("pending")
    files = sessions.session_files(session, meta)
    data = {
        "law": meta["law"],
        "errors": meta["errors"],
        "tolerance": cfg.controller.tolerance,
        "norm": cfg.controller.norm,
        "status": meta.get("status"),  # converged, diverged, max_iterations; None: learning
        "converged": meta.get("status") == "converged",
        "message": meta.get("message") or None,
        "held": meta.get("held"),
        "next": None if pending is None else str(session / pending["file"]),
        "next_kind": None if pending is None else pending["kind"],
        "files": files,
        "final_input": None if final is None else final.file,
        "final_trial": None if final is None else final.trial,
        "progress": str(session / "progress.png"),
        "served": served,  # learn serve's pid, or None: steps run on their own
    }
    if as_json:
        _emit_json(data)
        return
    if quiet:
        return
    out.print(
        f"session {printable(str(session))}: {printable(meta['law'])} ({cfg.name})", markup=False
    )
    for k, size in enumerate(errors):
        flag = " (below tolerance)" if size < cfg.controller.tolerance else ""
        out.print(f"  trial {k}: {cfg.controller.norm}-norm error {size:.4g}{flag}", markup=False)
    if data["next"] is not None:
        out.print(f"next: {printable(data['next'])} ({printable(data['next_kind'])})", markup=False)
    elif data["held"]:
        out.print(f"held: {printable(data['held'])}: nothing issued", markup=False)
    else:
        why = f": {printable(data['message'])}" if data["message"] else ""
        out.print(f"status: {data['status']}{why}; nothing more to apply", markup=False)
    out.print(f"issued: {_listed(files['issued'])}", markup=False, soft_wrap=True)
    out.print(f"accepted: {_listed(files['accepted'])}", markup=False, soft_wrap=True)
    out.print(f"pending: {printable(files['pending'] or 'nothing')}", markup=False)
    if final is not None:
        keep = "keep on the machine" if data["status"] else "best so far"
        out.print(
            f"final input ({keep}): {final.file} (trial {final.trial}, error {final.error:.4g}); "
            f"ilctrack learn export {printable(str(session))} writes it",
            markup=False,
            soft_wrap=True,
        )
    out.print(f"drawn: {printable(data['progress'])}", markup=False)
    out.print(
        f"served: by learn serve (pid {served})"
        if served is not None
        else "served: no (each learn step runs on its own; learn serve keeps one warm)",
        markup=False,
    )


def _listed(names: list[str]) -> str:
    if not names:
        return "none"
    shown = names if len(names) <= 6 else [*names[:3], "...", *names[-2:]]
    return f"{len(names)}: " + printable(", ".join(shown))


@learn_app.command("export")
def learn_export(
    session: Annotated[Path, typer.Argument(help="The session folder.")],
    out_file: Annotated[
        Path | None,
        typer.Option("--out", help="Where to write; default SESSION/final-input.csv."),
    ] = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Write the final learned input (the measured trial with the smallest error: the last
    one once converged) with its times as CSV: t, then one column per input."""
    from ilctrack.core.csvio import write_atomic
    from ilctrack.sessions import session as sessions

    target = out_file if out_file is not None else session / "final-input.csv"
    try:
        cfg, meta = sessions.load(session)
        final = sessions.final_input(session, cfg, meta)
        text = sessions.final_input_text(cfg, meta, final)
    except (sessions.SessionError, OSError) as exc:
        raise fail(str(exc)) from None
    try:
        write_atomic(target, text)
    except OSError as exc:
        raise fail(f"learn export --out {target}: cannot write: {exc.strerror or exc}", 1) from None
    data = {
        "written": str(target),
        "file": final.file,
        "trial": final.trial,
        "error": final.error,
        "status": meta.get("status"),
    }
    if as_json:
        _emit_json(data)
    elif not quiet:
        out.print(
            f"written: {printable(str(target))} ({final.file}, trial {final.trial}, error "
            f"{final.error:.4g}; session {meta.get('status') or 'still learning'})",
            markup=False,
            soft_wrap=True,
        )
