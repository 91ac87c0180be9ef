"""The tables and figures of README's "MPC that copes with mismatch": plain MPC, output
feedback, offset-free MPC, the ILC laws and MPC + ILC, on the paper's setup and on a
noisy, disturbed one (written to docs/figures/mpc_copes.md, .json and two .png).

    .venv/bin/python docs/figures/mpc_copes.py    # from the repository root (make mpc-figures)

Every row is also one `ilctrack compare` away: the commands are in the markdown.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ilctrack.config.load import apply_override, load_config, validate  # noqa: E402
from ilctrack.controllers import REGISTRY  # noqa: E402
from ilctrack.experiment.runner import run_experiment  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "figures"

# (config, extra overrides): the rows of both tables
ROWS = [
    ("mpc", ()),
    ("mpc_output_feedback", ()),
    ("mpc_offset_free", ()),
    ("ilc_qp", ()),
    ("ilc_norm_optimal", ()),
    ("ilc_mf", ()),
    ("mpc_ilc", ()),
    ("mpc_ilc", ("controller.learning={kind: ilc_qp}",)),
    ("mpc_ilc", ("controller.mpc={kind: mpc_offset_free}",)),
    ("mpc_ilc_mf", ()),
]
# the noisy, disturbed setup: 2 mm of measurement noise, a trial-varying input
# disturbance (0.05 m/s^2 white) and a repeating output one (a 0.3 Hz sinusoid)
DISTURBED = (
    "disturbance.measurement_noise.sigma=0.002",
    "disturbance.trial_varying.at=input",
    "disturbance.trial_varying.sigma=0.05",
    "disturbance.repeating.at=output",
    "disturbance.repeating.kind=sinusoid",
    "disturbance.repeating.amplitude=[0.02,0.01]",
    "disturbance.repeating.frequency_hz=0.3",
    "seed=1",
)


def run(name: str, overrides: tuple[str, ...]):
    data = load_config(ROOT / "configs" / f"{name}.yaml").model_dump(mode="json")
    for override in overrides:
        apply_override(data, override)
    return run_experiment(validate(data, name))


def row(result, name: str, overrides: tuple[str, ...]) -> dict:
    params = result.config.controller
    clean = result.noise_free_error_history
    return {
        "controller": REGISTRY[params.kind].label_for(params),
        "config": name + "".join(f" --set {o}" for o in overrides),
        "status": result.status.value,
        "plant_trials": result.plant_trials,
        "first_error": result.error_history[0],
        "final_error": result.error_history[-1],
        "best_error": min(result.error_history),
        "noise_free_final": None if not clean else clean[-1],
        # mean of the last 5 trials' noise-free error: where the run settles
        "noise_free_floor": None if not clean else float(np.mean(clean[-5:])),
    }


def cell(value) -> str:
    return "n/a" if value is None or not np.isfinite(value) else f"{value:.3g}"


def table(rows: list[dict], noisy: bool) -> str:
    if noisy:
        head = (
            "| Controller | Config | Status | Trials on the plant | Final max \\|e\\| measured "
            "| noise-free | Noise-free floor (last 5) |\n|---|---|---|---|---|---|---|\n"
        )
        body = [
            f"| {r['controller']} | `{r['config']}` | {r['status']} | {r['plant_trials']} "
            f"| {cell(r['final_error'])} | {cell(r['noise_free_final'])} "
            f"| {cell(r['noise_free_floor'])} |"
            for r in rows
        ]
    else:
        head = (
            "| Controller | Config | Status | Trials on the plant | First max \\|e\\| "
            "| Final max \\|e\\| |\n|---|---|---|---|---|---|\n"
        )
        body = [
            f"| {r['controller']} | `{r['config']}` | {r['status']} | {r['plant_trials']} "
            f"| {cell(r['first_error'])} | {cell(r['final_error'])} |"
            for r in rows
        ]
    return head + "\n".join(body) + "\n"


def plot(results, rows, title: str, noisy: bool):
    """Error per trial: feedback (and feedback + learning) left, open-loop ILC right; the
    noise-free error under noise (the measured one is in the table)."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    for result, r in zip(results, rows, strict=True):
        kind = result.config.controller.kind
        ax = axes[1] if kind.startswith("ilc_") else axes[0]
        errors = result.noise_free_error_history if noisy else result.error_history
        ax.semilogy(
            np.arange(1, len(errors) + 1), errors, "o-", ms=2.5, lw=1.2, label=r["controller"]
        )
    what = "noise-free max |e| [m]" if noisy else "max |e| [m]"
    axes[0].set(
        title="MPC, and MPC + ILC", xlabel="trial (1 = the first)", ylabel=what, xscale="log"
    )
    axes[1].set(
        title="open-loop ILC (from direct collocation)",
        xlabel="trial (1 = the first)",
        xscale="log",
    )
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"error per trial: {title}")
    fig.tight_layout()
    return fig


def disturbance_noise_tradeoff() -> tuple[str, dict]:
    """Offset-free MPC's circle error for W_d (disturbance_noise) against the velocity
    gain of the plant (the paper's 0.8 among others): one trial each, plain MPC beside."""
    gains, levels = (0.3, 0.5, 0.8, 1.5, 2.0, 3.0), (1e-3, 1e-2, 1e-1)
    numbers: dict = {}
    lines = [
        "| velocity gain | " + " | ".join(f"W_d = {w:g}" for w in levels) + " | plain MPC |",
        "|---" * (len(levels) + 2) + "|",
    ]
    for gain in gains:
        A = f"plant.A=[[0,{gain},0,0],[0,0,0,0],[0,0,0,{gain}],[0,0,0,0]]"
        cells = [
            run("mpc_offset_free", (A, f"controller.disturbance_noise={w}")).error_history[0]
            for w in levels
        ]
        plain = run("mpc", (A, "controller.iterations=1")).error_history[0]
        numbers[str(gain)] = {
            "offset_free": dict(zip(map(str, levels), cells, strict=True)),
            "mpc": plain,
        }
        lines.append(f"| {gain:g} | " + " | ".join(cell(c) for c in [*cells, plain]) + " |")
    return "\n".join(lines) + "\n", numbers


def main() -> None:
    numbers, markdown = {}, []
    for setup, extra, title in (
        ("paper", (), "the paper's setup"),
        ("disturbed", DISTURBED, "noisy and disturbed"),
    ):
        results = [run(name, overrides + extra) for name, overrides in ROWS]
        rows = [row(r, name, o) for r, (name, o) in zip(results, ROWS, strict=True)]
        numbers[setup] = rows
        markdown.append(f"### {title}\n\n{table(rows, noisy=bool(extra))}")
        plot(results, rows, title, noisy=bool(extra)).savefig(
            OUT / f"mpc_copes_{setup}.png", dpi=110
        )
    tradeoff, numbers["disturbance_noise"] = disturbance_noise_tradeoff()
    markdown.append(f"### offset-free MPC: W_d against the velocity gain\n\n{tradeoff}")
    markdown.append(
        "Disturbed setup: every config with\n\n```\n"
        + " ".join(f"--set {o}" for o in DISTURBED)
        + "\n```\n"
    )
    (OUT / "mpc_copes.md").write_text("\n".join(markdown))
    (OUT / "mpc_copes.json").write_text(json.dumps(numbers, indent=1) + "\n")
    print("\n".join(markdown))


if __name__ == "__main__":
    main()
