"""`learn step` latency (issue 20, item 5): the whole process, as a machine's software waits
for it between two trials, beside the update alone, at N = 10,000 (dt = 1 ms, 10 s).

    python benchmarks/bench_session.py [--repeats 5]

Each repeat steps a fresh copy of one session (the same step every time) in a subprocess
(``python -m ilctrack learn step``), timed from start to exit (wall) and by the CPU time the
child used; ``python -c "import numpy, scipy.linalg"`` is the floor any Python step pays.
The update alone is the trial loop told the same measurement, in this process, warm. Called by
``benchmarks/bench.py`` (``make bench``) into bench.json and bench.md.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import resource
import shutil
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


def _timed(command: list[str]) -> tuple[float, float]:
    """Wall and child CPU seconds of one subprocess run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise RuntimeError(f"{command}: {done.stderr.strip()}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def bench_learn_step(N: int = 10_000, repeats: int = 5) -> dict:
    from ilctrack.config.load import load_config
    from ilctrack.sessions import portable, session

    machine = _machine()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = yaml.safe_load((ROOT / "configs/ilc_qp.yaml").read_text())
        data.update(dt=10.0 / N, duration=10.0, input_limits=None)
        data["controller"]["init"] = "zeros"
        data.pop("collocation", None)
        config = tmp / "machine.yaml"
        config.write_text(yaml.safe_dump(data))
        cfg = load_config(config)
        issued, _ = portable.start(cfg, tmp / "s")
        machine.answer(config, issued.path, tmp / "m0.csv")
        session.step(tmp / "s", tmp / "m0.csv")  # a second step: a state with history
        machine.answer(config, tmp / "s" / "input-001.csv", tmp / "m1.csv")
        command = [sys.executable, "-m", "ilctrack", "learn", "step"]
        walls, cpus = [], []
        for k in range(repeats):
            shutil.copytree(tmp / "s", tmp / f"copy-{k}")
            wall, cpu = _timed(
                [*command, str(tmp / f"copy-{k}"), "--measured", str(tmp / "m1.csv"), "-q"]
            )
            walls.append(wall)
            cpus.append(cpu)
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
    update = statistics.median(updates)
    return {
        "N": N,
        "law": "ilc_qp",
        "step_wall_s": {"median": step, "best": min(walls), "samples": walls},
        "step_cpu_s": {"median": statistics.median(cpus), "best": min(cpus), "samples": cpus},
        "python_floor_wall_s": statistics.median(f[0] for f in floor),
        "python_floor_cpu_s": statistics.median(f[1] for f in floor),
        "update_s": {"median": update, "best": min(updates)},
        "ratio_step_over_update": step / update,
        "target_step_s": 0.3,
    }


def markdown(result: dict) -> str:
    s, c = result["step_wall_s"], result["step_cpu_s"]
    return "\n".join(
        [
            f"### `learn step` at N = {result['N']:,} ({result['law']})",
            "",
            "| | median | best |",
            "|---|---|---|",
            f"| whole process, wall | {s['median']:.3f} s | {s['best']:.3f} s |",
            f"| whole process, CPU | {c['median']:.3f} s | {c['best']:.3f} s |",
            f"| `python -c 'import numpy, scipy.linalg'`, wall / CPU | "
            f"{result['python_floor_wall_s']:.3f} s | {result['python_floor_cpu_s']:.3f} s |",
            f"| the update alone | {result['update_s']['median'] * 1e3:.1f} ms | "
            f"{result['update_s']['best'] * 1e3:.1f} ms |",
            "",
            f"step / update: {result['ratio_step_over_update']:.0f}x (target: the whole step "
            f"under {result['target_step_s']} s)",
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
