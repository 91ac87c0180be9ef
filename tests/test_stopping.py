"""The stopping rule (ilctrack.experiment.stopping) as a pure function, and in runs: a
transient rise of PD-type ILC is not "diverged", a geometric growth is, early."""

import math

import numpy as np
import pytest

from ilctrack.experiment.runner import run_experiment
from ilctrack.experiment.stopping import DEFAULT_GROWTH_WINDOW, RunStatus, stop_status
from tests.conftest import make_config, shipped, velocity_gain_plant

RULE = {"tolerance": 0.01, "divergence_factor": 1e6, "growth_window": DEFAULT_GROWTH_WINDOW}


def first_stop(errors, **rule):
    """The trial at which the rule stops a run with these errors, and its status."""
    for k in range(1, len(errors) + 1):
        status, message = stop_status(errors[:k], **{**RULE, **rule})
        if status is not None:
            return k - 1, status, message
    return None, None, ""


def test_geometric_growth_stops_after_the_window():
    errors = [0.5 * 1.3**k for k in range(40)]
    k, status, message = first_stop(errors)
    assert (k, status) == (DEFAULT_GROWTH_WINDOW, RunStatus.DIVERGED)
    assert message.startswith(f"sustained growth: the error rose at each of the last {k}")
    assert f"{1.3**k:.3g} times the first" in message


def test_a_rise_that_turns_before_the_window_is_not_divergence():
    # up for window - 1 trials (far above the first), then down: a transient
    w = DEFAULT_GROWTH_WINDOW
    errors = [1.0 * 2**k for k in range(w)] + [2.0 ** (w - 1) * 0.9**j for j in range(1, 200)]
    k, status, _ = first_stop(errors)
    assert status in (None, RunStatus.CONVERGED)


def test_rises_below_the_first_error_are_not_divergence():
    errors = [1.0, 0.01 * 1.0001] + [0.011 * 1.01**k for k in range(30)]
    assert first_stop(errors, tolerance=1e-9)[1] is None


def test_the_bound_and_non_finite_errors():
    assert first_stop([1.0, 2e6], growth_window=0)[1] == RunStatus.DIVERGED
    assert "exceeded the bound 1e+06" in first_stop([1.0, 2e6], growth_window=0)[2]
    assert first_stop([1.0, math.inf])[1] == RunStatus.DIVERGED
    assert first_stop([math.nan])[:2] == (0, RunStatus.DIVERGED)
    assert first_stop([1.0, 0.5, 0.009])[:2] == (2, RunStatus.CONVERGED)


def test_growth_window_zero_and_controllers_that_do_not_learn():
    errors = [1.0 * 1.5**k for k in range(30)]
    assert first_stop(errors, growth_window=0)[1] is None
    assert first_stop(errors, learns=False)[1] is None
    assert first_stop(errors + [math.nan], learns=False)[1] == RunStatus.DIVERGED


def test_the_rule_needs_a_trial():
    with pytest.raises(ValueError):
        stop_status([], **RULE)


def test_the_issues_pd_run_is_not_declared_diverged():
    """configs/ilc_pd.yaml at velocity gain 0.75: its error rises for 7 trials in a row to
    1.8 times the first trial's (2.2 times at its peak), then learns: converged in 449
    updates (measured with growth_window 0, the same run)."""
    cfg = shipped(
        "ilc_pd",
        "plant.A.0.1=0.75",
        "plant.A.2.3=0.75",
        "controller.max_iterations=1000",
    )
    result = run_experiment(cfg)
    assert result.status == "converged" and result.iterations == 449


@pytest.mark.parametrize("gain", [2.1, 2.5])
def test_qp_divergence_is_still_caught_well_before_50_updates(gain):
    result = run_experiment(make_config("ilc_qp", plant=velocity_gain_plant(gain)))
    history = np.asarray(result.error_history)
    np.testing.assert_allclose(history[1:] / history[:-1], gain - 1, rtol=1e-6)
    assert result.status == "diverged" and len(history) - 1 == DEFAULT_GROWTH_WINDOW
