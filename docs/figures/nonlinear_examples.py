"""The figures and numbers of docs/nonlinear.md's "Worked examples": the two-link arm
(ILC-QP, norm-optimal ILC, model-free ILC) and the unicycle on the paper's circle
(ILC-QP, norm-optimal ILC), written to docs/figures/nonlinear_arm.png,
nonlinear_vehicle.png and nonlinear_examples.json.

    .venv/bin/python docs/figures/nonlinear_examples.py    # from the repository root

tests/test_nonlinear_examples.py holds the same runs to these numbers.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import ilctrack  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "figures"
ARM = ("arm_ilc_qp", "arm_ilc_norm_optimal", "arm_ilc_mf")
VEHICLE = ("vehicle_ilc_qp", "vehicle_ilc_norm_optimal")


def run(name: str):
    return ilctrack.run(ilctrack.load_config(ROOT / "configs" / f"{name}.yaml"))


def summary(result) -> dict:
    return {
        "status": result.status.value,
        "iterations": result.iterations,
        "plant_trials": result.plant_trials,
        "error_history": [float(e) for e in result.error_history],
    }


def arm_figure(results: dict) -> None:
    qp = results["arm_ilc_qp"]
    t = qp.t_y
    fig, (path, errors) = plt.subplots(1, 2, figsize=(9, 3.4), dpi=90)
    for j, joint in enumerate(("shoulder", "elbow")):
        path.plot(t, qp.reference[:, j], "k", lw=1, label=f"{joint} reference" if j == 0 else None)
        path.plot(t, qp.outputs[0][:, j], ":", color=f"C{j}", label=f"{joint}, trial 0")
        path.plot(
            t, qp.outputs[-1][:, j], color=f"C{j}", label=f"{joint}, trial {len(qp.outputs) - 1}"
        )
    path.set(xlabel="t (s)", ylabel="joint angle (rad)", title="Arm under ILC-QP")
    path.legend(fontsize=7)
    for name, result in results.items():
        errors.semilogy(result.error_history, marker=".", label=name.removeprefix("arm_"))
    errors.axhline(1e-3, color="k", lw=0.5, ls="--")
    errors.set(
        xlabel="iteration (ILC-MF: 2 plant trials each)",
        ylabel="max |e| (rad)",
        xlim=(-1, 40),
        title="Error per iteration",
    )
    errors.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(OUT / "nonlinear_arm.png")
    plt.close(fig)


def vehicle_figure(results: dict) -> None:
    qp = results["vehicle_ilc_qp"]
    fig, (path, errors) = plt.subplots(1, 2, figsize=(8, 3.6), dpi=90)
    path.plot(*qp.reference.T, "k", lw=1, label="reference (paper eq. 1-3)")
    path.plot(*qp.outputs[0].T, ":", label="trial 0 (collocation plan)")
    path.plot(*qp.outputs[-1].T, label=f"trial {len(qp.outputs) - 1}")
    path.set(xlabel="x (m)", ylabel="y (m)", aspect="equal", title="Vehicle under ILC-QP")
    path.legend(fontsize=7)
    for name, result in results.items():
        errors.semilogy(result.error_history, marker=".", label=name.removeprefix("vehicle_"))
    errors.axhline(1e-3, color="k", lw=0.5, ls="--")
    errors.set(xlabel="iteration", ylabel="max |e| (m)", title="Error per iteration")
    errors.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(OUT / "nonlinear_vehicle.png")
    plt.close(fig)


def main() -> None:
    arm = {name: run(name) for name in ARM}
    vehicle = {name: run(name) for name in VEHICLE}
    arm_figure(arm)
    vehicle_figure(vehicle)
    numbers = {name: summary(result) for name, result in {**arm, **vehicle}.items()}
    (OUT / "nonlinear_examples.json").write_text(json.dumps(numbers, indent=1) + "\n")


if __name__ == "__main__":
    main()
