"""How far the README's counts of model-free ILC (and of the ILC-PD sweep) move with the
rounding of the machine: every count run with OpenBLAS on 1 and on 2 threads, on the
configs as shipped and with the plant's velocity gain moved by one ulp (0.8 to the next
float above and below, on either axis). Written to docs/figures/reproducibility.json and
.md; the README and docs/paper-notes.md quote the ranges.

    .venv/bin/python docs/figures/reproducibility.py   # from the repository root
    make reproducibility                                # the same

It takes about 10 minutes on two shared cores; ``--markdown`` rewrites the .md from the .json.

Why the counts move: the Barzilai-Borwein step of ``ilc_mf`` is a ratio of differences of
successive iterates, so a rounding difference of 1e-16 grows about tenfold per update and
changes the path after a few dozen updates (docs/paper-notes.md); the ILC-PD sweep's
outcome at a point can turn on whether an error ends a hair below or above a threshold
(the tolerance, the growth rule of the runner). The model-based laws (ILC-QP, ILC-LQR, MPC,
the criterion) agree to 1e-9 whatever the threads and the ulp: the table says so too.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "figures"

# (name, config, extra overrides): the counts the README states
RUNS = [
    ("ilc_mf", "configs/ilc_mf.yaml", ()),
    ("ilc_mf_safeguarded", "configs/ilc_mf_safeguarded.yaml", ()),
    ("mpc_ilc_mf", "configs/mpc_ilc_mf.yaml", ()),
    ("ilc_qp", "configs/ilc_qp.yaml", ()),
    ("ilc_lqr", "configs/ilc_lqr.yaml", ()),
    ("mpc", "configs/mpc.yaml", ()),
]
THREADS = (1, 2)
GAIN = 0.8  # the paper's velocity gain (eq. 10)
# the shipped config, then the velocity gain of one axis one ulp up or down
PERTURBATIONS = {
    "as shipped": (),
    "A[0][1] + 1 ulp": (f"plant.A.0.1={math.nextafter(GAIN, 2.0)!r}",),
    "A[0][1] - 1 ulp": (f"plant.A.0.1={math.nextafter(GAIN, 0.0)!r}",),
    "A[2][3] + 1 ulp": (f"plant.A.2.3={math.nextafter(GAIN, 2.0)!r}",),
    "A[2][3] - 1 ulp": (f"plant.A.2.3={math.nextafter(GAIN, 0.0)!r}",),
}
SWEEP = "configs/sweep_velocity_gain.yaml"


def _run_figures(result) -> dict:
    import numpy as np

    errors = np.asarray(result.error_history, dtype=float)
    two = np.array([np.linalg.norm(result.reference - y) for y in result.outputs])
    kept_all = result.trials_kept is None
    return {
        "status": str(result.status),
        "iterations": result.iterations,
        "plant_trials": result.plant_trials,
        "final_error": float(errors[-1]),
        "peak_over_first": float(errors.max() / errors[0]),
        "trials_above_first": int((errors > errors[0]).sum()),
        "peak_2norm_over_first": float(two.max() / two[0]) if kept_all else None,
        "error_history": [float(e) for e in errors],
    }


def _sweep_figures(perturb: bool) -> dict:
    """The ILC-PD half of the shipped sweep: points by status (a point's gain moved one ulp
    up on both axes when ``perturb``)."""
    from collections import Counter

    from ilctrack.config.load import validate
    from ilctrack.experiment.runner import run_experiment
    from ilctrack.sweeps.spec import load_sweep, tasks

    statuses: Counter = Counter()
    converged = []
    for task in tasks(load_sweep(ROOT / SWEEP)):
        config = task.config
        if config is None or config["controller"]["kind"] != "ilc_pd":
            continue
        g = config["plant"]["A"][0][1]
        if perturb:
            config["plant"]["A"][0][1] = config["plant"]["A"][2][3] = math.nextafter(g, 3.0)
        result = run_experiment(validate(config, "point"))
        statuses[str(result.status)] += 1
        if result.converged:
            converged.append(g)
    return {"statuses": dict(statuses), "converged_at": converged}


def worker() -> dict:
    """Every run in this process (its BLAS threads set by the caller's environment)."""
    from ilctrack.config.load import load_config
    from ilctrack.experiment.runner import run_experiment

    out: dict = {"runs": {}, "sweep": {}}
    for name, path, extra in RUNS:
        for label, overrides in PERTURBATIONS.items():
            cfg = load_config(ROOT / path, [*extra, *overrides])
            out["runs"].setdefault(name, {})[label] = _run_figures(run_experiment(cfg))
    for label, perturb in (("as shipped", False), ("gains + 1 ulp", True)):
        out["sweep"][label] = _sweep_figures(perturb)
    return out


def _spread(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "n/a"
    low, high = min(values), max(values)
    if isinstance(low, int):
        return f"{low}" if low == high else f"{low} to {high}"
    low_text, high_text = f"{low:.3g}", f"{high:.3g}"
    return low_text if low_text == high_text else f"{low_text} to {high_text}"


def markdown(measured: dict) -> str:
    cases = [(t, label) for t in measured for label in PERTURBATIONS]
    lines = [
        "### counts over BLAS threads (1, 2) and one-ulp changes of the velocity gain",
        "",
        f"{len(cases)} cases a row: OpenBLAS threads {', '.join(map(str, measured))} x "
        f"{len(PERTURBATIONS)} plants ({', '.join(PERTURBATIONS)}).",
        "",
        "| Run | Updates to converge | Plant trials | Final max \\|e\\| | Peak max \\|e\\| / first "
        "| Trials above the first | Peak \\|\\|e\\|\\|_2 / first | Largest error difference |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, _, _ in RUNS:
        runs = [measured[t]["runs"][name][label] for t, label in cases]
        reference = measured[str(THREADS[0])]["runs"][name]["as shipped"]["error_history"]
        worst = max(
            max(
                (
                    abs(a - b) / max(abs(a), 1e-300)
                    for a, b in zip(r["error_history"], reference, strict=True)
                ),
                default=0.0,
            )
            if len(r["error_history"]) == len(reference)
            else math.inf
            for r in runs
        )
        lines.append(
            f"| `{name}` | {_spread([r['iterations'] for r in runs])} "
            f"| {_spread([r['plant_trials'] for r in runs])} "
            f"| {_spread([r['final_error'] for r in runs])} "
            f"| {_spread([r['peak_over_first'] for r in runs])} "
            f"| {_spread([r['trials_above_first'] for r in runs])} "
            f"| {_spread([r['peak_2norm_over_first'] for r in runs])} "
            f"| {'paths differ' if worst == math.inf else f'{worst:.1e} relative'} |"
        )
    lines += [
        "",
        "### the ILC-PD half of configs/sweep_velocity_gain.yaml (49 gains)",
        "",
        "| BLAS threads | Gains | converged | diverged | max_iterations |",
        "|---|---|---|---|---|",
    ]
    for threads, data in measured.items():
        for label, sweep in data["sweep"].items():
            s = sweep["statuses"]
            lines.append(
                f"| {threads} | {label} | {s.get('converged', 0)} | {s.get('diverged', 0)} "
                f"| {s.get('max_iterations', 0)} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    if sys.argv[1:] == ["--worker"]:
        json.dump(worker(), sys.stdout)
        return
    if sys.argv[1:] == ["--markdown"]:  # the table again, from the stored measurement
        measured = json.loads((OUT / "reproducibility.json").read_text())["measured"]
        (OUT / "reproducibility.md").write_text(markdown(measured))
        return
    measured = {}
    for threads in THREADS:
        env = {**os.environ}
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(threads)
        done = subprocess.run(
            [sys.executable, __file__, "--worker"],
            env=env,
            capture_output=True,
            text=True,
            check=True,
            cwd=ROOT,
        )
        measured[str(threads)] = json.loads(done.stdout)
    from importlib.metadata import version

    from ilctrack.results.provenance import provenance

    solvers = {name: version(name) for name in ("clarabel", "osqp", "daqp")}
    data = {"provenance": provenance(), "solvers": solvers, "measured": measured}
    (OUT / "reproducibility.json").write_text(json.dumps(data, indent=1) + "\n")
    (OUT / "reproducibility.md").write_text(markdown(measured))
    print(markdown(measured))


if __name__ == "__main__":
    main()
