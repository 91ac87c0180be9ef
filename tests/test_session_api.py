"""The in-process learning session (ilctrack.Session) and ilctrack.run(config, source=...):
a machine written apart from ilctrack (numpy and scipy only, the plant's own ZOH by
scipy.linalg.expm) drives the one trial loop to the same history as `ilctrack run`."""

import numpy as np
import pytest
import scipy.linalg

import ilctrack
from ilctrack.experiment.loop import LoopError


class Machine:
    """A 2-D double integrator whose velocity responds with gain ``gain`` (the paper's
    plant at 0.8), sampled at dt with a zero-order hold; y[k] is the position after u[k]."""

    def __init__(self, gain: float, dt: float = 0.1, x0=(0.0, 0.0, 0.0, 0.0)) -> None:
        A = np.zeros((4, 4))
        A[0, 1] = A[2, 3] = gain
        B = np.zeros((4, 2))
        B[1, 0] = B[3, 1] = 1.0
        block = scipy.linalg.expm(np.block([[A, B], [np.zeros((2, 6))]]) * dt)
        self.Ad, self.Bd = block[:4, :4], block[:4, 4:]
        self.C = np.zeros((2, 4))
        self.C[0, 0] = self.C[1, 2] = 1.0
        self.x0 = np.asarray(x0, dtype=float)
        self.ninputs, self.noutputs, self.trials = 2, 2, 0

    def run(self, u):
        self.trials += 1
        x, ys = self.x0.copy(), []
        for uk in u:
            x = self.Ad @ x + self.Bd @ uk
            ys.append(self.C @ x)
        return np.array(ys)

    def run_closed_loop(self, policy, N):
        self.trials += 1
        policy.reset()
        x, us, ys = self.x0.copy(), [], []
        measures_output = getattr(policy, "measures", "state") == "output"
        for k in range(N):
            seen = (ys[-1] if ys else None) if measures_output else x
            u = np.asarray(policy(k, seen), dtype=float)
            x = self.Ad @ x + self.Bd @ u
            us.append(u)
            ys.append(self.C @ x)
        return np.array(us), np.array(ys)


def config(*overrides):
    return ilctrack.load_config("configs/ilc_qp.yaml", overrides=list(overrides))


@pytest.mark.parametrize(
    "overrides",
    [
        ("controller.learning_gain=0.5", "plant.A.0.1=0.7", "plant.A.2.3=0.7"),
        ("controller.kind=ilc_mf", "controller.max_iterations=6", "controller.step=bb_safeguarded"),
        ("controller.q_filter={cutoff_hz: 1.5}", "controller.learning_gain=0.7"),
    ],
    ids=["qp-gain", "mf-safeguarded", "qp-filtered"],
)
def test_a_session_driven_from_python_equals_run(overrides):
    cfg = config(*overrides)
    gain = cfg.plant.A[0][1]
    expected = ilctrack.run(cfg)
    session = ilctrack.Session(cfg)
    machine = Machine(gain)
    kinds = []
    while not session.done:
        ask = session.ask()
        kinds.append(ask.kind)
        session.tell(machine.run(ask.plan))
    assert session.status == expected.status.value
    np.testing.assert_allclose(session.errors, expected.error_history, rtol=1e-9)
    result = session.result()
    assert result.plant_trials == expected.plant_trials == machine.trials
    # the machine rounds apart from the simulated plant (1e-11); BB steps magnify it
    np.testing.assert_allclose(result.inputs[-1], expected.inputs[-1], rtol=1e-7, atol=1e-9)
    assert session.ask() is None
    with pytest.raises(LoopError, match="nothing is waiting"):
        session.tell(np.zeros((100, 2)))
    if "ilc_mf" in " ".join(overrides):
        assert {"time_reversed_error", "gradient_direction"} <= set(kinds)


def test_run_with_a_source_written_apart_equals_the_simulated_plant():
    # an open-loop law and a closed-loop one (mpc_ilc: policies run on the source)
    for cfg in (
        config("controller.learning_gain=0.5"),
        ilctrack.load_config("configs/mpc_ilc.yaml"),
    ):
        expected = ilctrack.run(cfg)
        result = ilctrack.run(cfg, source=Machine(0.8))
        assert result.status == expected.status
        np.testing.assert_allclose(result.error_history, expected.error_history, rtol=1e-9)
        assert result.plant_trials == expected.plant_trials


def test_a_closed_loop_session_is_told_the_input_it_applied():
    cfg = ilctrack.load_config("configs/mpc_ilc.yaml")
    expected = ilctrack.run(cfg)
    session, machine = ilctrack.Session(cfg), Machine(0.8)
    ask = session.ask()
    with pytest.raises(LoopError, match="the input it applied"):
        session.tell(np.zeros((100, 2)))
    while not session.done:
        ask = session.ask()
        u, y = machine.run_closed_loop(ask.plan, 100)
        session.tell(y, u=u)
    np.testing.assert_allclose(session.errors, expected.error_history, rtol=1e-9)


def test_a_held_input_waits_for_a_decision_and_the_trial_is_kept():
    cfg = config("input_limits=[-0.5, 0.5]", "controller.init=zeros")
    session, machine = ilctrack.Session(cfg), Machine(0.8)
    session.tell(machine.run(session.ask().plan))
    assert session.ask() is None and "input_limits [-0.5, 0.5]" in session.held
    assert len(session.errors) == 1 and not session.done
    with pytest.raises(LoopError, match="still leaves"):
        session.release(action="run")
    session.release(action="clip")
    ask = session.ask()
    assert ask.trial == 1 and np.abs(ask.plan).max() == pytest.approx(0.5)
    # the clipped input is what the law learns from: the trial records it
    session.tell(machine.run(ask.plan))
    np.testing.assert_array_equal(session.result().inputs[-1], ask.plan)


def test_a_non_finite_plan_is_never_asked_for():
    # a machine that answers with 1e308 everywhere: ILC-QP's next input overflows to inf
    session = ilctrack.Session(config())
    session.tell(np.full((100, 2), 1e308))
    assert session.done and session.status == "diverged" and session.ask() is None
    session = ilctrack.Session(config("controller.norm=2"))
    session.tell(np.full((100, 2), 1e200))
    assert session.done and session.ask() is None
    assert all(np.isfinite(u).all() for u in session.result().inputs)


def test_going_on_after_the_run_stopped_is_an_explicit_choice():
    cfg = config("controller.max_iterations=1")
    session, machine = ilctrack.Session(cfg), Machine(0.8)
    while not session.done:
        session.tell(machine.run(session.ask().plan))
    assert session.status == "max_iterations" and len(session.errors) == 2
    session.go_on(2)
    while not session.done:
        session.tell(machine.run(session.ask().plan))
    np.testing.assert_allclose(session.errors, [0.4, 0.08, 0.016, 0.0032], rtol=1e-9)


def test_the_session_example_runs_and_prints_what_it_says(capsys, monkeypatch):
    from tests.conftest import ROOT, page_with

    heading = "### From Python: a machine driven by your own code"  # docs/usage.md
    block = page_with(heading).split(heading)[1]
    code = block.split("```python")[1].split("```")[0]
    monkeypatch.chdir(ROOT)
    exec(compile(code, "docs/usage.md", "exec"), {})
    printed = capsys.readouterr().out
    status, errors = printed.split(" ", 1)
    assert status == "converged"
    np.testing.assert_allclose(eval(errors), [0.4, 0.24, 0.144], rtol=1e-9)
