"""Shared helpers: the paper's configs, plants of other shapes, config files on disk."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from ilctrack.config.experiment import ExperimentConfig
from ilctrack.config.load import apply_override, validate
from ilctrack.paper.configs import paper_config


def make_config(kind: str, *overrides: str, **top) -> ExperimentConfig:
    """The paper's experiment for ``kind`` with ``--set``-style overrides."""
    data = copy.deepcopy(paper_config(kind))
    data.update(top)
    if any(o.startswith(("plant.", "nominal.")) for o in overrides) or {"plant", "nominal"} & set(
        top
    ):
        data.pop("signals")  # names and units of the paper's 2-D position and acceleration
    for override in overrides:
        apply_override(data, override)
    return validate(data, "test")


def velocity_gain_plant(gain: float) -> dict:
    """The paper's plant (eq. 10) with another velocity gain (0.8 in the paper)."""
    A = [[0, gain, 0, 0], [0, 0, 0, 0], [0, 0, 0, gain], [0, 0, 0, 0]]
    return {"A": A, "B": [[0, 0], [1, 0], [0, 0], [0, 1]], "C": [[1, 0, 0, 0], [0, 0, 1, 0]]}


def random_plant(rng: np.random.Generator, n: int, m: int, p: int) -> dict:
    """A random stable-ish continuous LTI plant as a config mapping."""
    A = rng.normal(size=(n, n))
    A -= (np.max(np.linalg.eigvals(A).real) + 0.5) * np.eye(n)
    return {
        "A": A.round(6).tolist(),
        "B": rng.normal(size=(n, m)).round(6).tolist(),
        "C": rng.normal(size=(p, n)).round(6).tolist(),
    }


@pytest.fixture
def write_config(tmp_path: Path):
    """Write a mapping (or raw text) as a config file and return its path."""

    def write(data: dict | str, name: str = "config.yaml") -> Path:
        path = tmp_path / name
        path.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
        return path

    return write


def build(cfg: ExperimentConfig):
    """The problem a controller sees and the simulated plant of ``cfg``."""
    from ilctrack.experiment.build import build_experiment
    from ilctrack.experiment.plant import SimulatedPlant

    experiment = build_experiment(cfg)
    return experiment.problem, SimulatedPlant(experiment.plant_model, experiment.problem.x0)


def discretize(model_cfg, dt: float):
    """The ZOH discretisation of a config's model, computed apart from ilctrack.experiment.build."""
    from ilctrack.core.models import StateSpace

    A, B, C = (np.asarray(M, dtype=float) for M in (model_cfg.A, model_cfg.B, model_cfg.C))
    return StateSpace(A=A, B=B, C=C).discretize(dt)


def make_law(cfg: ExperimentConfig):
    """The controller of ``cfg`` built on its problem, as the runner builds it."""
    from ilctrack.controllers import REGISTRY

    problem, _ = build(cfg)
    return REGISTRY[cfg.controller.kind].build(cfg.controller, problem)


def one_update(law, u, e, plant=None, state=None):
    """One update of ``law`` from input ``u`` and error ``e``: the experiments it requests
    run on ``plant``. Returns the :class:`~ilctrack.controllers.base.Update`."""
    from ilctrack.core.protocol import Trial
    from ilctrack.experiment.loop import one_update as update_once

    if state is None:
        state = law.start()[1]
    trial = Trial(u=u, y=np.full_like(e, np.nan), e=e)
    return update_once(law, state, trial, None if plant is None else plant.run)


CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def shipped(name: str, *overrides: str) -> ExperimentConfig:
    """The shipped ``configs/<name>.yaml``, resolved, with ``--set``-style overrides."""
    from ilctrack.config.load import load_config

    data = load_config(CONFIGS / f"{name}.yaml").model_dump(mode="json")
    for override in overrides:
        apply_override(data, override)
    return validate(data, "test")


ROOT = CONFIGS.parent
DOC_PAGES = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))


def page_with(marker: str) -> str:
    """The text of the one page of README.md and docs/*.md that contains ``marker``.

    Tests that hold the documentation to the program find a block or a number by what it
    says, not by which page it sits on; a marker on no page, or on two, fails here."""
    pages = [(path, path.read_text()) for path in DOC_PAGES]
    found = [(path, text) for path, text in pages if marker in text]
    names = [str(path.relative_to(ROOT)) for path, _ in found]
    assert len(found) == 1, f"{marker!r} is on {len(found)} pages {names}, not one"
    return found[0][1]
