"""A stand-in for a real machine in a learning session (``ilctrack learn``): it reads an
input CSV that ilctrack issued, runs it on a simulated plant, and writes the measured CSV.

It uses numpy and scipy only, not ilctrack: it plays the part of the machine's own software.

    python examples/simulated_machine.py PLANT.yaml ISSUED.csv MEASURED.csv [--noise SIGMA]

PLANT.yaml holds ``dt``, ``plant: {A, B, C}`` (continuous time, zero-order hold) and
optionally ``x0`` and ``signals.outputs`` (names; default y0, y1, ...). An ilctrack config
works as it is.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.linalg
import yaml


def discretize(A, B, dt):
    n, m = B.shape
    block = scipy.linalg.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * dt)
    return block[:n, :n], block[:n, n:]


def answer(plant: Path, issued: Path, measured: Path, noise: float = 0.0, seed: int = 0) -> None:
    """Run the input in ``issued`` on the plant described in ``plant``; write ``measured``."""
    args = argparse.Namespace(plant=plant, issued=issued, measured=measured, noise=noise, seed=seed)
    spec = yaml.safe_load(args.plant.read_text())
    A, B, C = (np.asarray(spec["plant"][k], dtype=float) for k in "ABC")
    Ad, Bd = discretize(A, B, float(spec["dt"]))
    x = np.asarray(spec.get("x0") or np.zeros(len(A)), dtype=float)

    lines = args.issued.read_text().splitlines()
    first = lines[0]  # "# ilctrack issued: input-003.csv sha256=..."
    name, digest = first.split("issued:")[1].split()
    t = []
    outputs = []
    for line in lines[2:]:
        values = [float(v) for v in line.split(",")]
        t.append(values[0])
        x = Ad @ x + Bd @ np.asarray(values[1:])
        outputs.append(C @ x)
    y = np.array(outputs)
    if args.noise:
        y = y + np.random.default_rng(args.seed).normal(scale=args.noise, size=y.shape)
    dt = float(spec["dt"])
    given = (spec.get("signals") or {}).get("outputs")
    names = [s["name"] for s in given] if given else [f"y{i}" for i in range(y.shape[1])]
    rows = [f"# ilctrack answers: {name} {digest}", ",".join(["t", *names])]
    rows += [
        ",".join(repr(float(v)) for v in (t_k + dt, *y_k)) for t_k, y_k in zip(t, y, strict=True)
    ]
    args.measured.write_text("\n".join(rows) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("plant", type=Path)
    parser.add_argument("issued", type=Path)
    parser.add_argument("measured", type=Path)
    parser.add_argument("--noise", type=float, default=0.0, help="sigma of output noise")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    answer(args.plant, args.issued, args.measured, args.noise, args.seed)


if __name__ == "__main__":
    main()
