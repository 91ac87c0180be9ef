"""`learn step` latency (issue 20, item 5): the whole process, as a machine's software waits
for it between two trials, beside the update alone, at N = 10,000 (dt = 1 ms, 10 s).

    python benchmarks/bench_session.py [--repeats 5]

Each repeat steps a fresh copy of one session (the same step every time) in a subprocess
(``python -m ilctrack learn step``, no step server), timed from start to exit (wall) and by
the CPU time the child used; ``python -c "import numpy, scipy.linalg"`` is the floor any cold
step pays. The served step is the same command with ``ilctrack learn serve`` running on the
session: the client process's wall and CPU time, over successive trials of one session.
The update alone is the trial loop told the same measurement, in this process, warm. Called by
``benchmarks/bench.py`` (``make bench``) into bench.json and bench.md.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent


def _machine():
    spec = importlib.util.spec_from_file_location("machine", ROOT / "examples/simulated_machine.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _timed(command: list[str], *, cold: bool = True) -> tuple[float, float]:
    """Wall and child CPU seconds of one subprocess run (``cold``: with no step server,
    ``ILCTRACK_NO_SERVE=1``)."""
    env = dict(os.environ)
    env.pop("ILCTRACK_NO_SERVE", None)
    if cold:
        env["ILCTRACK_NO_SERVE"] = "1"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise RuntimeError(f"{command}: {done.stderr.strip()}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _stats(samples: list[float]) -> dict:
    return {"median": statistics.median(samples), "best": min(samples), "samples": samples}


def _served_steps(machine, config: Path, folder: Path, repeats: int) -> tuple[list, list, list]:
    """Wall and CPU of the client process of ``repeats`` successive served steps of the
    session in ``folder``, with ``learn serve`` running on it (started and stopped here), and
    the CPU of the server's process that ran each step (from its log)."""
    log = folder.parent / "serve.log"
    with open(log, "w") as handle:
        server = subprocess.Popen(
            [sys.executable, "-m", "ilctrack", "learn", "serve", str(folder)],
            stdout=handle,
            stderr=subprocess.STDOUT,
        )
        try:
            end = time.monotonic() + 300
            while not (folder / ".serve.sock").exists():
                if server.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"learn serve did not start: {log.read_text()}")
                time.sleep(0.05)
            time.sleep(0.2)  # listening once the socket is bound; a moment for listen()
            walls, cpus = [], []
            for k in range(repeats + 1):
                pending = json.loads((folder / "session.json").read_text())["pending"]["file"]
                measured = folder.parent / f"served-{k}.csv"
                machine.answer(config, folder / pending, measured)
                wall, cpu = _timed(
                    [sys.executable, "-m", "ilctrack", "learn", "step", str(folder)]
                    + ["--measured", str(measured), "-q"],
                    cold=False,
                )
                if k:  # the first step after the start pays for the server's first fork
                    walls.append(wall)
                    cpus.append(cpu)
        finally:
            server.send_signal(signal.SIGTERM)  # it waits for its steps, and says their CPU
            server.wait(timeout=60)
    steps_cpu = [
        float(line.rsplit(", ", 1)[1].split()[0])
        for line in log.read_text().splitlines()
        if line.startswith("learn serve: step done:")
    ][1:]
    return walls, cpus, steps_cpu


def bench_learn_step(N: int = 10_000, repeats: int = 5) -> dict:
    from ilctrack.config.load import load_config
    from ilctrack.sessions import portable, session

    machine = _machine()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = yaml.safe_load((ROOT / "configs/ilc_qp.yaml").read_text())
        # many trials: the served steps go on trial after trial
        data.update(dt=10.0 / N, duration=10.0, input_limits=None)
        data["controller"].update(init="zeros", tolerance=1e-12, max_iterations=100)
        data.pop("collocation", None)
        config = tmp / "machine.yaml"
        config.write_text(yaml.safe_dump(data))
        cfg = load_config(config)
        issued, _ = portable.start(cfg, tmp / "s")
        machine.answer(config, issued.path, tmp / "m0.csv")
        session.step(tmp / "s", tmp / "m0.csv")  # a second step: a state with history
        machine.answer(config, tmp / "s" / "input-001.csv", tmp / "m1.csv")
        shutil.copytree(tmp / "s", tmp / "served" / "s")
        command = [sys.executable, "-m", "ilctrack", "learn", "step"]
        walls, cpus = [], []
        for k in range(repeats):
            shutil.copytree(tmp / "s", tmp / f"copy-{k}")
            wall, cpu = _timed(
                [*command, str(tmp / f"copy-{k}"), "--measured", str(tmp / "m1.csv"), "-q"]
            )
            walls.append(wall)
            cpus.append(cpu)
        served_walls, served_cpus, step_cpus = _served_steps(
            machine, config, tmp / "served" / "s", repeats
        )
        bare = [_timed([sys.executable, "-c", "pass"]) for _ in range(repeats)]
        floor = [
            _timed([sys.executable, "-c", "import numpy, scipy.linalg"]) for _ in range(repeats)
        ]
        # the update alone: the trial loop told the same measurement (the law's update, its
        # checks and the next plan), in this process, warm; the restore is not timed
        from ilctrack.sessions.exchange import read_answer

        meta = json.loads((tmp / "s" / "session.json").read_text())
        pending = meta["pending"]
        y = read_answer(tmp / "m1.csv", cfg, pending["file"], pending["sha256"]).y
        updates = []
        for _ in range(max(repeats, 5) + 1):
            _, loop = session._restore_loop(tmp / "s", cfg, meta)
            t0 = time.perf_counter()
            loop.tell({pending["key"]: y})
            updates.append(time.perf_counter() - t0)
        updates = updates[1:]  # the first call warms caches
    step = statistics.median(walls)
    served = statistics.median(served_walls)
    update = statistics.median(updates)
    return {
        "N": N,
        "law": "ilc_qp",
        "step_wall_s": _stats(walls),
        "step_cpu_s": _stats(cpus),
        "served_wall_s": _stats(served_walls),
        "served_client_cpu_s": _stats(served_cpus),
        "served_step_process_cpu_s": _stats(step_cpus),  # the server's forked process
        "served_total_cpu_s": _stats([a + b for a, b in zip(served_cpus, step_cpus, strict=True)]),
        "python_bare_wall_s": statistics.median(b[0] for b in bare),
        "python_floor_wall_s": statistics.median(f[0] for f in floor),
        "python_floor_cpu_s": statistics.median(f[1] for f in floor),
        "update_s": {"median": update, "best": min(updates)},
        "ratio_step_over_update": step / update,
        "ratio_served_over_update": served / update,
        "ratio_cold_over_served": step / served,
        "target_step_s": 0.3,
        "target_met_served": served < 0.3,
        "target_met_cold": step < 0.3,
        # a served step is one chain (client, then the step's process, then the client): on
        # an idle machine its wall time is its CPU time in all
        "target_met_served_cpu": statistics.median(
            a + b for a, b in zip(served_cpus, step_cpus, strict=True)
        )
        < 0.3,
        "load": {"before": list(load_before), "after": list(os.getloadavg())},
    }


def markdown(result: dict) -> str:
    s, c = result["step_wall_s"], result["step_cpu_s"]
    v, vc = result["served_wall_s"], result["served_client_cpu_s"]
    vs, vt = result["served_step_process_cpu_s"], result["served_total_cpu_s"]
    met = "met" if result["target_met_served"] else "NOT met"
    load = result["load"]
    return "\n".join(
        [
            f"### `learn step` at N = {result['N']:,} ({result['law']})",
            "",
            "| | median | best |",
            "|---|---|---|",
            f"| cold step (whole process), wall | {s['median']:.3f} s | {s['best']:.3f} s |",
            f"| cold step (whole process), CPU | {c['median']:.3f} s | {c['best']:.3f} s |",
            f"| served step (`learn serve` running), client wall | {v['median']:.3f} s | "
            f"{v['best']:.3f} s |",
            f"| served step, client CPU | {vc['median']:.3f} s | {vc['best']:.3f} s |",
            f"| served step, CPU of the server's step process | {vs['median']:.3f} s | "
            f"{vs['best']:.3f} s |",
            f"| served step, CPU in all (client + step process) | {vt['median']:.3f} s | "
            f"{vt['best']:.3f} s |",
            f"| `python -c pass`, wall | {result['python_bare_wall_s']:.3f} s | |",
            f"| `python -c 'import numpy, scipy.linalg'`, wall / CPU | "
            f"{result['python_floor_wall_s']:.3f} s | {result['python_floor_cpu_s']:.3f} s |",
            f"| the update alone | {result['update_s']['median'] * 1e3:.1f} ms | "
            f"{result['update_s']['best'] * 1e3:.1f} ms |",
            "",
            f"cold / served: {result['ratio_cold_over_served']:.1f}x wall, "
            f"{c['median'] / vt['median']:.1f}x CPU; cold step / update: "
            f"{result['ratio_step_over_update']:.0f}x; served step / update: "
            f"{result['ratio_served_over_update']:.0f}x. Target, the whole step under "
            f"{result['target_step_s']} s: {met} served (cold: "
            f"{'met' if result['target_met_cold'] else 'not met'}); the served step's CPU in "
            f"all under it: {'met' if result['target_met_served_cpu'] else 'NOT met'}. "
            "Load average "
            f"{load['before'][0]:.1f} before, {load['after'][0]:.1f} after.",
        ]
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--N", type=int, default=10_000)
    args = parser.parse_args()
    result = bench_learn_step(args.N, args.repeats)
    print(json.dumps(result, indent=2))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
