"""Sweep throughput on a local Dask cluster of 1 and of 2 workers, two ways.

Each point is an ILC-PD run of the paper's setup (configs/ilc_pd.yaml's law, ``--trials``
trials that do not reach the tolerance, so every point does the same work: with the
default 50, about 0.1 s on an idle core, the point size of issue 21 item 5).

- ``warm``: the cluster is started and warmed (ilctrack imported on every worker) before
  the clock starts: the sweep's own throughput through ``run_sweep``, storing and
  tabulating included, not the seconds a cluster takes to start.
- ``command``: the whole ``ilctrack sweep`` process, as a user waits for it: the program's
  start, validation, the cluster's start and close, the table and the figures.

Both on ``--points`` grids (default 40 and 200). The speed-up of 2 workers over 1 needs
two idle cores: the load average before and after each is recorded, and a figure
measured under load says little.

    python benchmarks/bench_sweep.py --out results/bench_sweep.json [--points 40 200]
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from ilctrack.paper.configs import paper_config
from ilctrack.sweeps.run import run_sweep
from ilctrack.sweeps.spec import parse_sweep


def _sweep_text(folder: Path, points: int, trials: int) -> str:
    data = paper_config("ilc_qp")
    data["controller"] = {
        "kind": "ilc_pd",
        "init": "dc",
        "kp": 0.0,
        "kd": 5.0,
        "max_iterations": trials,
        "tolerance": 1e-6,  # never reached: every point runs all its trials
        "norm": "inf",
    }
    base = folder / "base.yaml"
    base.write_text(yaml.safe_dump(data))
    return (
        f"base: {base}\nname: bench\naxes:\n  plant.A.0.1: {{linspace: [1.5, 2.0, {points}]}}\n"
        "  plant.A.2.3: {same_as: plant.A.0.1}\n"
    )


def _command(workers: int, points: int, trials: int) -> dict:
    """The whole `ilctrack sweep` process, cold, on a new local cluster."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sweep.yaml"
        path.write_text(_sweep_text(Path(tmp), points, trials))
        ilctrack = Path(sys.executable).parent / "ilctrack"
        load = os.getloadavg()[0]
        start = time.perf_counter()
        done = subprocess.run(
            [str(ilctrack), "sweep", str(path), "--workers", str(workers), "--json"]
            + ["--results-dir", str(Path(tmp) / "res")],
            capture_output=True,
            text=True,
            check=True,
        )
        elapsed = time.perf_counter() - start
    report = json.loads(done.stdout)
    assert report["computed"] == points, report
    return {
        "workers": workers,
        "points": points,
        "seconds": round(elapsed, 3),
        "points_per_s": round(points / elapsed, 4),
        "load_average_before": round(load, 2),
    }


def _throughput(workers: int, points: int, trials: int) -> dict:
    from distributed import Client, LocalCluster

    with tempfile.TemporaryDirectory() as tmp:
        sweep = parse_sweep(_sweep_text(Path(tmp), points, trials), "bench_sweep")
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
            for module in (
                "ilctrack.experiment.runner",
                "ilctrack.criterion.contraction",
                "ilctrack.sweeps.spec",
            ):
                client.run(importlib.import_module, module)
            cpu_before = client.run(time.process_time)  # each worker process's CPU seconds
            client_cpu = time.process_time()
            start = time.perf_counter()
            outcome = run_sweep(
                sweep, Path(tmp) / "sweep", scheduler=cluster.scheduler_address, figures=False
            )
            elapsed = time.perf_counter() - start
            client_cpu = time.process_time() - client_cpu
            cpu_after = client.run(time.process_time)
    assert outcome.computed == points, outcome.statuses
    worker_cpu = sorted(cpu_after[w] - cpu_before[w] for w in cpu_before)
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
        # CPU seconds, which the machine's load changes little (wall seconds it multiplies):
        # the workers' (the points, their tasks' overhead) and the client's (scheduling,
        # storing rows, the table)
        "worker_cpu_s": [round(c, 3) for c in worker_cpu],
        "cpu_per_point_s": round(sum(worker_cpu) / points, 4),
        "client_cpu_s": round(client_cpu, 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_sweep.json"))
    parser.add_argument("--points", type=int, nargs="+", default=[40, 200])
    parser.add_argument("--trials", type=int, default=50)
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    report: dict = {
        "what": f"sweep points per second, local Dask cluster (ILC-PD points of {args.trials}"
        " trials each)",
        "cores": os.cpu_count(),
        # other work on the machine: a 2-over-1 speed-up needs two idle cores
        "load_average_before": round(load_before, 2),
        "machine": platform.machine(),
        "grids": [],
    }
    for points in args.points:
        warm = [_throughput(workers, points, args.trials) for workers in (1, 2)]
        command = [_command(workers, points, args.trials) for workers in (1, 2)]
        report["grids"].append(
            {
                "points": points,
                "warm": warm,
                "command": command,
                "speedup_2_over_1_warm": round(
                    warm[1]["points_per_s"] / warm[0]["points_per_s"], 3
                ),
                "speedup_2_over_1_command": round(
                    command[1]["points_per_s"] / command[0]["points_per_s"], 3
                ),
                # on two idle cores the sweep takes the busier worker's CPU seconds: the
                # speed-up the work and its split allow, whatever the load now
                "speedup_2_over_1_cpu_bound": round(
                    sum(warm[0]["worker_cpu_s"]) / max(warm[1]["worker_cpu_s"]), 3
                ),
            }
        )
    report["load_average_after"] = round(os.getloadavg()[0], 2)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for grid in report["grids"]:
        one, two = grid["warm"]
        print(
            f"{grid['points']} points, CPU: {one['cpu_per_point_s'] * 1e3:.0f} ms a point, "
            f"workers {one['worker_cpu_s']} s (1) and {two['worker_cpu_s']} s (2): "
            f"{grid['speedup_2_over_1_cpu_bound']:.2f}x on two idle cores"
        )
        for kind in ("warm", "command"):
            one, two = grid[kind]
            print(
                f"{grid['points']} points, {kind}: 1 worker {one['seconds']:.1f} s, "
                f"2 workers {two['seconds']:.1f} s: {grid[f'speedup_2_over_1_{kind}']:.2f}x"
            )
    print(
        f"load average {load_before:.1f} before, {report['load_average_after']:.1f} after "
        f"({report['cores']} cores); written: {args.out}"
    )


if __name__ == "__main__":
    main()
