"""Every config shipped for the real-conditions laws and options validates, and uses them."""

from pathlib import Path

import pytest

from ilctrack.config.load import load_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"

WHAT = {
    "constrained": lambda c: c.controller.kind == "ilc_constrained" and c.input_limits[1] == 0.9,
    "constrained_qp": lambda c: c.controller.kind == "ilc_qp" and c.input_limits[1] == 0.9,
    "constrained_rate": lambda c: c.controller.rate_limit and c.controller.output_limits,
    "ilc_norm_optimal": lambda c: c.controller.kind == "ilc_norm_optimal",
    "ilc_gradient": lambda c: c.controller.kind == "ilc_gradient",
    "ilc_mf_safeguarded": lambda c: c.controller.step == "bb_safeguarded",
    "ilc_mf_fixed": lambda c: c.controller.step == "fixed",
    "ilc_mf_noisy": lambda c: (
        c.controller.free_response == "differential" and c.disturbance.measurement_noise is not None
    ),
    "noisy": lambda c: c.disturbance.measurement_noise.sigma == 0.002,
    "noisy_gain": lambda c: c.controller.learning_gain == 0.5,
    "disturbed": lambda c: all(
        getattr(c.disturbance, f) is not None
        for f in ("measurement_noise", "repeating", "trial_varying", "initial_state")
    ),
    "disturbed_samples": lambda c: c.disturbance.repeating.kind == "samples",
    "servo_noisy": lambda c: c.steps == 470 and c.dt == 0.02,
    "servo_noisy_filtered": lambda c: c.controller.q_filter.cutoff_hz == 4.0,
}


@pytest.mark.parametrize("name", sorted(WHAT))
def test_config_validates_and_uses_its_feature(name, monkeypatch):
    monkeypatch.chdir(CONFIGS.parent)  # disturbed_samples reads configs/... from the root
    assert WHAT[name](load_config(CONFIGS / f"{name}.yaml"))
