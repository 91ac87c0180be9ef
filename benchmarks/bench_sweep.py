"""Sweep throughput: points per second on a local Dask cluster of 1 and of 2 workers.

Each point is an ILC-PD run of the paper's setup (configs/ilc_pd.yaml's law, 500 trials
that do not reach the tolerance, so every point does the same work: about a second).
The cluster is started and warmed (ilctrack imported on every worker) before the clock
starts, so the figure is the sweep's own throughput through ``run_sweep``, storing and
tabulating included, not the seconds a cluster takes to start.

    python benchmarks/bench_sweep.py --out results/bench_sweep.json [--points 24]
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

import yaml

from ilctrack.paper.configs import paper_config
from ilctrack.sweeps.spec import parse_sweep
from ilctrack.sweeps.run import run_sweep


def _sweep(folder: Path, points: int):
    data = paper_config("ilc_qp")
    data["controller"] = {
        "kind": "ilc_pd",
        "init": "dc",
        "kp": 0.0,
        "kd": 5.0,
        "max_iterations": 500,
        "tolerance": 1e-6,  # never reached: every point runs all 500 trials
        "norm": "inf",
    }
    base = folder / "base.yaml"
    base.write_text(yaml.safe_dump(data))
    text = (
        f"base: {base}\naxes:\n  plant.A.0.1: {{linspace: [1.5, 2.0, {points}]}}\n"
        "  plant.A.2.3: {same_as: plant.A.0.1}\n"
    )
    return parse_sweep(text, "bench_sweep")


def _throughput(workers: int, points: int) -> dict:
    from distributed import Client, LocalCluster

    with tempfile.TemporaryDirectory() as tmp:
        sweep = _sweep(Path(tmp), points)
        with (
            LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                host="127.0.0.1",
                dashboard_address="127.0.0.1:0",  # its HTTP server: loopback, any free port
                silence_logs=logging.CRITICAL,
            ) as cluster,
            Client(cluster) as client,
        ):
            # warm-up: the imports of a point (numpy, scipy, cvxpy, ilctrack) on every worker
            for module in ("ilctrack.experiment.runner", "ilctrack.criterion.contraction", "ilctrack.sweeps.spec"):
                client.run(importlib.import_module, module)
            start = time.perf_counter()
            outcome = run_sweep(
                sweep, Path(tmp) / "sweep", scheduler=cluster.scheduler_address, figures=False
            )
            elapsed = time.perf_counter() - start
    assert outcome.computed == points, outcome.statuses
    return {
        "workers": workers,
        "points": points,
        "seconds": round(elapsed, 3),
        "points_per_s": round(points / elapsed, 4),
        # the points' own wall time over workers x elapsed: 1 when the workers never wait
        # for the sweep (scheduling, storing, tabulating); what is left is the machine
        "worker_busy_fraction": round(
            sum(row["wall_time_s"] for row in outcome.rows) / (workers * elapsed), 3
        ),
        "statuses": outcome.statuses,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_sweep.json"))
    parser.add_argument("--points", type=int, default=24)
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    runs = [_throughput(workers, args.points) for workers in (1, 2)]
    report = {
        "what": "sweep points per second, local Dask cluster (ILC-PD points of ~1 s each)",
        "cores": os.cpu_count(),
        # other work on the machine: a 2-over-1 speed-up needs two idle cores
        "load_average_before": round(load_before, 2),
        "load_average_after": round(os.getloadavg()[0], 2),
        "machine": platform.machine(),
        "runs": runs,
        "speedup_2_over_1": round(runs[1]["points_per_s"] / runs[0]["points_per_s"], 3),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for run in runs:
        print(
            f"sweep, {run['workers']} worker(s): {run['points_per_s']:.3f} points/s "
            f"({run['points']} points in {run['seconds']:.1f} s; workers busy "
            f"{run['worker_busy_fraction']:.0%} of the time)"
        )
    print(
        f"speed-up 2 over 1 worker: {report['speedup_2_over_1']:.2f}x (load average "
        f"{load_before:.1f} before); written: {args.out}"
    )


if __name__ == "__main__":
    main()
