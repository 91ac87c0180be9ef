"""``ilctrack check-contraction``, ``validate``, ``laws`` and ``schema``: what a config or a
law promises, without running it."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from ilctrack.cli.common import AsJson, Overrides, Quiet, _emit_json, _load, app, err, fail, out
from ilctrack.core.textsafe import printable


def _figure_text(figure) -> str:
    if figure.value is None:
        return f"{figure.status}"
    return f"{figure.value:.6g}"


@app.command("check-contraction")
def check_contraction_cmd(
    config: Annotated[str, typer.Argument(help="Experiment config (YAML).")],
    as_json: AsJson = False,
    set_: Overrides = None,
    quiet: Quiet = False,
    plot: Annotated[
        str | None,
        typer.Option(
            "--plot",
            help="Write the frequency-domain criterion |Q (1 - e^{jw lead} L P)| against "
            "frequency, with the line at 1, to this image file (laws with a time-invariant L: "
            "ilc_pd, ilc_fir).",
        ),
    ] = None,
) -> None:
    """Does the configured law contract? Its own iteration operator (e_{k+1} = (I -
    G_actual L) e_k; ILC-QP: L = G_nominal^-1, the paper's eq. 47), with eq. 47 beside it.
    Exit 0 if its 2-norm is below 1 (monotonic convergence guaranteed), 1 if not, 3 if it
    cannot be computed to a stated accuracy, 4 if the law has no linear iteration operator
    (ilc_mf, ilc_constrained) or does not learn (mpc, dc, mpc_offset_free), 2 for a bad
    config."""
    from ilctrack.criterion.contraction import check_contraction, require_computable

    cfg = _load(config, set_, simulated="check-contraction")
    try:
        require_computable(cfg)  # eq. 47, where it is the law's own criterion, needs G_nominal^-1
    except ValueError as exc:
        raise fail(f"{config}: {exc}") from None
    report = check_contraction(cfg)
    if plot is not None and report.frequency is None:
        raise fail(
            f"--plot: {cfg.controller.kind} has no time-invariant learning filter L, so there "
            "is no frequency-domain criterion to draw (ilc_pd and ilc_fir have one)"
        )
    if as_json:
        _emit_json(report.to_dict())
    elif not quiet:
        _print_contraction(report)
    if plot is not None:
        from ilctrack.plots.contraction import plot_frequency_criterion

        figure = plot_frequency_criterion(
            report.frequency, title=f"{report.law}: frequency criterion"
        )
        try:
            figure.savefig(plot, dpi=120)
        except (OSError, ValueError) as exc:
            raise fail(f"--plot: cannot write {plot}: {exc}") from None
        if not quiet:
            err.print(f"written: {printable(plot)}", markup=False)
    raise typer.Exit(report.exit_code)


def _print_contraction(report) -> None:
    """The law's verdict and figures, then the paper's eq. 47 figures beside them."""
    from rich.table import Table

    from ilctrack.criterion.contraction import GUARANTEES, PER_UPDATE_NOTE

    closed = report.system == "closed_loop"
    name = report.law if report.learner is None else f"{report.law} ({report.learner})"
    if report.law_operator is not None:
        table = Table(title=f"the {name} law: ||{report.operator}||")
        table.add_column("measure")
        table.add_column("value", justify="right")
        table.add_column("what it guarantees")
        for key, figure in report.law_operator.items():
            table.add_row(key, _figure_text(figure), report.meaning[key])
        out.print(table)
        for key, figure in report.law_operator.items():
            if figure.value is None:
                err.print(f"{key}: {figure.status}: {printable(figure.reason)}", markup=False)
    paper = dict(report.paper.items())
    G = ("T_actual", "T_nominal") if closed else ("G_actual", "G_nominal")
    out.print(
        f"the paper's criterion (eq. 47{' on the closed loops' if closed else ''}), "
        f"||I - {G[0]} {G[1]}^-1||: "
        + ", ".join(
            f"{label} {_figure_text(paper[key])}"
            for key, label in (
                ("norm_2", "2-norm"),
                ("norm_inf", "inf-norm"),
                ("spectral_radius", "spectral radius"),
            )
        )
        + ("" if report.law_operator is not None else f" ({GUARANTEES['norm_2']})"),
        markup=False,
        soft_wrap=True,
    )
    if closed:
        out.print(
            "T: the lifted closed loop under the MPC, from the learned feedforward to y "
            "(T_actual on the plant, T_nominal on the nominal model)",
            markup=False,
        )
    if report.system == "linearisation":
        out.print(
            "G: the plant and the nominal model linearised along trial 0's input (a "
            "nonlinear model): a local statement, for small errors near that trajectory; "
            f"{PER_UPDATE_NOTE}",
            markup=False,
        )
    if report.frequency is not None:
        import math

        from ilctrack.criterion.contraction import beside_one

        frequency = report.frequency
        peak = (
            f"{beside_one(frequency.peak)} at {frequency.peak_hz:.3g} Hz"
            if math.isfinite(frequency.peak)
            else "unbounded (a pole on the unit circle)"
        )
        out.print(
            f"frequency criterion, max over w of {frequency.operator}: {peak} "
            f"({'below' if frequency.satisfied else 'not below'} 1; {frequency.note})",
            markup=False,
            soft_wrap=True,
        )
    verdict = report.verdict
    text = {
        "guaranteed": "guaranteed",
        "not_guaranteed": "NOT guaranteed",
        "not_computable": "cannot be stated",
        "not_applicable": "not applicable",
    }[verdict.status]
    out.print(
        f"monotonic convergence of {name}: {text} ({printable(verdict.reason)})",
        markup=False,
        soft_wrap=True,
    )


@app.command("validate")
def validate_cmd(
    config: Annotated[str, typer.Argument(help="Experiment config (YAML).")],
    set_: Overrides = None,
    quiet: Quiet = False,
    as_json: AsJson = False,
) -> None:
    """Check a config without running it, and say what a run will cost."""
    from ilctrack.config.load import ConfigError, load_config
    from ilctrack.experiment.build import build_experiment

    notes: list[str] = []
    try:
        cfg = load_config(config, set_ or [], notes=notes)
    except ConfigError as exc:
        if as_json:
            _emit_json({"valid": False, "error": str(exc)})
        raise fail(str(exc)) from None
    for note in notes:  # what a change of controller.kind dropped
        err.print(f"note: {printable(note)}", markup=False)
    experiment = build_experiment(cfg)
    report = {
        "valid": True,
        "controller": cfg.controller.kind,
        "N": cfg.steps,
        "nstates": cfg.nominal.nstates,
        "ninputs": cfg.nominal.ninputs,
        "noutputs": cfg.nominal.noutputs,
        "max_trials": experiment.max_trials,
        "history_bytes": experiment.kept_history_bytes(),
        "keeps_every_trial": experiment.keep_all_trials,
        "not_checked": experiment.spec.doc.validation_note or None,
    }
    if as_json:
        _emit_json(report)
        return
    if quiet:
        return
    out.print(
        f"{printable(config)}: valid ({cfg.controller.kind}, N = {cfg.steps}, "
        f"{cfg.nominal.nstates} states, {cfg.nominal.ninputs} inputs, "
        f"{cfg.nominal.noutputs} outputs; at most {experiment.max_trials} trials, "
        f"{report['history_bytes'] / 1e6:.3g} MB of trial history"
        f"{'' if experiment.keep_all_trials else ': the first and last trials kept'})",
        markup=False,
        soft_wrap=True,
    )
    if experiment.spec.doc.validation_note:
        err.print(f"note: {experiment.spec.doc.validation_note}", markup=False, soft_wrap=True)


def _law_parameters(spec) -> list[dict]:
    """The fields of a law's config model: name, default, description."""
    from pydantic import ValidationError

    try:  # the defaults as a config dump writes them (its sections' own serializers)
        dumped = spec.config().model_dump(mode="json")
    except ValidationError:  # a law with a required field
        dumped = {}
    out_fields = []
    for name, info in spec.config.model_fields.items():
        if name == "kind":
            continue
        default = None if info.is_required() else info.get_default(call_default_factory=True)
        if hasattr(default, "model_dump"):  # a section (an observer, the inner MPC)
            default = dumped.get(name, default.model_dump(mode="json"))
        out_fields.append(
            {
                "name": name,
                "required": info.is_required(),
                "default": default,
                "description": info.description or "",
            }
        )
    return out_fields


@app.command()
def laws(as_json: AsJson = False, quiet: Quiet = False) -> None:
    """List every controller kind: its update law, what it needs of the plant, its parameters."""
    from ilctrack.controllers import REGISTRY

    data = [
        {
            "kind": spec.kind,
            "label": spec.label,
            "summary": spec.doc.summary,
            "equation": spec.doc.equation,
            "learning": spec.learning,
            "model_required": spec.doc.model_required,
            "plant_access": spec.doc.plant_access,
            "parameters": _law_parameters(spec),
        }
        for spec in REGISTRY.values()
    ]
    if as_json:
        _emit_json(data)
        return
    if quiet:
        return
    for law in data:
        out.print(f"[bold]{law['kind']}[/bold] ({law['label']}): {law['summary']}")
        out.print(f"  law:    {law['equation']}", markup=False, soft_wrap=True)
        out.print(f"  model:  {law['model_required']}", markup=False, soft_wrap=True)
        out.print(f"  plant:  {law['plant_access']}", markup=False, soft_wrap=True)
        params = ", ".join(
            p["name"] + ("" if p["required"] else f"={json.dumps(p['default'])}")
            for p in law["parameters"]
        )
        out.print(f"  params: {params}", markup=False, soft_wrap=True)


@app.command()
def schema(
    markdown: Annotated[
        bool, typer.Option("--markdown", help="The config reference as Markdown instead.")
    ] = False,
    quiet: Quiet = False,
) -> None:
    """Print the JSON Schema of experiment configs (-q is accepted and changes nothing:
    the schema is the output)."""
    if markdown:
        from ilctrack.config.reference_doc import config_reference_markdown

        typer.echo(config_reference_markdown(), nl=False)
        return
    from ilctrack.config.experiment import ExperimentConfig

    typer.echo(json.dumps(ExperimentConfig.model_json_schema(), indent=2))
