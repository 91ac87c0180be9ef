"""Shared helpers: the paper's configs, plants of other shapes, config files on disk."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from ilctrack.config import ExperimentConfig
from ilctrack.load import apply_override, validate
from ilctrack.paper import paper_config


def make_config(kind: str, *overrides: str, **top) -> ExperimentConfig:
    """The paper's experiment for ``kind`` with ``--set``-style overrides."""
    data = copy.deepcopy(paper_config(kind))
    data.update(top)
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
