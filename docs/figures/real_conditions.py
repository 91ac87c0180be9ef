"""The figures of README's "Learning under real conditions" section, and the numbers they
show (printed, and written to docs/figures/real_conditions.json).

    .venv/bin/python docs/figures/real_conditions.py    # from the repository root
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ilctrack.config.load import apply_override, load_config, validate  # noqa: E402
from ilctrack.experiment.runner import run_experiment  # noqa: E402
from ilctrack.results.metrics import Metrics  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "figures"


def run(name: str, *overrides: str):
    data = load_config(ROOT / "configs" / f"{name}.yaml").model_dump(mode="json")
    for override in overrides:
        apply_override(data, override)
    return run_experiment(validate(data, name))


def constrained(numbers: dict) -> None:
    qp, con = run("constrained_qp"), run("constrained")
    smooth = run("constrained", "controller.S=0.001")
    fig, (ax_u, ax_e) = plt.subplots(1, 2, figsize=(11, 4))
    for result, style, name in (
        (qp, "-", "ILC-QP (ignores the limit)"),
        (con, "-", "ILC-C (S = 0)"),
        (smooth, "-", "ILC-C (S = 1e-3)"),
    ):
        ax_u.plot(result.t_u, result.inputs[-1, :, 0], style, label=f"{name}, a_x")
        ax_e.semilogy(result.error_history, "o-", label=name)
    for level in (-0.9, 0.9):
        ax_u.axhline(level, color="k", ls="--", lw=1)
    ax_u.set(xlabel="t [s]", ylabel="a_x [m/s^2], last trial", title="input against its limit")
    ax_e.axhline(con.error_history[-1], color="gray", ls=":", label="the limit's best (S = 0)")
    ax_e.set(xlabel="trial", ylabel="max |e| [m]", title="error per trial")
    ax_u.legend(fontsize=8)
    ax_e.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "constrained_inputs.png", dpi=110)
    numbers["constrained"] = {
        name: {
            "max_abs_input": Metrics.of(r).max_abs_input,
            "limit_violation": Metrics.of(r).limit_violation,
            "final_error": r.error_history[-1],
            "status": r.status.value,
        }
        for name, r in (("ilc_qp", qp), ("ilc_constrained", con), ("ilc_constrained_S", smooth))
    }


def settle(history: np.ndarray, floor: float) -> int:
    """First trial whose error is below 2 x the floor."""
    return int(np.argmax(history < 2 * floor))


def qfilter(numbers: dict) -> None:
    cutoffs = [1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 20.0]
    rows = []
    for cutoff in [None, *cutoffs]:
        if cutoff is None:
            result = run("servo_noisy")
        else:
            result = run("servo_noisy_filtered", f"controller.q_filter.cutoff_hz={cutoff}")
        m = Metrics.of(result)
        clean = np.array(m.noise_free_error_history)
        rows.append(
            {
                "cutoff_hz": cutoff,
                "floor": m.error_floor.mean,
                "floor_std": m.error_floor.std,
                "noise_free_floor": m.noise_free_error_floor.mean,
                "trials_to_floor": settle(clean, m.noise_free_error_floor.mean),
            }
        )
    plain, filtered = rows[0], rows[1:]
    fig, (ax_f, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
    x = [r["cutoff_hz"] for r in filtered]
    ax_f.semilogy(x, [r["noise_free_floor"] for r in filtered], "o-", label="noise-free error")
    ax_f.semilogy(x, [r["floor"] for r in filtered], "s-", label="measured error")
    ax_f.axhline(plain["noise_free_floor"], color="C0", ls=":", label="no filter, noise-free")
    ax_f.axhline(plain["floor"], color="C1", ls=":", label="no filter, measured")
    ax_f.set(xscale="log", xlabel="Q-filter cutoff [Hz]", ylabel="error floor, max |e| [m]")
    ax_f.set_title("floor (mean of the last 10 trials)")
    ax_f.legend(fontsize=8)
    ax_s.plot(x, [r["trials_to_floor"] for r in filtered], "o-")
    ax_s.axhline(plain["trials_to_floor"], color="gray", ls=":", label="no filter")
    ax_s.set(xscale="log", xlabel="Q-filter cutoff [Hz]", ylabel="first trial below 2 x floor")
    ax_s.set_title("convergence speed")
    ax_s.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "qfilter_tradeoff.png", dpi=110)
    numbers["q_filter"] = rows


def model_free(numbers: dict) -> None:
    alpha = 0.0036  # 1.9 / ||G_actual||^2 on the paper's setup
    runs = {
        "bb": run("ilc_mf"),
        "bb_safeguarded": run("ilc_mf_safeguarded"),
        "fixed": run("ilc_mf_fixed", f"controller.initial_step={alpha}"),
    }
    fig, (ax2, axi) = plt.subplots(1, 2, figsize=(11, 4))
    numbers["model_free"] = {}
    for name, result in runs.items():
        per_update = (result.plant_trials - 1) / max(len(result.error_history) - 1, 1)
        trials = 1 + per_update * np.arange(len(result.error_history))
        norms = [np.linalg.norm(result.reference - y) for y in result.outputs]
        ax2.semilogy(trials, norms, label=name)
        axi.semilogy(trials, result.error_history, label=name)
        numbers["model_free"][name] = {
            "status": result.status.value,
            "updates": len(result.error_history) - 1,
            "plant_trials": result.plant_trials,
            "max_inf_over_first": max(result.error_history) / result.error_history[0],
            "max_2_over_first": max(norms) / norms[0],
            "final_error": result.error_history[-1],
        }
    for ax, what in ((ax2, "||e||_2"), (axi, "max |e|")):
        ax.axhline((norms if what == "||e||_2" else result.error_history)[0], color="k", lw=0.5)
        ax.set(xlabel="plant trials", ylabel=what)
        ax.legend(fontsize=8)
    ax2.set_title("model-free ILC, error by plant trial")
    fig.tight_layout()
    fig.savefig(OUT / "mf_steps.png", dpi=110)


def main() -> None:
    numbers: dict = {}
    constrained(numbers)
    qfilter(numbers)
    model_free(numbers)
    (OUT / "real_conditions.json").write_text(json.dumps(numbers, indent=2) + "\n")
    print(json.dumps(numbers, indent=2))


if __name__ == "__main__":
    main()
