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
6. ``representation`` -- per law family that uses G (ilc_qp's solve, norm-optimal,
   gradient), the law's setup and one update with G dense and simulated, N = 100 ... 1000:
   the crossover behind ``nominal.representation: auto`` (``operators.AUTO_DENSE_ROWS``).
7. ``constrained_ilc`` -- constrained ILC's QP by cvxpy (the reference), DAQP and the
   sparse PIQP path at N = 100, 1000, 10,000, and whole runs of daqp against sparse: the
   rule behind ``solver: auto`` (``constrained_qp.DENSE_MAX_INPUTS``).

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
        timings = measure_many(
            {
                "simulate": lambda u=u: model.simulate(u, x0),
                "loop": lambda u=u: _simulate_loop(model, u, x0),
            },
            repeats,
        )
        timing = timings["simulate"]
        simulate[str(N)] = {
            "per_sample_s": timing.median_s / N,
            **asdict(timing),
            "loop": asdict(timings["loop"]),
            "ratio_loop_over_simulate": ratio(timings["loop"], timing),
        }
    return {"lifted": lifted, "simulate": simulate}


def _simulate_loop(model, u: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """The sample-by-sample recursion in Python: what simulate is compared against."""
    x = np.empty((len(u) + 1, model.nstates))
    x[0] = x0
    for k in range(len(u)):
        x[k + 1] = model.A @ x[k] + model.B @ u[k]
    return x[1:] @ model.C.T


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


def bench_nonlinear(repeats: int, N: int = 1000) -> dict[str, Any]:
    """configs/pendulum_ilc_qp.yaml at N samples (dt = 3 s / N): a trial of the RK4 plant,
    the nominal model's linearisation along it, and a whole ILC-QP update (linearisation,
    LTV G, its conditioning check and du = G^{-1} e), dense and as the operator."""
    out: dict[str, Any] = {"N": N}
    for representation in ("lifted", "operator"):
        cfg = ilctrack.load_config(
            "configs/pendulum_ilc_qp.yaml",
            overrides=[f"dt={3.0 / N}", f"nominal.representation={representation}"],
        )
        experiment = build_experiment(cfg)
        problem, plant = experiment.problem, experiment.plant_model
        u = np.zeros((N, 1))
        y = plant.simulate(u, experiment.plant_x0)[1]
        trial = Trial(u=u, y=y, e=problem.reference - y)
        law = make_law(cfg)
        state = law.start()[1]
        # each update linearises afresh: a new input every call (the cache keeps the last)
        inputs = iter(1e-9 * k * np.ones((N, 1)) for k in range(1, 10**6))

        def update(law=law, state=state, inputs=inputs, y=y, trial=trial) -> None:
            law.update(state, Trial(u=next(inputs), y=y, e=trial.e), {})

        timings = measure_many(
            {
                "plant_trial": lambda plant=plant, u=u, x0=experiment.plant_x0: plant.simulate(
                    u, x0
                ),
                "linearise": lambda p=problem, inputs=inputs: p.nominal.linearise(
                    next(inputs), p.x0
                ),
                "ilc_qp_update": update,
            },
            repeats,
        )
        out[representation] = {
            "substeps": plant.substeps,
            **{name: asdict(t) for name, t in timings.items()},
        }
    out["arm"] = bench_nonlinear_arm(repeats)
    return out


def _arm_mpc_config(
    substeps: int | None, backend: str, jit: bool = False, compiled: bool = False
) -> ExperimentConfig:
    """configs/arm_ilc_qp.yaml at dt 5 ms under MPC (horizon 20), the nominal model's RK4
    substeps ``substeps`` (None: the default rule, 136 here, not the config's 10: the
    nominal model's ``substeps`` is removed); ``compiled``: the nominal
    model built ``compile: true`` (the MPC's compiled step)."""
    import yaml

    data = yaml.safe_load(Path("configs/arm_ilc_qp.yaml").read_text())
    data["dt"] = 0.005
    if substeps is None:
        data["nominal"].pop("substeps", None)
    else:
        data["nominal"]["substeps"] = substeps
    data["controller"] = {"kind": "mpc", "horizon": 20, "Q": 100.0, "R": 0.001}
    data["controller"] |= {"backend": backend, "iterations": 1}
    if jit:
        data["controller"]["jit"] = True
    if compiled:
        data["nominal"]["compile"] = True
    return validate(data, "bench:arm_mpc")


def _settled(cfg: ExperimentConfig, steps: int):
    """The MPC policy of ``cfg`` after ``steps`` closed-loop steps on the plant (its warm
    start the run's), the state it stands at, and the build seconds."""
    experiment = build_experiment(cfg)
    start = time.perf_counter()
    policy = make_law(cfg).start()[0]
    built = time.perf_counter() - start
    plant, x = experiment.plant_model, np.array(experiment.plant_x0)
    policy.reset()
    for k in range(steps):
        x = plant.step(x, policy(k, x))
    return policy, x, built, experiment.problem.nominal.substeps


MPC_STEP_GOAL_S = 200e-6  # issue 18: the successive-linearisation step at horizon 20


def bench_nonlinear_mpc(repeats: int = 5, settle_steps: int = 60) -> dict[str, Any]:
    """The arm (configs/arm_ilc_qp.yaml) at dt 5 ms, horizon 20: one step of the
    successive-linearisation MPC (and where its time goes: the mapped linearisation of the
    20 stages, the LTV condensing, the QP) beside one step of the NLP backend (IPOPT, warm),
    each taken after ``settle_steps`` closed-loop steps on the plant. With the default
    rule's RK4 substeps (136), with 2, and with 2 and the linearisation compiled (jit); then
    with the nominal model ``compile: true`` (the whole step up to the QP one compiled call,
    ``compiled_call``) at 5 substeps (the arm config's 1 ms substeps at dt 5 ms) and at 10
    (the config's number). Not at the default rule's 136: gcc had not compiled even the
    model's own linearisation step after 5 minutes. ``met``: the step's median below
    200 us."""
    from ilctrack.core.nonlinear_mpc import jit_compiler, ltv_condense
    from ilctrack.core.qp import solve_box_qp

    out: dict[str, Any] = {"dt": 0.005, "horizon": 20, "load_before": list(os.getloadavg())}
    nlp_steps: dict[int | None, Timing] = {}
    variants = [(None, False, False), (2, False, False)]
    if jit_compiler():
        variants += [(2, True, False), (5, False, True), (10, False, True)]
    for substeps, jit, compiled in variants:
        cfg = _arm_mpc_config(substeps, "condensed", jit, compiled)
        sl, x, built, row_substeps = _settled(cfg, settle_steps)
        row: dict[str, Any] = {
            "substeps": row_substeps,
            "jit": jit,
            "compiled": compiled,
            "build_s": built,
        }
        k = settle_steps
        U, X = sl.last_prediction
        xb = np.vstack([x[None, :], X[:-1]])
        ub = np.vstack([U[1:], U[-1:]])
        r = sl.window(k).reshape(-1)
        if compiled:
            zeros = np.zeros(sl.m)
            parts = {
                "compiled_call": lambda sl=sl, x=x, ub=ub, xb=xb, r=r, zeros=zeros: (
                    sl._compiled_step(x, ub, xb, r, zeros, 0.0)
                )
            }
        else:
            lin = sl.linearisation(xb, ub)
            Gamma, y_free, _, _ = ltv_condense(*lin, x)

            def qp(Gamma=Gamma, y_free=y_free, r=r, sl=sl) -> None:
                solve_box_qp(*sl.qp_terms(Gamma, y_free, r), sl.limits)

            parts = {
                "linearisation": lambda sl=sl, xb=xb, ub=ub: sl.linearisation(xb, ub),
                "condensing": lambda lin=lin, x=x: ltv_condense(*lin, x),
                "qp": qp,
            }
        fast = measure_many({"sl_step": lambda sl=sl, x=x, k=k: sl(k, x), **parts}, repeats)
        row |= {name: asdict(t) for name, t in fast.items()}
        row["met"] = fast["sl_step"].median_s < MPC_STEP_GOAL_S
        if substeps not in nlp_steps:
            nlp, x_nlp, _, _ = _settled(_arm_mpc_config(substeps, "nlp"), settle_steps)
            nlp_steps[substeps] = measure(
                lambda nlp=nlp, x=x_nlp, k=k: nlp(k, x), repeats, warmup=False
            )
        row["nlp_step"] = asdict(nlp_steps[substeps])
        row["nlp_over_sl"] = ratio(nlp_steps[substeps], fast["sl_step"])
        name = "default" if substeps is None else f"substeps_{substeps}"
        out[name + ("_jit" if jit else "") + ("_compiled" if compiled else "")] = row
    out["load_after"] = list(os.getloadavg())
    return out


ARM_N = 1000  # issue 18's speed target: the arm at N = 1000, dt = 5 ms


ARM_OVERRIDES = ["dt=0.005", "duration=5.0", "reference.times=[0.0, 1.75, 3.25, 5.0]"]

# A fresh process that builds the arm with compiled models and makes its first plant trial
# and linearisation: the wall time a run pays before its first update (compile or cache).
_ARM_FIRST_CALLS = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np, ilctrack
from ilctrack.experiment.build import build_experiment
overrides = json.loads(sys.argv[1])
experiment = build_experiment(ilctrack.load_config("configs/arm_ilc_qp.yaml", overrides=overrides))
t1 = time.perf_counter()
u = np.zeros((experiment.problem.N, experiment.problem.nominal.ninputs))
experiment.plant_model.simulate(u, experiment.plant_x0)
experiment.problem.nominal.linearise(u, experiment.problem.x0)
print(json.dumps({"build_s": t1 - t0, "first_calls_s": time.perf_counter() - t1}))
"""


def _arm_overrides(substeps: int, compiled: bool) -> list[str]:
    both = [f"{part}.substeps={substeps}" for part in ("plant", "nominal")]
    flags = [f"{part}.compile=true" for part in ("plant", "nominal")] if compiled else []
    return [*ARM_OVERRIDES, *both, *flags]


def _arm_first_process(overrides: list[str], cache: Path) -> dict[str, float]:
    import subprocess

    env = {**os.environ, "ILCTRACK_CACHE_DIR": str(cache)}
    out = subprocess.run(
        [sys.executable, "-c", _ARM_FIRST_CALLS, json.dumps(overrides)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout)


def _arm_row(repeats: int, substeps: int, compiled: bool, late_u: np.ndarray) -> dict[str, Any]:
    """The timings of one (substeps, compiled) variant of the arm (bench_nonlinear_arm)."""
    cfg = ilctrack.load_config(
        "configs/arm_ilc_qp.yaml", overrides=_arm_overrides(substeps, compiled)
    )
    experiment = build_experiment(cfg)
    problem, plant = experiment.problem, experiment.plant_model
    N, m = problem.N, problem.nominal.ninputs
    law = make_law(cfg)
    state = law.start()[1]
    rest = np.zeros((N, m))
    offsets = iter(1e-9 * k for k in range(1, 10**6))  # a new input every call (no cache)

    def update(u: np.ndarray) -> Callable[[], Any]:
        y = plant.simulate(u, experiment.plant_x0)[1]
        e = problem.reference - y
        return lambda: law.update(state, Trial(u=u + next(offsets), y=y, e=e), {})

    first, late = update(rest), update(late_u)
    steps = {
        name: law.update(state, Trial(u=u, y=y, e=problem.reference - y), {}).diagnostics
        for name, u in (("first", rest), ("late", late_u))
        for y in [plant.simulate(u, experiment.plant_x0)[1]]
    }
    timings = measure_many(
        {
            "plant_trial": lambda: plant.simulate(rest, experiment.plant_x0),
            "linearise": lambda: problem.nominal.linearise(rest + next(offsets), problem.x0),
            "ilc_qp_first_update": first,
            "ilc_qp_late_update": late,
        },
        repeats,
        warmup=False,
        budget_s=30.0,
    )
    return {
        "substeps": problem.nominal.substeps,
        "compiled": compiled,
        "newton": steps,
        **{name: asdict(t) for name, t in timings.items()},
    }


def bench_nonlinear_arm(repeats: int, updates_before_late: int = 4) -> dict[str, Any]:
    """configs/arm_ilc_qp.yaml at N = 1000 (dt = 5 ms, the move's times stretched to 5 s):
    a plant trial, the nominal model's linearisation along it (one mapaccum call that also
    simulates), and an ILC-QP update including its linearisations, twice: the first update
    from rest (a large error: the chord-Newton inversion re-linearises several times) and
    a late one, after ``updates_before_late`` real updates (a small error). Target: an
    update below 50 ms.

    Rows: RK4 substeps 10 (the config's number, kept at dt 5 ms: 0.5 ms substeps, what
    this bench measured before compiled models) and 5 (the config's 1 ms substeps at dt
    5 ms), each interpreted (CasADi's virtual machine) and compiled (``compile: true`` on
    plant and nominal, gcc). For the compiled rows, ``processes``: two fresh processes
    that build the arm and make a plant trial and a linearisation, the first with an
    empty cache (it compiles), the second from the cache the first left."""
    import tempfile

    from ilctrack.core.nonlinear_mpc import jit_compiler

    variants = [(10, False), (5, False)]
    if jit_compiler() is not None:
        variants += [(10, True), (5, True)]
    out: dict[str, Any] = {"N": None, "dt": 0.005, "target_update_s": 0.05, "rows": []}
    late_inputs: dict[int, tuple[np.ndarray, float]] = {}
    with tempfile.TemporaryDirectory(prefix="ilctrack-bench-cache-") as cache:
        for substeps, compiled in variants:
            overrides = _arm_overrides(substeps, compiled)
            row: dict[str, Any] = {}
            if compiled:
                row["processes"] = {
                    "first_with_compile": _arm_first_process(overrides, Path(cache)),
                    "second_from_cache": _arm_first_process(overrides, Path(cache)),
                }
                os.environ["ILCTRACK_CACHE_DIR"] = cache  # this process: from the cache
            if substeps not in late_inputs:
                late_cfg = ilctrack.load_config(
                    "configs/arm_ilc_qp.yaml",
                    overrides=[*overrides, f"controller.max_iterations={updates_before_late}"],
                )
                late_run = ilctrack.run(late_cfg)
                late_inputs[substeps] = (late_run.inputs[-1], late_run.error_history[-1])
            late_u, late_error = late_inputs[substeps]
            row |= _arm_row(repeats, substeps, compiled, late_u)
            row["late_error"] = late_error
            out["N"] = late_u.shape[0]
            out["rows"].append(row)
        os.environ.pop("ILCTRACK_CACHE_DIR", None)
    out["load_after"] = list(os.getloadavg())
    return out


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
        **LAWS_AT_SCALE.get(kind, {}),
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


def bench_norm_optimal_update(N: int = 100_000, repeats: int = 5) -> dict[str, Any]:
    """One norm-optimal ILC update at N samples on the operator path (the Riccati sweep,
    its time-varying end in blocks), on the error of a zero-input trial of the paper's
    plant; its setup (the gains, once per run) apart."""
    cfg = _scale_config("ilc_norm_optimal", N, "operator")
    problem, plant = build(cfg)
    t0 = time.perf_counter()
    law = make_law(cfg)
    setup = time.perf_counter() - t0
    u, state = law.start()
    y = plant.run(u)
    trial = Trial(u=u, y=y, e=problem.reference - y)
    timing = measure(lambda: law.update(state, trial, ()), repeats, min_batch_s=0.0)
    return {"N": N, "setup_s": setup, **asdict(timing)}


# --------------------------------------------------------------------------- issue 21


# The laws whose work depends on how G_nominal is held (ilc_mf and ilc_pd never touch G;
# ilc_lqr's gain is dense whatever the representation), with the paper's parameters.
REPRESENTATION_LAWS = {
    "ilc_qp": {"solver": "direct"},
    "ilc_norm_optimal": {"Q": 1.0, "R": 1e-4},
    "ilc_gradient": {},
}


def _law_on(kind: str, N: int, representation: str):
    """(law, its start state, a trial) for ``kind`` on the paper's model at N samples, G
    held as ``representation``; the law's build (G, factorisations, sigma_max) is timed by
    the caller."""
    data = paper_config("ilc_qp")
    data.pop("collocation")
    data["dt"] = 10.0 / N
    data["nominal"] = {**data["nominal"], "representation": representation}
    data["controller"] = {"kind": kind, "init": "zeros", **REPRESENTATION_LAWS[kind]}
    cfg = validate(data, f"bench:{kind}:{N}:{representation}")
    problem, plant = build(cfg)
    u = np.zeros((N, problem.nominal.ninputs))
    y = plant.run(u)
    return cfg, problem, Trial(u=u, y=y, e=problem.reference - y)


def bench_representation(sizes=(100, 200, 250, 300, 400, 500, 600, 800, 1000), repeats: int = 3):
    """Per law family, the setup (the law built on a fresh problem: G formed or not,
    factorised, sigma_max) and one update, with G dense (``lifted``) and simulated
    (``operator``), interleaved; and a run's worth, setup + 10 updates. The rule of
    ``representation: auto`` (ilctrack.core.operators.AUTO_DENSE_ROWS) comes from here."""
    import dataclasses

    from ilctrack.core.operators import DenseLifted

    out: dict[str, Any] = {}
    for kind in REPRESENTATION_LAWS:
        for N in sizes:
            if not DenseLifted.fits(N, 2, 2):
                continue
            built, fns = {}, {}
            for representation in ("lifted", "operator"):
                cfg, problem, trial = _law_on(kind, N, representation)
                spec = REGISTRY[kind]

                def setup(cfg=cfg, problem=problem, spec=spec):
                    fresh = dataclasses.replace(problem)  # no cached G
                    return spec.build(cfg.controller, fresh)

                law = setup()
                state = law.start()[1]
                built[representation] = (law, state, trial)
                fns[f"setup {representation}"] = setup
                fns[f"update {representation}"] = lambda law=law, state=state, trial=trial: (
                    law.update(state, trial, ())
                )
            timings = measure_many(fns, repeats, min_batch_s=0.02)
            plans = {r: law.update(s, t, ()).plan for r, (law, s, t) in built.items()}
            row: dict[str, Any] = {"kind": kind, "N": N}
            for representation in ("lifted", "operator"):
                setup_s = timings[f"setup {representation}"].median_s
                update_s = timings[f"update {representation}"].median_s
                row[representation] = {
                    "setup_s": setup_s,
                    "update_s": update_s,
                    "run_10_updates_s": setup_s + 10 * update_s,
                }
            row["faster"] = min(("lifted", "operator"), key=lambda r: row[r]["run_10_updates_s"])
            scale = max(float(np.abs(plans["lifted"]).max()), 1e-300)
            row["max_rel_diff_plan"] = float(
                np.abs(plans["lifted"] - plans["operator"]).max() / scale
            )
            out[f"{kind} N={N}"] = row
    return out


def _constrained_config(name: str, N: int, solver: str, iterations: int) -> ExperimentConfig:
    from ilctrack.config.load import load_config

    data = load_config(Path("configs") / f"{name}.yaml").model_dump(mode="json")
    data.pop("collocation")
    data["dt"] = 10.0 / N
    data["controller"].update(init="zeros", solver=solver, max_iterations=iterations)
    return validate(data, f"bench:{name}:{N}:{solver}")


def bench_constrained(repeats: int = 3) -> dict[str, Any]:
    """Constrained ILC (configs/constrained_rate.yaml: box, rate and output limits; and
    configs/constrained.yaml: the box, R = S = 0) without collocation, at N = 100, 1000,
    10,000: one update (the QP on trial 3 of a run, limits active) by each solver, set up
    once and interleaved, with the setup time, wall and CPU seconds and the largest |du|
    difference to the first solver; whole 10-update runs of daqp against sparse, the
    crossover behind ``solver: auto`` (ilctrack.core.constrained_qp.DENSE_MAX_INPUTS); and
    whole sparse runs at N = 1000 and 10,000 with their status (never ``inaccurate``)."""
    from ilctrack.core.constrained_qp import DENSE_MAX_INPUTS

    solvers_at = {
        100: ("clarabel", "daqp", "sparse"),
        1000: ("daqp", "sparse"),
        10_000: ("sparse",),
    }
    out: dict[str, Any] = {
        "dense_max_inputs": DENSE_MAX_INPUTS,
        "update": {},
        "runs": {},
        "long_runs": {},
    }
    for name in ("constrained_rate", "constrained"):
        for N, solvers in solvers_at.items():
            # a trial with the limits active: the third of a sparse run; each law's state
            # is the one after the update on the second (DAQP's warm start, as in a run)
            result = run_experiment(_constrained_config(name, N, "sparse", 3))
            trials = [
                Trial(u=u, y=y, e=result.reference - y)
                for u, y in zip(result.inputs[2:4], result.outputs[2:4], strict=True)
            ]
            previous, trial = trials
            laws, setup_s = {}, {}
            for solver in solvers:
                cfg = _constrained_config(name, N, solver, 3)
                t0 = time.perf_counter()
                law = make_law(cfg)
                setup_s[solver] = time.perf_counter() - t0
                warm = law.update({**law.start()[1], "updates": 1}, previous, ()).state
                laws[solver] = (law, warm)
            timings = measure_many(
                {
                    s: (lambda l=l, st=st, trial=trial: l.update(st, trial, ()))
                    for s, (l, st) in laws.items()
                },
                repeats,
                min_batch_s=0.0,
            )
            # CPU seconds of the same update (the load multiplies wall time, not these)
            cpu_s = {}
            for s, (l, st) in laws.items():
                c0 = time.process_time()
                for _ in range(repeats):
                    l.update(st, trial, ())
                cpu_s[s] = (time.process_time() - c0) / repeats
            plans = {s: l.update(st, trial, ()).plan for s, (l, st) in laws.items()}
            first = solvers[0]
            G = laws[first][0].G
            out["update"][f"{name} N={N}"] = {
                s: {
                    "setup_s": setup_s[s],
                    "update_median_s": timings[s].median_s,
                    "update_best_s": timings[s].best_s,
                    "update_cpu_s": cpu_s[s],
                    f"max_abs_diff_u_to_{first}": float(np.abs(plans[s] - plans[first]).max()),
                    # where du is ill-determined (R = S = 0, cond(G) large) the predicted
                    # output is still determined: compare G u_next too
                    f"max_abs_diff_Gu_to_{first}": float(
                        np.abs(G.matvec(lift(plans[s] - plans[first]))).max()
                    ),
                }
                for s in solvers
            }
            out["update"][f"{name} N={N}"]["load_average"] = os.getloadavg()
        for N in (100, 200, 300, 500):
            row = {}
            for solver in ("daqp", "sparse"):
                cfg = _constrained_config(name, N, solver, 10)
                t0 = time.perf_counter()
                result = run_experiment(cfg)
                row[solver] = {
                    "run_s": time.perf_counter() - t0,
                    "status": result.status.value,
                    "final_error": result.error_history[-1],
                }
            out["runs"][f"{name} N={N}"] = row
        # long trials on the sparse path (what auto takes there): whole runs, the status of
        # every update (never inaccurate), wall and CPU seconds an update
        for N, updates in ((1000, 10), (10_000, 3)):
            cfg = _constrained_config(name, N, "sparse", updates)
            t0, c0 = time.perf_counter(), time.process_time()
            result = run_experiment(cfg)
            out["long_runs"][f"{name} N={N}"] = {
                "updates": updates,
                "status": result.status.value,
                "message": result.message,
                "run_s": time.perf_counter() - t0,
                "run_cpu_s": time.process_time() - c0,
                "final_error": result.error_history[-1],
                "load_average": os.getloadavg(),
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


def _child_cpu_s() -> float:
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _write_scale_config(folder: Path, kind: str, N: int) -> Path:
    import yaml

    data = paper_config("ilc_qp")
    data.pop("collocation")
    data["dt"] = 10.0 / N
    data["nominal"] = {**data["nominal"], "representation": "operator"}
    data["controller"] = {
        "kind": kind,
        "init": "zeros",
        "max_iterations": 3,
        "tolerance": 1e-12,
        "norm": "inf",
        **LAWS_AT_SCALE.get(kind, {}),
    }
    path = folder / f"{kind}_{N}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# Import floors measured beside the commands (issue 21): what any command that needs these
# packages pays before doing anything, so a goal can be judged against what is reachable.
FLOORS: dict[str, str] = {
    "floor: python -c pass": "pass",
    "floor: import numpy": "import numpy",
    "floor: import numpy, scipy.linalg": "import numpy, scipy.linalg",
    # what validate cannot do without: the ZOH's expm (scipy.linalg), the schema
    # (pydantic), YAML, the CLI (typer, rich)
    "floor: validate's libraries": (
        "import numpy, scipy.linalg, pydantic, yaml, typer, rich.console"
    ),
    "floor: import matplotlib.figure, backend_agg": (
        "import matplotlib.figure, matplotlib.backends.backend_agg"
    ),
}


def _compare_work_s(stdout: str) -> float:
    """The work of a ``compare --json``: the sum of its runs' own ``wall_time_s`` (build and
    trial loop), read from the run folders it wrote."""
    document = json.loads(stdout)
    runs = Path(document["folder"]) / "runs"
    return sum(
        json.loads((runs / name / "metrics.json").read_text())["wall_time_s"]
        for name in document["runs"]
    )


def bench_commands(repeats: int = 5) -> dict[str, Any]:
    """Whole processes, as a user waits for them (issue 21): each command ``repeats``
    times, the commands interleaved (so load changes hit all of them), against
    ``python -c pass`` (the interpreter's own start) and the import floors of
    :data:`FLOORS`. Wall time by perf_counter around the subprocess, CPU time (user +
    sys) from the children's rusage. The work itself is, for a run, ``wall_time_s`` of its
    metrics (``--json``: build and trial loop) and, for ``compare``, the sum of its runs';
    the rest of the process is fixed cost (imports, writing the folder, figures).
    ``validate`` has no work to speak of (checks of milliseconds): all of it is fixed.

    The children run with bytecode caching on, as an installed ilctrack runs: with
    PYTHONDONTWRITEBYTECODE set (some sandboxes set it) every run compiled ilctrack's
    modules from source, 60-80 ms of each command that no user pays (measured)."""
    import os
    import subprocess
    import tempfile

    python = sys.executable
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        scale = _write_scale_config(folder, "ilc_pd", 100_000)
        results = str(folder / "results")
        commands: dict[str, list[str]] = {
            **{name: [python, "-c", code] for name, code in FLOORS.items()},
            "ilctrack validate configs/ilc_qp.yaml": [
                python, "-m", "ilctrack", "validate", "configs/ilc_qp.yaml", "-q",
            ],
            "ilctrack run configs/ilc_qp.yaml": [
                python, "-m", "ilctrack", "run", "configs/ilc_qp.yaml", "--json",
                "--results-dir", results,
            ],
            "ilctrack compare (the paper's four)": [
                python, "-m", "ilctrack", "compare", "-q", "--json", "--results-dir", results,
            ],
            "ilctrack run ilc_pd N=100,000": [
                python, "-m", "ilctrack", "run", str(scale), "--json", "--results-dir", results,
            ],
        }  # fmt: skip
        samples: dict[str, dict[str, list[float]]] = {
            name: {"wall_s": [], "cpu_s": [], "work_s": []} for name in commands
        }
        returncodes: dict[str, set[int]] = {name: set() for name in commands}
        for argv in commands.values():  # warm-up: disk caches, .pyc files
            subprocess.run(argv, capture_output=True, check=False, env=env)
        for _ in range(repeats):
            for name, argv in commands.items():
                cpu0, t0 = _child_cpu_s(), time.perf_counter()
                done = subprocess.run(argv, capture_output=True, text=True, check=False, env=env)
                wall, cpu = time.perf_counter() - t0, _child_cpu_s() - cpu0
                samples[name]["wall_s"].append(wall)
                samples[name]["cpu_s"].append(cpu)
                returncodes[name].add(done.returncode)
                if "--json" in argv and done.returncode == 0:
                    if "compare" in argv:
                        samples[name]["work_s"].append(_compare_work_s(done.stdout))
                    else:
                        document = json.loads(done.stdout)
                        samples[name]["work_s"].append(document["metrics"]["wall_time_s"])
    baseline = statistics.median(samples["floor: python -c pass"]["wall_s"])
    out: dict[str, Any] = {}
    for name, s in samples.items():
        row: dict[str, Any] = {
            "returncodes": sorted(returncodes[name]),
            "repeats": len(s["wall_s"]),
            "wall_median_s": statistics.median(s["wall_s"]),
            "wall_best_s": min(s["wall_s"]),
            "cpu_median_s": statistics.median(s["cpu_s"]),
            "over_python_start_s": statistics.median(s["wall_s"]) - baseline,
            "samples_wall_s": s["wall_s"],
        }
        if s["work_s"]:
            work = statistics.median(s["work_s"])
            row["work_median_s"] = work
            row["fixed_cost_s"] = row["wall_median_s"] - work
        out[name] = row
    return out


# The SVD ILC-LQR's gain takes (lqr_gain_svd) on the paper's G_nominal (200 x 200), timed in
# a child process with the BLAS pool at the given thread count: the evidence for the
# Makefile's OPENBLAS_NUM_THREADS=1 (issue 21 item 6: a claim that make bench measures).
_SVD_TIMING = """
import json, time
import numpy as np, scipy.linalg
from ilctrack.config.load import load_config
from ilctrack.experiment.build import build_experiment
G = build_experiment(load_config("configs/ilc_lqr.yaml")).problem.nominal.lifted(100)
times = []
for _ in range(7):
    t = time.perf_counter()
    scipy.linalg.svd(G, lapack_driver="gesdd", check_finite=False)
    times.append(time.perf_counter() - t)
print(json.dumps(sorted(times)))
"""


def bench_blas_threads(repeats: int = 3) -> dict[str, Any]:
    """Median and worst time of ILC-LQR's SVD (the paper's G_nominal, 200 x 200) with 1 and
    with 2 BLAS threads, each in its own process (the pool's size is fixed when it loads),
    the two interleaved ``repeats`` times."""
    import subprocess

    samples: dict[str, list[float]] = {"1": [], "2": []}
    for _ in range(repeats):
        for threads in samples:
            variables = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
            env = {**os.environ, **dict.fromkeys(variables, threads)}
            done = subprocess.run(
                [sys.executable, "-c", _SVD_TIMING], env=env, capture_output=True, text=True
            )
            if done.returncode == 0:
                samples[threads] += json.loads(done.stdout)
    out = {
        threads: {"median_s": statistics.median(t), "worst_s": max(t), "samples": len(t)}
        for threads, t in samples.items()
        if t
    }
    if len(out) == 2:
        out["ratio_median_2_over_1"] = out["2"]["median_s"] / out["1"]["median_s"]
    return out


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


# The goals of issue 21 for whole commands: name -> (text, bound in s from the row).
COMMAND_GOALS: dict[str, tuple[str, Callable[[dict[str, Any]], float]]] = {
    "ilctrack validate configs/ilc_qp.yaml": ("<= 0.5 s", lambda row: 0.5),
    "ilctrack run configs/ilc_qp.yaml": ("<= 1.0 s", lambda row: 1.0),
    "ilctrack compare (the paper's four)": ("<= 1.5 s", lambda row: 1.5),
    "ilctrack run ilc_pd N=100,000": (
        "<= 2 x work + 0.5 s",
        lambda row: 2 * row["work_median_s"] + 0.5,
    ),
}


def _command_goal(name: str, row: dict[str, Any]) -> tuple[str, str]:
    """(the goal, ``met`` / ``not met`` by the median wall time) of a whole command."""
    if name not in COMMAND_GOALS or row["returncodes"] != [0]:
        return ("", "" if row["returncodes"] == [0] else f"exit {row['returncodes']}")
    text, bound = COMMAND_GOALS[name]
    limit = bound(row)
    return f"{text} ({limit:.2f} s)", "met" if row["wall_median_s"] <= limit else "not met"


def _load_text(load: list[float]) -> str:
    return ", ".join(f"{x:.2f}" for x in load)


def report_markdown(report: dict[str, Any]) -> str:
    """bench.md: the tables of the issue-12 benchmarks, all ratios from this one run."""
    m, load = report["machine"], report["load"]
    lines = [
        "# ilctrack benchmarks",
        "",
        f"Measured by `make bench` on `{m['node']}` ({m['platform']}, {m['cpu_count']} CPUs, "
        f"{m['usable_cpus']} usable), {m['timestamp_utc']}, in {report['bench_wall_s']:.0f} s. "
        f"Load average (1, 5, 15 min) before: {_load_text(load['before'])}; "
        f"after: {_load_text(load['after'])}. Every ratio below is from this one run; on a "
        "machine with more runnable processes than CPUs, times stretch (wall more than CPU).",
        "",
        f"BLAS threads: `{json.dumps(m['thread_env'])}`; pools: `{json.dumps(m['threadpools'])}`",
        "",
        "## Whole commands (issue 21: no fixed cost above the work)",
        "",
        "Each command run as a process, interleaved with the others and with the import "
        "floors (`python -c ...`); `over start` is the median wall time less `python -c "
        "pass`'s; `work` is a run's own `wall_time_s` (build and trial loop; for `compare` "
        "the sum of its four runs'), `fixed` the rest of the process (imports, the folder, "
        "figures). A goal is met when the median wall time is within it.",
        "",
        _row(
            "command", "wall median s", "best s", "CPU median s", "over start s", "work s",
            "fixed s", "goal", "met",
        ),
        _row(*["---"] * 9),
    ]  # fmt: skip
    for name, row in report["commands"].items():
        goal, met = _command_goal(name, row)
        work = f"{row['work_median_s']:.3f}" if "work_median_s" in row else ""
        fixed = f"{row['fixed_cost_s']:.3f}" if "fixed_cost_s" in row else ""
        lines.append(
            _row(
                name,
                f"{row['wall_median_s']:.3f}",
                f"{row['wall_best_s']:.3f}",
                f"{row['cpu_median_s']:.3f}",
                f"{row['over_python_start_s']:.3f}",
                work,
                fixed,
                goal,
                met,
            )
        )
    lines += [
        "",
        f"Load average around these commands: before {_load_text(load['commands_before'])}, "
        f"after {_load_text(load['commands_after'])}.",
        "",
        "## BLAS threads (why the Makefile sets OPENBLAS_NUM_THREADS=1)",
        "",
        "ILC-LQR's SVD of the paper's G_nominal (200 x 200, gesdd), each thread count in its "
        "own process, interleaved:",
        "",
        _row("BLAS threads", "median s", "worst s", "samples"),
        _row(*["---"] * 4),
        *(
            _row(t, f"{r['median_s']:.4f}", f"{r['worst_s']:.4f}", r["samples"])
            for t, r in report.get("blas_threads", {}).items()
            if isinstance(r, dict)
        ),
        "",
        (
            f"2 threads / 1 thread (medians): "
            f"{report['blas_threads']['ratio_median_2_over_1']:.1f}x."
            if "ratio_median_2_over_1" in report.get("blas_threads", {})
            else ""
        ),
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
        "## Small trials and the norm-optimal sweep (issue 21, item 4)",
        "",
        f"`DiscreteStateSpace.simulate`, the paper's N = 100 trial: median "
        f"{report['models']['simulate']['100']['median_s'] * 1e6:.1f} us, best "
        f"{report['models']['simulate']['100']['best_s'] * 1e6:.1f} us (goal <= 30 us). "
        "Against the sample-by-sample Python loop (median / median): "
        + ", ".join(
            f"N = {N}: {row['ratio_loop_over_simulate']['median']:.1f}x"
            for N, row in report["models"]["simulate"].items()
        )
        + ".",
        "",
        f"Norm-optimal ILC update at N = {report['norm_optimal_update']['N']:,} (operator "
        f"path): median {report['norm_optimal_update']['median_s'] * 1e3:.1f} ms, best "
        f"{report['norm_optimal_update']['best_s'] * 1e3:.1f} ms (goal <= 50 ms); its gains, "
        f"once per run: {report['norm_optimal_update']['setup_s']:.2f} s.",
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
    lines += [
        "",
        "## representation: auto, per use of G: a law's setup and 10 updates, dense vs simulated",
        "",
        _row(
            "law",
            "N",
            "dense setup ms",
            "dense update ms",
            "simulated setup ms",
            "simulated update ms",
            "faster",
            "max rel diff",
        ),
        _row(*["---"] * 8),
    ]
    for r in report["representation"].values():
        d, o = r["lifted"], r["operator"]
        lines.append(
            _row(
                r["kind"],
                r["N"],
                f"{d['setup_s'] * 1e3:.2f}",
                f"{d['update_s'] * 1e3:.3f}",
                f"{o['setup_s'] * 1e3:.2f}",
                f"{o['update_s'] * 1e3:.3f}",
                r["faster"],
                f"{r['max_rel_diff_plan']:.1e}",
            )
        )
    con = report["constrained_ilc"]
    lines += [
        "",
        "## Constrained ILC: one update (limits active) per solver",
        "",
        _row(
            "case",
            "solver",
            "setup s",
            "update median ms",
            "update best ms",
            "update CPU ms",
            "max diff u",
            "max diff G u",
        ),
        _row(*["---"] * 8),
    ]
    for case, row in con["update"].items():
        for solver, v in row.items():
            if solver == "load_average":
                continue
            diffs = [v[k] for k in v if k.startswith("max_abs_diff")]
            lines.append(
                _row(
                    case,
                    solver,
                    f"{v['setup_s']:.3f}",
                    f"{v['update_median_s'] * 1e3:.2f}",
                    f"{v['update_best_s'] * 1e3:.2f}",
                    f"{v['update_cpu_s'] * 1e3:.2f}",
                    f"{diffs[0]:.1e}",
                    f"{diffs[1]:.1e}",
                )
            )
    lines += [
        "",
        f"Whole 10-update runs, daqp against sparse (solver auto's rule: "
        f"`{json.dumps(con['dense_max_inputs'])}` lifted inputs):",
        "",
        _row("case", "daqp s", "sparse s", "daqp status", "sparse status"),
        _row(*["---"] * 5),
    ]
    for case, row in con["runs"].items():
        lines.append(
            _row(
                case,
                f"{row['daqp']['run_s']:.3f}",
                f"{row['sparse']['run_s']:.3f}",
                row["daqp"]["status"],
                row["sparse"]["status"],
            )
        )
    lines += [
        "",
        "Long trials, solver sparse, whole runs (trial simulation and everything else included):",
        "",
        _row("case", "updates", "status", "run s", "run CPU s", "load"),
        _row(*["---"] * 6),
    ]
    for case, row in con.get("long_runs", {}).items():
        lines.append(
            _row(
                case,
                row["updates"],
                row["status"],
                f"{row['run_s']:.2f}",
                f"{row['run_cpu_s']:.2f}",
                f"{row['load_average'][0]:.1f}",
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
        "`python -m ilctrack.paper.figures` (what make reproduce-paper runs): "
        f"{rp['paper_s']:.2f} s (rc {rp['returncode']}); `ilctrack --help`: {rp['help_s']:.2f} s",
        "",
        f"load average at the end: {_load_text(report['load']['after'])}; "
        f"bench time {report['bench_wall_s']:.0f} s",
        "## A nonlinear pendulum (kind: ode), configs/pendulum_ilc_qp.yaml",
        "",
        "| G held as | plant trial (RK4) | linearisation | ILC-QP update incl. linearisation |",
        "|---|---|---|---|",
        *(
            _row(
                f"{kind} (N = {report['nonlinear']['N']})",
                *(
                    f"{report['nonlinear'][kind][name]['median_s'] * 1e3:.2f} ms"
                    for name in ("plant_trial", "linearise", "ilc_qp_update")
                ),
            )
            for kind in ("lifted", "operator")
        ),
        "",
        *(_nonlinear_mpc_markdown(report["nonlinear_mpc"]) if "nonlinear_mpc" in report else []),
        *_arm_lines(report["nonlinear"].get("arm")),
        *([bench_session.markdown(report["learn_step"]), ""] if "learn_step" in report else []),
        f"load average at the end: {os.getloadavg()}; bench time {report['bench_wall_s']:.0f} s",
        "",
    ]
    return "\n".join(lines)


def _nonlinear_mpc_markdown(nl: dict[str, Any]) -> list[str]:
    def us(timing: dict[str, Any]) -> str:
        return f"{timing['median_s'] * 1e6:.0f} us"

    def how(row: dict[str, Any]) -> str:
        return " (compile)" if row.get("compiled") else " (jit)" if row["jit"] else ""

    def part(row: dict[str, Any], name: str) -> str:
        return us(row[name]) if name in row else "-"

    rows = [
        _row(
            f"{row['substeps']}{how(row)}",
            us(row["sl_step"]),
            "met" if row.get("met") else "not met",
            *(part(row, name) for name in ("linearisation", "condensing", "qp")),
            part(row, "compiled_call"),
            f"{row['nlp_step']['median_s'] * 1e3:.1f} ms",
            f"{row['nlp_over_sl']['median']:.3g}",
        )
        for row in nl.values()
        if isinstance(row, dict)
    ]
    return [
        f"## MPC on a nonlinear model: the arm at dt {nl['dt'] * 1e3:g} ms, "
        f"horizon {nl['horizon']}",
        "",
        "Successive linearisation (one step, and its parts) against the NLP backend (IPOPT, "
        "warm); goal: a step below 200 us.",
        "",
        "| RK4 substeps | SL step | below 200 us | linearisation (mapped) | condensing | QP "
        "| compiled call | NLP step | NLP / SL |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"load average before / after: {_load_text(nl['load_before'])} / "
        f"{_load_text(nl['load_after'])}",
        "",
    ]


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
        "node": platform.node(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": len(os.sched_getaffinity(0)),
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
    no = report["norm_optimal_update"]
    add(f"norm-optimal update N={no['N']}", no, f"setup {_fmt(no['setup_s']).strip()} once")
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


def _arm_lines(arm: dict[str, Any] | None) -> list[str]:
    if arm is None or "rows" not in arm:
        return []
    target_ms = arm["target_update_s"] * 1e3
    lines = [
        f"## The arm (configs/arm_ilc_qp.yaml) at N = {arm['N']}, dt = {arm['dt']:g} s",
        "",
        "| RK4 substeps | model | plant trial | linearisation | ILC-QP update from rest "
        "| ILC-QP update, late | first process (compile) | second process (cache) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in arm["rows"]:
        ms = {k: row[k]["median_s"] * 1e3 for k in ("plant_trial", "linearise")}
        first, late = (
            row[k]["median_s"] * 1e3 for k in ("ilc_qp_first_update", "ilc_qp_late_update")
        )
        newton = row["newton"]
        processes = row.get("processes")
        first_process = second_process = "-"
        if processes:
            first_process, second_process = (
                f"{sum(processes[k].values()):.1f} s"
                for k in ("first_with_compile", "second_from_cache")
            )
        lines.append(
            _row(
                f"{row['substeps']}",
                "compiled" if row["compiled"] else "interpreted",
                f"{ms['plant_trial']:.1f} ms",
                f"{ms['linearise']:.1f} ms",
                f"{first:.0f} ms ({newton['first']['model_newton_steps']:.0f} Newton steps, "
                f"{newton['first']['model_linearisations']:.0f} linearisations)",
                f"{late:.0f} ms ({newton['late']['model_newton_steps']:.0f} steps, "
                f"{newton['late']['model_linearisations']:.0f} linearisations)",
                first_process,
                second_process,
            )
        )
    meeting = [
        f"{'compiled' if row['compiled'] else 'interpreted'} at {row['substeps']} substeps "
        f"({row['ilc_qp_late_update']['median_s'] * 1e3:.0f} ms)"
        for row in arm["rows"]
        if row["ilc_qp_late_update"]["median_s"] * 1e3 <= target_ms
    ]
    lines += [
        "",
        f"target: a (late) update below {target_ms:.0f} ms: "
        + (f"met by {', '.join(meeting)}" if meeting else "not met")
        + "; the processes' times are a fresh process's build, first plant trial and first "
        "linearisation",
        "",
    ]
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench.json"))
    parser.add_argument("--repeats", type=int, default=5, help="samples per measurement")
    parser.add_argument(
        "--experiment-repeats", type=int, default=3, help="samples per run_experiment"
    )
    parser.add_argument("--command-repeats", type=int, default=5, help="runs of each whole command")
    args = parser.parse_args(argv)

    start = time.perf_counter()
    # The load is part of every number here (a shared machine): recorded before and after.
    load = {"before": list(os.getloadavg())}
    report: dict[str, Any] = {"machine": machine(), "seed": SEED, "load": load}
    load["commands_before"] = list(os.getloadavg())
    report["commands"] = bench_commands(args.command_repeats)
    load["commands_after"] = list(os.getloadavg())
    report["blas_threads"] = bench_blas_threads()
    report["models"] = bench_models(args.repeats)
    report["mpc_step"] = bench_mpc(args.repeats)
    report["mpc_backends"] = bench_mpc_backends()
    report["mpc_variants"] = bench_mpc_variants()
    report["qp_solvers"] = bench_qp_solvers()
    report["ilc_qp_update"] = bench_ilc_qp(args.repeats)
    report["lqr_gain"] = bench_lqr_gain(args.repeats)
    report["nonlinear"] = bench_nonlinear(args.repeats)
    report["nonlinear_mpc"] = bench_nonlinear_mpc(args.repeats)
    report["lqr_svd_vs_dare"] = bench_lqr_svd_vs_dare()
    report["norm_optimal_update"] = bench_norm_optimal_update()
    report["ilc_scaling"] = bench_ilc_scaling()
    report["representation"] = bench_representation()
    report["constrained_ilc"] = bench_constrained()
    report["run_experiment"] = bench_experiments(args.experiment_repeats)
    report["reproduce_paper"] = bench_reproduce_paper()
    report["learn_step"] = bench_session.bench_learn_step()
    report["bench_wall_s"] = time.perf_counter() - start
    load["after"] = list(os.getloadavg())

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    scaling_figure(report["ilc_scaling"], args.out.with_name("ilc_scaling.png"))
    args.out.with_name("bench.md").write_text(report_markdown(report))
    print(table(report))
    print(f"wrote {args.out}, bench.md and ilc_scaling.png beside it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
