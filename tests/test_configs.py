"""The shipped configs are the paper's setup; the schema reads them as documented."""

from pathlib import Path

import numpy as np
import pytest

from ilctrack.config.experiment import ExperimentConfig
from ilctrack.config.load import load_config, validate
from ilctrack.core.numerics import weight_matrix
from ilctrack.paper.configs import CONTROLLERS, paper_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.mark.parametrize("kind", sorted(CONTROLLERS))
def test_shipped_config_is_the_paper_setup(kind):
    shipped = load_config(CONFIGS / f"{kind}.yaml")
    assert shipped == validate(paper_config(kind), "paper")
    assert shipped.steps == 100 and shipped.controller.kind == kind


def test_defaults_are_the_papers():
    cfg = load_config(CONFIGS / "mpc.yaml")
    assert (cfg.controller.horizon, cfg.controller.Q, cfg.controller.R) == (20, 10.0, 0.1)
    assert [wp.position for wp in cfg.collocation.waypoints] == [[-1, 1], [-2, 0], [-1, -1]]
    assert cfg.initial_state().tolist() == [0, 0, 0, 0]


def test_weights_as_scalar_block_or_lifted():
    assert (weight_matrix(2.0, 2, 3) == 2 * np.eye(6)).all()
    block = weight_matrix([[1.0, 0.5], [0.5, 2.0]], 2, 3)
    assert block.shape == (6, 6) and block[2, 3] == 0.5 and block[0, 2] == 0


def test_yaml_exponents_without_a_dot_are_numbers(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(
        (CONFIGS / "ilc_qp.yaml").read_text().replace("tolerance: 0.01", "tolerance: 1e-3")
    )
    assert load_config(path).controller.tolerance == 1e-3


def test_any_lti_plant_size_is_accepted():
    data = paper_config("ilc_qp")
    data.update(
        plant={"A": [[0, 1, 0], [0, 0, 1], [-1, -2, -2]], "B": [[0], [0], [1]], "C": [[1, 0, 0]]},
        nominal={"A": [[0, 1, 0], [0, 0, 1], [-1, -2, -2]], "B": [[0], [0], [1]], "C": [[1, 0, 0]]},
        x0=None,
        reference={"kind": "samples", "values": [[0.1]] * 100},
    )
    data["controller"]["init"] = "zeros"
    del data["signals"]  # the paper's names are for 2 outputs and 2 inputs
    cfg = ExperimentConfig.model_validate(data)
    assert cfg.plant.dims() == (3, 1, 1)


def test_committed_schema_is_current():
    # docs/config.schema.json serves editors (configs/*.yaml point at it); `ilctrack schema`
    # regenerates it.
    import json

    committed = json.loads((CONFIGS.parent / "docs" / "config.schema.json").read_text())
    assert committed == ExperimentConfig.model_json_schema()


def test_committed_config_reference_is_current():
    # docs/config-reference.md is generated from the schema: `ilctrack schema --markdown`
    from ilctrack.config.reference_doc import config_reference_markdown

    committed = (CONFIGS.parent / "docs" / "config-reference.md").read_text()
    assert committed == config_reference_markdown()


def test_every_schema_part_has_a_readable_name():
    # A law's config class gets its own name (ILCQPConfig), not a module path in the docs.
    defs = ExperimentConfig.model_json_schema()["$defs"]
    assert all("__" not in name for name in defs), sorted(defs)
    reference = (CONFIGS.parent / "docs" / "config-reference.md").read_text()
    for field in ("tolerance", "growth_window", "kp", "horizon", "waypoints"):
        assert f"| `{field}` |" in reference


def test_a_transfer_function_model_equals_the_same_model_in_state_space():
    # 1 / s^2 per axis is the paper's double integrator; 0.8 / s^2 its plant (velocity gain)
    from ilctrack.experiment.runner import run_experiment
    from tests.conftest import make_config

    def tf(gain):
        zero = [[0.0], [1.0]]
        return {
            "kind": "tf",
            "num": [[[gain], [0.0]], [[0.0], [gain]]],
            "den": [[[1.0, 0.0, 0.0], zero[0] + [1.0]], [zero[0] + [1.0], [1.0, 0.0, 0.0]]],
        }

    ss_run = run_experiment(make_config("ilc_qp"))
    tf_cfg = make_config("ilc_qp", plant=tf(0.8), nominal=tf(1.0), x0=None)
    assert tf_cfg.nominal.dims() == (4, 2, 2)
    tf_run = run_experiment(tf_cfg)
    np.testing.assert_allclose(tf_run.error_history, ss_run.error_history, rtol=1e-9)


def test_models_from_python_control_equal_the_yaml_ones():
    control = pytest.importorskip("control")
    import ilctrack
    from ilctrack.experiment.runner import run_experiment
    from tests.conftest import make_config

    s = control.tf("s")
    # SISO mass-spring-damper, continuous, as a TransferFunction and as a StateSpace
    msd = 1 / (2.0 * s**2 + 0.5 * s + 3.0)
    as_tf = ilctrack.model_from_control(msd)
    as_ss = ilctrack.model_from_control(control.ss(msd))
    reference = {"kind": "samples", "values": np.sin(np.linspace(0.1, 3, 100))[:, None].tolist()}
    runs = []
    for model in (as_tf, as_ss):
        cfg = make_config(
            "ilc_qp",
            "controller.init=zeros",
            plant=model,
            nominal=model,
            x0=None,
            reference=reference,
        )
        runs.append(run_experiment(cfg))
    np.testing.assert_allclose(runs[0].outputs[0], runs[1].outputs[0], atol=1e-12)
    # and the YAML form of the same state space gives the same first trial
    A, B, C = (np.asarray(as_ss[k]) for k in "ABC")
    yaml_model = {"A": A.tolist(), "B": B.tolist(), "C": C.tolist()}
    cfg = make_config(
        "ilc_qp",
        "controller.init=zeros",
        plant=yaml_model,
        nominal=yaml_model,
        x0=None,
        reference=reference,
    )
    np.testing.assert_allclose(run_experiment(cfg).error_history, runs[1].error_history, rtol=1e-9)
    # a discrete model keeps its dt, which must be the config's
    discrete = ilctrack.model_from_control(control.c2d(control.ss(msd), 0.1))
    assert discrete["dt"] == 0.1
    cfg = make_config(
        "ilc_qp",
        "controller.init=zeros",
        plant=discrete,
        nominal=discrete,
        x0=None,
        reference=reference,
    )
    np.testing.assert_allclose(run_experiment(cfg).outputs[0], runs[1].outputs[0], atol=1e-9)
    from ilctrack.config.load import ConfigError

    with pytest.raises(ConfigError, match="plant.dt: a discrete-time model sampled at 0.1 s"):
        make_config(
            "ilc_qp",
            "controller.init=zeros",
            "dt=0.05",
            "duration=5.0",
            plant=discrete,
            nominal=discrete,
            x0=None,
            reference=reference,
        )
    # direct feedthrough is refused with the reason
    with pytest.raises(ConfigError, match="direct feedthrough"):
        make_config(
            "ilc_qp",
            plant=ilctrack.model_from_control(control.ss(msd + 1)),
            nominal=as_ss,
            x0=None,
            reference=reference,
        )


def test_every_shipped_config_validates_again_from_its_dump():
    """A run writes its resolved config (config.yaml); it must validate to the same
    config, nested law sections (mpc_ilc's mpc and learning) included."""
    for path in sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml")):
        if path.name.startswith("sweep_"):
            continue
        cfg = load_config(path)
        assert validate(cfg.model_dump(mode="json"), path.name) == cfg, path.name
