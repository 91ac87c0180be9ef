"""Speed benchmarks for ilctrack: ``make bench`` (``benchmarks/bench.py --out FILE``).

What is measured, all on the paper's setup (``ilctrack.paper.configs``, N = 100 samples, dt = 0.1):

1. ``lifted``     -- ``DiscreteStateSpace.lifted(N)`` of the nominal model, N = 100, 400, 1000;
   ``simulate``   -- ``DiscreteStateSpace.simulate`` on seeded random inputs, N = 100 ... 100 000.
2. ``mpc_step``   -- one MPC step (the ``mpc`` controller's policy), as the mean over a full
   100-step closed loop on the plant, with the clarabel and the osqp backends; their time
   ratio and the largest difference between the two input sequences.
3. ``ilc_qp_update`` -- one ILC-QP update through cvxpy (``solver: clarabel``) and through the
   factorisation made once (``solver: direct``, the default), against the closed form
   ``numpy.linalg.solve(G_nominal, e)``, on the error after the direct-collocation trial;
   their time ratios and the largest differences between the ``du``.
4. ``lqr_gain``   -- building the ILC-LQR gain ``lqr_gain(G_nominal, Q, R)`` for N = 100.
5. ``run_experiment`` -- the wall time of ``run_experiment`` for each paper config.

How it is timed, and how to read it. The machine is shared and noisy, so every number is a
repeated measurement with ``time.perf_counter`` (see ``measure_many``). A function is first
called once outside the samples (``first_call_s`` records it: one-off costs such as cvxpy
compiling a problem land there) and once more to choose ``number``, the calls per batch, so
that a batch lasts at least ``min_batch_s``; then ``repeats`` batches are timed, and a sample
is a batch's time divided by ``number``. MPC loops, ``lqr_gain`` and whole experiments are
one call per sample, and experiments have no warm-up call (``first_call_s`` is null) and stop
repeating after a time budget. ``best`` (the minimum sample) is the least disturbed estimate
of the cost, ``median`` the typical one; a large ``med/best`` in the table means the machine
was busy during that row. Functions that are compared are measured interleaved (A, B, A, B,
...) so that load changes hit both, and every ratio is computed from timings of the same run
(``median / median`` and ``best / best``). Nothing here asserts on speed. Compare runs only
on the same machine and code: ``machine`` holds the versions, the BLAS thread settings
(multithreaded OpenBLAS can stall badly on a busy 2-CPU machine; ``OPENBLAS_NUM_THREADS=1
make bench`` shows by how much) and a digest of ilctrack's sources.
"""

from __future__ import annotations

import argparse
import gc
import hashlib
import importlib.metadata
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

import ilctrack

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_session  # noqa: E402  (benchmarks/bench_session.py: learn step latency)

from ilctrack.config.experiment import ExperimentConfig
from ilctrack.config.load import validate
from ilctrack.controllers import REGISTRY
from ilctrack.controllers.ilc_lqr import lqr_gain
from ilctrack.core.collocation import direct_collocation
from ilctrack.core.numerics import weight_matrix
from ilctrack.core.protocol import Trial
from ilctrack.core.signals import lift, unlift
from ilctrack.experiment.build import build_experiment
from ilctrack.experiment.plant import SimulatedPlant
from ilctrack.experiment.runner import RunResult, run_experiment
from ilctrack.paper.configs import paper_config


def build(cfg: ExperimentConfig):
    experiment = build_experiment(cfg)
    return experiment.problem, SimulatedPlant(experiment.plant_model, experiment.problem.x0)


def make_law(cfg: ExperimentConfig):
    problem, _ = build(cfg)
    return REGISTRY[cfg.controller.kind].build(cfg.controller, problem)


SEED = 0
EXPERIMENTS = ("mpc", "dc", "ilc_qp", "ilc_lqr", "ilc_mf")
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


# --------------------------------------------------------------------------- timing


@dataclass(frozen=True)
class Timing:
    """Seconds per call: ``repeats`` samples, each a batch of ``number`` calls / ``number``."""

    best_s: float
    median_s: float
    repeats: int
    number: int
    first_call_s: float | None
    samples_s: list[float]


def _batch(fn: Callable[[], Any], number: int) -> float:
    gc.collect()
    start = time.perf_counter()
    for _ in range(number):
        fn()
    return time.perf_counter() - start


def measure_many(
    fns: dict[str, Callable[[], Any]],
    repeats: int,
    min_batch_s: float = 0.05,
    warmup: bool = True,
    budget_s: float = math.inf,
) -> dict[str, Timing]:
    """Time each function, the repeats interleaved across the functions.

    With ``warmup`` each is first called once untimed, then once more to choose ``number``;
    without it (for slow functions) every sample is a single call. Once ``budget_s`` of
    timed calls have been spent, no further repeat is started (at least one is made).
    """
    first: dict[str, float | None] = dict.fromkeys(fns)
    number = dict.fromkeys(fns, 1)
    if warmup:
        for name, fn in fns.items():
            first[name] = _batch(fn, 1)
            per_call = max(_batch(fn, 1), 1e-9)
            number[name] = max(1, math.ceil(min_batch_s / per_call))
    samples: dict[str, list[float]] = {name: [] for name in fns}
    spent = 0.0
    for _ in range(repeats):
        for name, fn in fns.items():
            elapsed = _batch(fn, number[name])
            spent += elapsed
            samples[name].append(elapsed / number[name])
        if spent >= budget_s:
            break
    return {
        name: Timing(
            best_s=min(s),
            median_s=statistics.median(s),
            repeats=len(s),
            number=number[name],
            first_call_s=first[name],
            samples_s=s,
        )
        for name, s in samples.items()
    }


def measure(fn: Callable[[], Any], repeats: int, **options: Any) -> Timing:
    return measure_many({"fn": fn}, repeats, **options)["fn"]


def ratio(a: Timing, b: Timing) -> dict[str, float]:
    """``a / b`` from the medians and from the bests."""
    return {"median": a.median_s / b.median_s, "best": a.best_s / b.best_s}


# --------------------------------------------------------------------------- benchmarks


def paper(kind: str) -> ExperimentConfig:
    return validate(paper_config(kind), f"bench:{kind}")


def bench_models(repeats: int) -> dict[str, Any]:
    cfg = paper("ilc_qp")
    model = build(cfg)[0].nominal
    lifted = {}
    for N in (100, 400, 1000):
        timing = measure(lambda N=N: model.lifted(N), repeats)
        lifted[str(N)] = {"shape": list(model.lifted(N).shape), **asdict(timing)}
    rng = np.random.default_rng(SEED)
    x0 = np.zeros(model.nstates)
    simulate = {}
    for N in (100, 10_000, 100_000):
        u = rng.standard_normal((N, model.ninputs))
        timing = measure(lambda u=u: model.simulate(u, x0), repeats)
        simulate[str(N)] = {"per_sample_s": timing.median_s / N, **asdict(timing)}
    return {"lifted": lifted, "simulate": simulate}


def bench_mpc(repeats: int) -> dict[str, Any]:
    cfg = paper("mpc")
    problem, plant = build(cfg)
    N = problem.N
    inputs: dict[str, np.ndarray] = {}

    def closed_loop(solver: str) -> Callable[[], None]:
        variant = cfg.model_copy(
            update={
                "controller": cfg.controller.model_copy(
                    update={"solver": solver, "backend": "cvxpy"}
                )
            }
        )
        mpc = make_law(variant).start()[0]

        def run() -> None:
            u, _ = plant.run_closed_loop(mpc, N)
            inputs.setdefault(solver, u)  # the first (cold-started) loop

        return run

    # A sample is one closed loop of N steps; min_batch_s=0 keeps it to one loop per sample.
    timings = measure_many(
        {s: closed_loop(s) for s in ("clarabel", "osqp")}, repeats, min_batch_s=0.0
    )
    out: dict[str, Any] = {"steps_per_loop": N, "horizon": cfg.controller.horizon}
    for solver, timing in timings.items():
        out[solver] = {
            "step_best_ms": 1e3 * timing.best_s / N,
            "step_median_ms": 1e3 * timing.median_s / N,
            "closed_loop": asdict(timing),
        }
    out["ratio_osqp_over_clarabel"] = ratio(timings["osqp"], timings["clarabel"])
    out["max_abs_diff_u"] = float(np.max(np.abs(inputs["osqp"] - inputs["clarabel"])))
    return out


def bench_ilc_qp(repeats: int) -> dict[str, Any]:
    cfg = paper("ilc_qp")
    problem, plant = build(cfg)
    u, _ = direct_collocation(problem, problem.collocation)  # trial 0 of the paper's run
    y = plant.run(u)
    trial = Trial(u=u, y=y, e=problem.reference - y)
    G = problem.nominal_lifted
    m = problem.nominal.ninputs
    laws = {}
    for solver in ("clarabel", "direct"):
        variant = cfg.model_copy(
            update={"controller": cfg.controller.model_copy(update={"solver": solver})}
        )
        law = make_law(variant)
        laws[solver] = (law, law.start()[1])
    timings = measure_many(
        {
            "qp_law": lambda: laws["clarabel"][0].update(laws["clarabel"][1], trial, ()),
            "direct": lambda: laws["direct"][0].update(laws["direct"][1], trial, ()),
            "closed_form": lambda: np.linalg.solve(G, lift(trial.e)),
        },
        repeats,
    )
    du = {s: law.update(state, trial, ()).plan - u for s, (law, state) in laws.items()}
    du_closed = unlift(np.linalg.solve(G, lift(trial.e)), m)
    return {
        "G_shape": list(G.shape),
        "G_condition_number": float(np.linalg.cond(G)),
        "qp_law": asdict(timings["qp_law"]),
        "direct": asdict(timings["direct"]),
        "closed_form": asdict(timings["closed_form"]),
        "ratio_qp_over_closed_form": ratio(timings["qp_law"], timings["closed_form"]),
        "ratio_cvxpy_over_direct": ratio(timings["qp_law"], timings["direct"]),
        "max_abs_du": float(np.max(np.abs(du_closed))),
        "max_abs_diff_du": float(np.max(np.abs(du["clarabel"] - du_closed))),
        "max_abs_diff_du_direct": float(np.max(np.abs(du["direct"] - du_closed))),
    }


def bench_lqr_gain(repeats: int) -> dict[str, Any]:
    cfg = paper("ilc_lqr")
    problem, _ = build(cfg)
    model, N = problem.nominal, problem.N
    G = problem.nominal_lifted
    Q = weight_matrix(cfg.controller.Q, model.noutputs, N)
    R = weight_matrix(cfg.controller.R, model.ninputs, N)
    timing = measure(lambda: lqr_gain(G, Q, R), repeats, min_batch_s=0.0)
    return {"N": N, "G_shape": list(G.shape), **asdict(timing)}


# --------------------------------------------------------------------------- issue 12


def _variant(cfg: ExperimentConfig, **controller: Any) -> ExperimentConfig:
    return cfg.model_copy(update={"controller": cfg.controller.model_copy(update=controller)})


def _percentiles(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples)
    return {
        "median_us": float(np.median(a) * 1e6),
        "p90_us": float(np.percentile(a, 90) * 1e6),
        "p99_us": float(np.percentile(a, 99) * 1e6),
        "max_us": float(a.max() * 1e6),
        "steps": int(a.size),
    }


def _timed_closed_loop(policy, plant_model, x0, N: int) -> tuple[list[float], np.ndarray]:
    """One closed-loop trial as SimulatedPlant.run_closed_loop runs it, each step timed:
    the policy (solver call), the state update and the bookkeeping together."""
    policy.reset()
    A, B = plant_model.A, plant_model.B
    u = np.empty((N, plant_model.ninputs))
    states = np.empty((N, plant_model.nstates))
    x = np.asarray(x0, dtype=float).copy()
    times = []
    clock = time.perf_counter
    for k in range(N):
        t = clock()
        u[k] = policy(k, x)
        x = A @ x + B @ u[k]
        states[k] = x
        times.append(clock() - t)
    return times, u


def bench_mpc_backends(horizons=(10, 20, 40), loops: int = 3) -> dict[str, Any]:
    """MPC step times per backend and horizon on the paper's setup (limits +-5: inactive)
    and with limits +-1 (binding at times), measured side by side in this process."""
    out: dict[str, Any] = {}
    for limits in ((-5.0, 5.0), (-1.0, 1.0)):
        base = paper("mpc").model_copy(update={"input_limits": limits})
        for H in horizons:
            row: dict[str, Any] = {}
            runs = {}
            for backend in ("cvxpy", "condensed"):
                cfg = _variant(base, horizon=H, backend=backend)
                problem, plant = build(cfg)
                experiment = build_experiment(cfg)
                policy = make_law(cfg).start()[0]
                runs[backend] = (policy, experiment.plant_model, problem)
            samples = {b: [] for b in runs}
            inputs = {}
            for _ in range(loops):  # interleaved: load changes hit both
                for backend, (policy, model, problem) in runs.items():
                    times, u = _timed_closed_loop(policy, model, problem.x0, problem.N)
                    samples[backend] += times
                    inputs[backend] = u
            for backend in runs:
                row[backend] = _percentiles(samples[backend][problem.N :])  # first loop: warm-up
            row["ratio_cvxpy_over_condensed_median"] = (
                row["cvxpy"]["median_us"] / row["condensed"]["median_us"]
            )
            row["max_abs_diff_u"] = float(np.abs(inputs["cvxpy"] - inputs["condensed"]).max())
            policy = runs["condensed"][0]
            row["condensed_active_set_solves"] = int(policy.qp.active_set_solves)
            out[f"limits {limits[1]:g} H={H}"] = row
    # a whole 1,000-step closed-loop trial (dt = 0.01), condensed, as the plant runs it
    cfg = _variant(paper("mpc").model_copy(update={"dt": 0.01}), backend="condensed", iterations=1)
    problem, plant = build(cfg)
    policy = make_law(cfg).start()[0]
    trial = measure(lambda: plant.run_closed_loop(policy, problem.N), 5, min_batch_s=0.0)
    out["trial_1000_steps_condensed"] = {"N": problem.N, **asdict(trial)}
    return out


def bench_mpc_variants(repeats: int = 20) -> dict[str, Any]:
    """Whole 100-step closed-loop trials of the paper's setup for each MPC that copes
    (output feedback, offset-free, MPC + ILC's policy with a feedforward) beside the
    paper's full-state MPC, interleaved in this process; ratios to full state."""
    from ilctrack.controllers import mpc_ilc

    base = paper_config("mpc")
    variants = {
        "full_state": {"kind": "mpc"},
        "output_feedback": {"kind": "mpc", "observer": {}},
        "offset_free": {"kind": "mpc_offset_free"},
        "mpc_ilc_feedforward": {"kind": "mpc_ilc"},
    }
    fns = {}
    for name, controller in variants.items():
        cfg = validate({**base, "controller": controller}, f"bench:{name}")
        experiment = build_experiment(cfg)
        problem = experiment.problem
        if controller["kind"] == "mpc_ilc":
            f = np.full((problem.N, problem.nominal.ninputs), 0.01)
            policy = mpc_ilc.feedback(cfg.controller, problem).policy(f)
        else:
            policy = make_law(cfg).start()[0]
        plant = SimulatedPlant(experiment.plant_model, experiment.plant_x0)
        fns[name] = lambda plant=plant, policy=policy, N=problem.N: plant.run_closed_loop(policy, N)
    timings = measure_many(fns, repeats)
    full = timings["full_state"]
    return {
        name: {**asdict(t), "ratio_to_full_state": ratio(t, full)} for name, t in timings.items()
    }


def bench_qp_solvers(repeats: int = 2000) -> dict[str, Any]:
    """The bound-active condensed QP of the paper's MPC (H = 20, limits +-1) solved by DAQP,
    proxsuite and OSQP called directly, set up once and updated: why DAQP."""
    from ilctrack.core.qp import CondensedQP

    problem, _ = build(paper("mpc"))
    qp = CondensedQP(problem.nominal, 20, 10 * np.eye(2), 0.1 * np.eye(2), (-1.0, 1.0))
    rng = np.random.default_rng(SEED)
    x, r = 3 * rng.standard_normal(4), rng.standard_normal(40)
    g = qp._F @ r - qp._FPsi @ x
    lo, hi = -np.ones(40), np.ones(40)
    reference = qp.solve(x, qp.reference_terms(r))
    out: dict[str, Any] = {"active_bounds": int(np.sum(np.abs(reference) > 1 - 1e-9))}
    solvers: dict[str, Callable[[], np.ndarray]] = {}
    daqp_model = qp._solver()

    def daqp_solve():
        daqp_model.update(f=-g)
        return daqp_model.solve()[0]

    solvers["daqp"] = daqp_solve
    try:
        import proxsuite

        ps = proxsuite.proxqp.dense.QP(40, 0, 0, True)
        ps.settings.eps_abs = 1e-10
        ps.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        minus_g = -g  # proxsuite keeps references to its data: keep them alive
        ps.init(qp.hessian, minus_g, None, None, None, None, None, lo, hi)
        ps.solve()

        def prox_solve():
            ps.update(g=minus_g)
            ps.solve()
            return np.array(ps.results.x)

        solvers["proxsuite"] = prox_solve
    except ImportError:
        out["proxsuite"] = "not installed"
    import osqp
    import scipy.sparse as sp

    o = osqp.OSQP()
    o.setup(
        sp.csc_matrix(np.triu(qp.hessian)),
        -g,
        sp.eye(40, format="csc"),
        lo,
        hi,
        verbose=False,
        eps_abs=1e-10,
        eps_rel=1e-10,
        polishing=True,
        max_iter=100_000,
    )

    def osqp_solve():
        o.update(q=-g)
        return o.solve().x

    solvers["osqp"] = osqp_solve
    solvers["unconstrained (fast exit)"] = lambda: qp._Kr @ r - qp._Kx @ x
    timings = measure_many(solvers, 7)
    for name, t in timings.items():
        diff = float(np.abs(solvers[name]() - reference).max())
        out[name] = {"median_us": t.median_s * 1e6, "best_us": t.best_s * 1e6, "max_abs_diff": diff}
    return out


LAWS_AT_SCALE = {
    "ilc_qp": {},
    "ilc_mf": {},
    "ilc_pd": {"kp": 0.0, "kd": 5.0},
}


def _scale_config(kind: str, N: int, representation: str) -> ExperimentConfig:
    data = paper_config("ilc_qp")
    data.pop("collocation")
    data["dt"] = 10.0 / N
    data["nominal"] = {**data["nominal"], "representation": representation}
    data["controller"] = {
        "kind": kind,
        "init": "zeros",
        "max_iterations": 3,
        "tolerance": 1e-12,
        "norm": "inf",
        **LAWS_AT_SCALE[kind],
    }
    return validate(data, f"bench:{kind}:{N}")


def bench_ilc_scaling(sizes=(100, 1000, 10_000, 100_000)) -> dict[str, Any]:
    """Time of one learning iteration (the update plus the next trial) and the peak traced
    memory of a 4-trial run, against N, on the lifted and the operator paths."""
    import tracemalloc

    from ilctrack.core.operators import DenseLifted

    out: dict[str, Any] = {}
    for kind in LAWS_AT_SCALE:
        for representation in ("lifted", "operator"):
            for N in sizes:
                if representation == "lifted" and not DenseLifted.fits(N, 2, 2):
                    continue
                cfg = _scale_config(kind, N, representation)
                tracemalloc.start()
                t0 = time.perf_counter()
                result = run_experiment(cfg)
                wall = time.perf_counter() - t0
                _, peak = tracemalloc.get_traced_memory()
                tracemalloc.stop()
                trials = len(result.error_history)
                out[f"{kind} {representation} N={N}"] = {
                    "kind": kind,
                    "representation": representation,
                    "N": N,
                    "status": result.status.value,
                    "trials": trials,
                    "plant_trials": result.plant_trials,
                    "run_s": wall,
                    "per_iteration_s": wall / max(trials, 1),
                    "peak_traced_MB": peak / 1e6,
                }
    return out


def bench_lqr_svd_vs_dare(sizes=(100, 200, 400)) -> dict[str, Any]:
    from ilctrack.controllers.ilc_lqr import lqr_gain_svd

    out = {}
    for N in sizes:
        cfg = paper("ilc_lqr").model_copy(update={"dt": 10.0 / N})
        problem, _ = build(cfg)
        G = problem.G.matrix
        n = G.shape[0]
        Q, R = 10.0 * np.eye(n), 0.1 * np.eye(n)
        timings = measure_many(
            {
                "dare": lambda G=G, Q=Q, R=R: lqr_gain(G, Q, R),
                "svd": lambda G=G: lqr_gain_svd(G, 10.0, 0.1),
            },
            3,
            min_batch_s=0.0,
        )
        K_dare, K_svd = lqr_gain(G, Q, R), lqr_gain_svd(G, 10.0, 0.1)
        out[f"N={N}"] = {
            "rows": n,
            "dare_s": timings["dare"].median_s,
            "svd_s": timings["svd"].median_s,
            "ratio_dare_over_svd": timings["dare"].median_s / timings["svd"].median_s,
            "max_rel_diff": float(np.abs(K_dare - K_svd).max() / np.abs(K_dare).max()),
        }
    return out


def bench_reproduce_paper() -> dict[str, Any]:
    """Wall time of what `make reproduce-paper` runs, from an empty folder, as a subprocess."""
    import subprocess
    import tempfile

    configs = [f"configs/{k}.yaml" for k in ("dc", "mpc", "ilc_qp", "ilc_lqr", "ilc_mf")]
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "ilctrack.paper.figures", folder, *configs],
            capture_output=True,
            text=True,
            check=False,
        )
        wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "ilctrack", "--help"], capture_output=True, check=False)
    help_s = time.perf_counter() - t0
    return {"paper_s": wall, "returncode": proc.returncode, "help_s": help_s}


def scaling_figure(scaling: dict[str, Any], path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4))
    ax_t, ax_m = fig.subplots(1, 2)
    for kind in LAWS_AT_SCALE:
        for representation, style in (("lifted", "o--"), ("operator", "s-")):
            rows = [
                r
                for r in scaling.values()
                if r["kind"] == kind and r["representation"] == representation
            ]
            if not rows:
                continue
            N = [r["N"] for r in rows]
            label = f"{kind} ({representation})"
            ax_t.loglog(N, [r["per_iteration_s"] for r in rows], style, label=label)
            ax_m.loglog(N, [r["peak_traced_MB"] for r in rows], style, label=label)
    ax_t.set_xlabel("N (samples per trial)")
    ax_t.set_ylabel("s per learning iteration")
    ax_m.set_xlabel("N (samples per trial)")
    ax_m.set_ylabel("peak traced memory of a run, MB")
    ax_t.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def report_markdown(report: dict[str, Any]) -> str:
    """bench.md: the tables of the issue-12 benchmarks, all ratios from this one run."""
    m = report["machine"]
    lines = [
        "# ilctrack benchmarks",
        "",
        f"BLAS threads: `{json.dumps(m['thread_env'])}`; pools: `{json.dumps(m['threadpools'])}`",
        "",
        "## MPC step (solver + state update + bookkeeping), per backend and horizon",
        "",
        _row(
            "case",
            "backend",
            "median us",
            "p90 us",
            "p99 us",
            "max us",
            "cvxpy/condensed",
            "max abs diff u",
            "active-set steps",
        ),
        _row(*["---"] * 9),
    ]
    for case, row in report["mpc_backends"].items():
        if not case.startswith("limits"):
            continue
        for backend in ("cvxpy", "condensed"):
            p = row[backend]
            extra = ["", "", ""]
            if backend == "condensed":
                extra = [
                    f"{row['ratio_cvxpy_over_condensed_median']:.0f}x",
                    f"{row['max_abs_diff_u']:.1e}",
                    row["condensed_active_set_solves"],
                ]
            times = [f"{p[k]:.1f}" for k in ("median_us", "p90_us", "p99_us", "max_us")]
            lines.append(_row(case, backend, *times, *extra))
    t = report["mpc_backends"]["trial_1000_steps_condensed"]
    lines += [
        "",
        f"A whole 1,000-step closed-loop trial (condensed): median {t['median_s'] * 1e3:.1f} ms,"
        f" best {t['best_s'] * 1e3:.1f} ms.",
        "",
        "## MPC that copes: a whole 100-step closed-loop trial, beside full-state MPC",
        "",
        _row("variant", "median ms", "best ms", "median / full state"),
        _row(*["---"] * 4),
        *(
            _row(
                name,
                f"{v['median_s'] * 1e3:.2f}",
                f"{v['best_s'] * 1e3:.2f}",
                f"{v['ratio_to_full_state']['median']:.2f}",
            )
            for name, v in report["mpc_variants"].items()
        ),
        "",
        "## The bound-active QP (H = 20, 40 variables) by solver, called directly",
        "",
        _row("solver", "median us", "best us", "max abs diff to DAQP"),
        _row(*["---"] * 4),
    ]
    for name, row in report["qp_solvers"].items():
        if isinstance(row, dict):
            diff = f"{row['max_abs_diff']:.1e}"
            lines.append(_row(name, f"{row['median_us']:.1f}", f"{row['best_us']:.1f}", diff))
    lines += [
        "",
        "## ILC iteration time and peak memory against N (figure: ilc_scaling.png)",
        "",
        _row("law", "representation", "N", "status", "trials", "s / iteration", "peak MB"),
        _row(*["---"] * 7),
    ]
    for r in report["ilc_scaling"].values():
        lines.append(
            _row(
                r["kind"],
                r["representation"],
                r["N"],
                r["status"],
                r["trials"],
                f"{r['per_iteration_s']:.4f}",
                f"{r['peak_traced_MB']:.1f}",
            )
        )
    lines += [
        "",
        "## ILC-LQR gain: scipy DARE against one SVD",
        "",
        _row("N", "rows", "DARE s", "SVD s", "DARE/SVD", "max rel diff"),
        _row(*["---"] * 6),
    ]
    for name, r in report["lqr_svd_vs_dare"].items():
        lines.append(
            _row(
                name,
                r["rows"],
                f"{r['dare_s']:.3f}",
                f"{r['svd_s']:.4f}",
                f"{r['ratio_dare_over_svd']:.0f}x",
                f"{r['max_rel_diff']:.1e}",
            )
        )
    qp, rp = report["ilc_qp_update"], report["reproduce_paper"]
    lines += [
        "",
        "## ILC-QP update: direct against cvxpy, the paper and the CLI",
        "",
        f"ILC-QP cvxpy / direct: {qp['ratio_cvxpy_over_direct']['median']:.3g} (median); "
        f"max |du_direct - du_solve| = {qp['max_abs_diff_du_direct']:.2e}",
        "",
        f"`python -m ilctrack.paper.figures` (what make reproduce-paper runs): {rp['paper_s']:.2f} s "
        f"(rc {rp['returncode']}); `ilctrack --help`: {rp['help_s']:.2f} s",
        "",
        *([bench_session.markdown(report["learn_step"]), ""] if "learn_step" in report else []),
        f"load average at the end: {os.getloadavg()}; bench time {report['bench_wall_s']:.0f} s",
        "",
    ]
    return "\n".join(lines)


def bench_experiments(repeats: int, budget_s: float = 10.0) -> dict[str, Any]:
    """Whole runs, no warm-up; a slow one (mpc) stops repeating after ``budget_s``."""
    out = {}
    for kind in EXPERIMENTS:
        cfg = paper(kind)
        runs: list[RunResult] = []
        timing = measure(
            lambda cfg=cfg, runs=runs: runs.append(run_experiment(cfg)),
            repeats,
            warmup=False,
            budget_s=budget_s,
        )
        result = runs[-1]
        out[kind] = {
            "status": result.status,
            "iterations": result.iterations,
            "plant_trials": result.plant_trials,
            **asdict(timing),
        }
    return out


# --------------------------------------------------------------------------- report


def source_digest() -> str:
    """sha256 of ilctrack's Python sources: tells whether two runs measured the same code."""
    digest = hashlib.sha256()
    root = Path(ilctrack.__file__).parent
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def _threadpools() -> list[dict[str, Any]]:
    """The BLAS/OpenMP pools numpy and scipy loaded and their thread counts (threadpoolctl)."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    return [
        {k: pool.get(k) for k in ("user_api", "internal_api", "num_threads", "version")}
        for pool in threadpool_info()
    ]


def machine() -> dict[str, Any]:
    def version(package: str) -> str | None:
        try:
            return importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            return None

    blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
    return {
        "timestamp_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        # Multithreaded BLAS stalls when the machine is oversubscribed: record the settings.
        "numpy_blas": f"{blas.get('name')} {blas.get('version')}",
        "thread_env": {v: os.environ.get(v) for v in THREAD_VARIABLES},
        "threadpools": _threadpools(),
        "versions": {
            p: version(p)
            for p in (
                "ilctrack",
                "numpy",
                "scipy",
                "cvxpy",
                "clarabel",
                "osqp",
                "daqp",
                "proxsuite",
            )
        },
        "ilctrack_source_sha256": source_digest(),
    }


def _fmt(seconds: float) -> str:
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6)):
        if seconds >= scale:
            return f"{seconds / scale:8.2f} {unit:<2}"
    return f"{seconds / 1e-9:8.2f} ns"


def table(report: dict[str, Any]) -> str:
    rows: list[tuple[str, float, float, str, str]] = []

    def add(name: str, t: dict[str, Any], note: str = "") -> None:
        rows.append((name, t["best_s"], t["median_s"], f"{t['repeats']}x{t['number']}", note))

    for N, t in report["models"]["lifted"].items():
        add(f"lifted N={N}", t, "G {}x{}".format(*t["shape"]))
    for N, t in report["models"]["simulate"].items():
        add(f"simulate N={N}", t, f"{_fmt(t['per_sample_s']).strip()}/sample")
    mpc = report["mpc_step"]
    for solver in ("clarabel", "osqp"):
        loop, steps = mpc[solver]["closed_loop"], mpc["steps_per_loop"]
        per_step = {**loop, "best_s": loop["best_s"] / steps, "median_s": loop["median_s"] / steps}
        add(f"MPC step ({solver})", per_step, f"mean over {mpc['steps_per_loop']}-step loop")
    qp = report["ilc_qp_update"]
    first = _fmt(qp["qp_law"]["first_call_s"]).strip()
    add("ILC-QP update (cvxpy)", qp["qp_law"], f"first call {first} (cvxpy compile)")
    add("ILC-QP update (direct)", qp["direct"], "LU made once, then lu_solve")
    add("ILC-QP closed form (solve)", qp["closed_form"])
    add("lqr_gain N=100", report["lqr_gain"])
    for kind, t in report["run_experiment"].items():
        add(f"run_experiment {kind}", t, f"{t['status']}, {t['plant_trials']} trials")

    width = max(len(r[0]) for r in rows)
    head = f"{'benchmark':<{width}}  {'best':>11}  {'median':>11}  {'med/best':>8}  {'samples':<7}"
    lines = [head + "  note"]
    lines += [
        f"{n:<{width}}  {_fmt(b)}  {_fmt(m)}  {m / b:8.2f}  {size:<7}  {note}".rstrip()
        for n, b, m, size, note in rows
    ]
    r_mpc, r_qp = mpc["ratio_osqp_over_clarabel"], qp["ratio_qp_over_closed_form"]
    lines += [
        "",
        f"MPC osqp / clarabel:         {r_mpc['median']:.3g} (median)  {r_mpc['best']:.3g} (best)"
        f"   max |u_osqp - u_clarabel| = {mpc['max_abs_diff_u']:.2e}",
        f"ILC-QP cvxpy / direct:       {qp['ratio_cvxpy_over_direct']['median']:.3g} (median)"
        f"   max |du_direct - du_solve| = {qp['max_abs_diff_du_direct']:.2e}",
        f"ILC-QP cvxpy / solve:        {r_qp['median']:.3g} (median)  {r_qp['best']:.3g} (best)"
        f"   max |du_qp - du_solve| = {qp['max_abs_diff_du']:.2e}"
        f" (max |du| = {qp['max_abs_du']:.2e}, cond(G) = {qp['G_condition_number']:.2e})",
        f"total bench time: {report['bench_wall_s']:.1f} s",
    ]
    if "learn_step" in report:
        lines += ["", bench_session.markdown(report["learn_step"])]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench.json"))
    parser.add_argument("--repeats", type=int, default=5, help="samples per measurement")
    parser.add_argument(
        "--experiment-repeats", type=int, default=3, help="samples per run_experiment"
    )
    args = parser.parse_args(argv)

    start = time.perf_counter()
    report: dict[str, Any] = {"machine": machine(), "seed": SEED}
    report["models"] = bench_models(args.repeats)
    report["mpc_step"] = bench_mpc(args.repeats)
    report["mpc_backends"] = bench_mpc_backends()
    report["mpc_variants"] = bench_mpc_variants()
    report["qp_solvers"] = bench_qp_solvers()
    report["ilc_qp_update"] = bench_ilc_qp(args.repeats)
    report["lqr_gain"] = bench_lqr_gain(args.repeats)
    report["lqr_svd_vs_dare"] = bench_lqr_svd_vs_dare()
    report["ilc_scaling"] = bench_ilc_scaling()
    report["run_experiment"] = bench_experiments(args.experiment_repeats)
    report["reproduce_paper"] = bench_reproduce_paper()
    report["learn_step"] = bench_session.bench_learn_step()
    report["bench_wall_s"] = time.perf_counter() - start

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    scaling_figure(report["ilc_scaling"], args.out.with_name("ilc_scaling.png"))
    args.out.with_name("bench.md").write_text(report_markdown(report))
    print(table(report))
    print(f"wrote {args.out}, bench.md and ilc_scaling.png beside it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
