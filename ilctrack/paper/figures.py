"""The paper's figures and Table 1, each written to a fixed path with its numbers beside it.

Every figure ``X.png`` gets ``X.json``, the metrics of the run behind it. Files are
written under a temporary name and renamed, so a figure on disk is always whole.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from ilctrack.config.experiment import ExperimentConfig
from ilctrack.experiment.runner import RunResult, run_experiment
from ilctrack.plots import runs as plotting
from ilctrack.results.comparison import table_markdown, table_rows
from ilctrack.results.metrics import metrics
from ilctrack.results.run_folder import write_json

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
    from ilctrack.core.files import replace_atomic

    return replace_atomic(path, write)


def _replace_all(writes: list[tuple[Path, Callable[[Path], object]]]) -> list[Path]:
    """Write every file under a temporary name first, then rename them all (a Ctrl-C
    held back meanwhile): a failure while drawing or writing leaves every file as it was,
    not a new figure beside an old sidecar."""
    from ilctrack.results.folders import sigint_held

    staged: list[tuple[Path, Path]] = []
    try:
        for path, write in writes:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
            staged.append((tmp, path))
            write(tmp)
        with sigint_held():
            for tmp, path in staged:
                os.replace(tmp, path)
    finally:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
    return [path for path, _ in writes]


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
MAX_SIDECAR_BYTES = 64 << 20


def _made_by_figure(path: Path, keys: tuple[str, ...]) -> bool:
    """Whether the existing ``path`` is a file ``figure`` writes beside its --out: a PNG
    (the compare plot) or a JSON object with ``keys`` (the metrics or the table's rows).
    Read with a bound, never following a FIFO."""
    import json

    from ilctrack.sweeps.spec import read_bounded

    try:
        raw = read_bounded(path, MAX_SIDECAR_BYTES)
    except (OSError, ValueError):
        return False
    if path.suffix == ".png":
        return raw.startswith(PNG_SIGNATURE)
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(data, dict) and all(k in data for k in keys)


def refuse_clobbering(name: str, out: Path) -> None:
    """ValueError when a file ``figure NAME --out OUT`` writes beside OUT exists and is
    not one a figure wrote (``keep.json`` beside ``--out keep.png``): it is never
    overwritten. ``out`` itself is the user's to name, and is replaced."""
    kind, _ = FIGURES[name]
    keys = ("status", "error_history") if kind is not None else ("rows",)
    for path in outputs(name, out)[1:]:
        if os.path.lexists(path) and not _made_by_figure(path, keys):
            raise ValueError(
                f"--out {out}: {path} exists and is not a file a figure wrote; it is left as "
                "it is: move it or choose another --out"
            )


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
    refuse_clobbering(name, out)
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
        refuse_clobbering(name, out)  # again: a file may have appeared during the run
        return _replace_all(
            [
                (out, lambda p: plotting.save_figure(draw(result, title=title), p)),
                (out.with_suffix(".json"), lambda p: write_json(p, metrics(result))),
            ]
        )
    results = [run(cfg) for cfg in cfgs]
    rows = table_rows(results)
    refuse_clobbering(name, out)
    return _replace_all(
        [
            (out, lambda p: p.write_text(f"**{title}**\n\n" + table_markdown(rows))),
            (out.with_suffix(".json"), lambda p: write_json(p, {"rows": rows})),
            (
                out.with_name(out.stem + "_error_vs_iteration.png"),
                lambda p: plotting.save_figure(
                    plotting.plot_compare(
                        results, title="Tracking error over trials, all controllers"
                    ),
                    p,
                ),
            ),
        ]
    )


# The files of `make reproduce-paper`: name -> (file, the config kinds behind it).
PAPER_FILES: dict[str, tuple[str, tuple[str, ...]]] = {
    "fig3": ("fig3_collocation.png", ("dc",)),
    "fig4": ("fig4_mpc.png", ("mpc",)),
    "fig5": ("fig5_ilc_qp.png", ("ilc_qp",)),
    "fig6": ("fig6_ilc_lqr.png", ("ilc_lqr",)),
    "fig7": ("fig7_ilc_mf.png", ("ilc_mf",)),
    "table1": ("table1.md", ("mpc", "ilc_qp", "ilc_lqr", "ilc_mf")),
}
CONTRACTION_FILE, CONTRACTION_KIND = "contraction.json", "ilc_lqr"


def make_paper(
    cfgs: dict[str, ExperimentConfig],
    out_dir: Path,
    run: Callable[[ExperimentConfig], RunResult] = run_experiment,
) -> list[Path]:
    """Every file of :data:`PAPER_FILES` and ``contraction.json`` in ``out_dir``, from one
    run per experiment: ``cfgs`` maps a controller kind to its config, each is run once
    and every figure and table that needs it is drawn from that stored result. The files
    are the ones ``ilctrack figure NAME ... --out`` and ``ilctrack check-contraction
    --json`` write (what `make reproduce-paper` did with seven processes)."""
    from ilctrack.criterion.contraction import check_contraction, require_invertible_nominal

    missing = sorted({k for _, kinds in PAPER_FILES.values() for k in kinds} - set(cfgs))
    if missing:
        raise ValueError(f"needs a config for each of: {', '.join(missing)}")
    results: dict[str, RunResult] = {}

    def once(cfg: ExperimentConfig) -> RunResult:
        kind = cfg.controller.kind
        if kind not in results:
            results[kind] = run(cfg)
        return results[kind]

    written: list[Path] = []
    for name, (file, kinds) in PAPER_FILES.items():
        written += make_figure(name, [cfgs[k] for k in kinds], out_dir / file, run=once)
    cfg = cfgs[CONTRACTION_KIND]
    require_invertible_nominal(cfg)
    report = check_contraction(cfg)
    written.append(_replace(out_dir / CONTRACTION_FILE, lambda p: write_json(p, report.to_dict())))
    return written


def main(argv: list[str] | None = None) -> int:
    """``python -m ilctrack.paper.figures OUT_DIR CONFIG...``: :func:`make_paper` (one process for
    `make reproduce-paper`). A bad config is one line and exit 2."""
    import argparse
    import sys

    from ilctrack.config.load import ConfigError, load_config

    parser = argparse.ArgumentParser(prog="python -m ilctrack.paper.figures")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("configs", nargs="+")
    args = parser.parse_args(argv)
    try:
        cfgs = {}
        for path in args.configs:
            cfg = load_config(path, [])
            cfgs[cfg.controller.kind] = cfg
        written = make_paper(cfgs, args.out_dir)
    except (ConfigError, ValueError) as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    for path in written:
        sys.stdout.write(f"wrote {path}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
