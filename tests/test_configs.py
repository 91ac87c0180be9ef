"""The shipped configs are the paper's setup; the schema reads them as documented."""

from pathlib import Path

import numpy as np
import pytest

from ilctrack.config import ExperimentConfig
from ilctrack.load import load_config, validate
from ilctrack.numerics import weight_matrix
from ilctrack.paper import CONTROLLERS, paper_config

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
    from ilctrack.reference_doc import config_reference_markdown

    committed = (CONFIGS.parent / "docs" / "config-reference.md").read_text()
    assert committed == config_reference_markdown()


def test_every_schema_part_has_a_readable_name():
    # A law's config class gets its own name (ILCQPConfig), not a module path in the docs.
    defs = ExperimentConfig.model_json_schema()["$defs"]
    assert all("__" not in name for name in defs), sorted(defs)
    reference = (CONFIGS.parent / "docs" / "config-reference.md").read_text()
    for field in ("tolerance", "growth_window", "kp", "horizon", "waypoints"):
        assert f"| `{field}` |" in reference
