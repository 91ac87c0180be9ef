"""The paper's figures and Table 1, each written to a fixed path with its numbers beside it.

Every figure ``X.png`` gets ``X.json``, the metrics of the run behind it. Files are
written under a temporary name and renamed, so a figure on disk is always whole.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from ilctrack import plotting
from ilctrack.compare import table_markdown, table_rows
from ilctrack.config import ExperimentConfig
from ilctrack.metrics import metrics
from ilctrack.results import write_json
from ilctrack.runner import RunResult, run_experiment

# name -> (controller kind it needs, title)
FIGURES: dict[str, tuple[str | None, str]] = {
    "fig3": ("dc", "Fig. 3: reference and direct-collocation path against time"),
    "fig4": ("mpc", "Fig. 4: MPC trajectory and reference"),
    "fig5": ("ilc_qp", "Fig. 5: tracking error over iterations, ILC-QP"),
    "fig6": ("ilc_lqr", "Fig. 6: tracking error over iterations, ILC-LQR"),
    "fig7": ("ilc_mf", "Fig. 7: tracking error over iterations, ILC-MF"),
    "table1": (None, "Table 1: performance comparison, measured"),
}


def _replace(path: Path, write: Callable[[Path], object]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# Image formats a figure may be written in (matplotlib's, by the suffix of --out).
IMAGE_SUFFIXES = (".png", ".svg", ".pdf")


def outputs(name: str, out: Path) -> list[Path]:
    """The files ``figure NAME --out OUT`` writes; ValueError for an unusable ``out``."""
    kind, _ = FIGURES[name]
    allowed = IMAGE_SUFFIXES if kind is not None else (".md",)
    if out.suffix.lower() not in allowed:
        got = f"{out.suffix!r}" if out.suffix else "no suffix"
        raise ValueError(f"--out {out}: {name} is written as {' or '.join(allowed)}, got {got}")
    files = [out, out.with_suffix(".json")]
    if kind is None:
        files.append(out.with_name(out.stem + "_error_vs_iteration.png"))
    if len({f.resolve() for f in files}) != len(files):
        raise ValueError(f"--out {out}: its outputs would overwrite each other")
    return files


def make_figure(
    name: str,
    cfgs: list[ExperimentConfig],
    out: Path,
    run: Callable[[ExperimentConfig], RunResult] = run_experiment,
) -> list[Path]:
    kind, title = FIGURES[name]
    outputs(name, out)  # refuse an unusable --out before any run
    if kind is not None:
        if len(cfgs) != 1 or cfgs[0].controller.kind != kind:
            got = ", ".join(c.controller.kind for c in cfgs)
            raise ValueError(f"needs one {kind} config, got: {got}")
        result = run(cfgs[0])
        draw = (
            plotting.plot_error_history
            if name in ("fig5", "fig6", "fig7")
            else plotting.plot_path
            if name == "fig4" and result.config.signals.planar
            else plotting.plot_outputs
        )
        figure = _replace(out, lambda p: plotting.save_figure(draw(result, title=title), p))
        sidecar = _replace(out.with_suffix(".json"), lambda p: write_json(p, metrics(result)))
        return [figure, sidecar]
    results = [run(cfg) for cfg in cfgs]
    rows = table_rows(results)
    table = _replace(out, lambda p: p.write_text(f"**{title}**\n\n" + table_markdown(rows)))
    data = _replace(out.with_suffix(".json"), lambda p: write_json(p, {"rows": rows}))
    plot = _replace(
        out.with_name(out.stem + "_error_vs_iteration.png"),
        lambda p: plotting.save_figure(
            plotting.plot_compare(results, title="Tracking error over trials, all controllers"), p
        ),
    )
    return [table, data, plot]
