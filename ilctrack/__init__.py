"""ilctrack: trajectory tracking with MPC and iterative learning control under model
mismatch. The public Python API (keyword-only arguments; nothing here chooses a
matplotlib backend)::

    import ilctrack
    cfg = ilctrack.load_config("configs/ilc_qp.yaml", overrides=["controller.tolerance=1e-4"])
    result = ilctrack.run(cfg)              # RunResult: every trial, t_u, t_y, .plot()
    table = ilctrack.compare([cfg, ...])    # Comparison: .rows, .markdown(), .plot()
    report = ilctrack.check_contraction(cfg)  # the law's own verdict; eq. 47 beside it
    ilctrack.laws()                         # every registered controller kind
    session = ilctrack.Session(cfg)         # a machine driven from Python: ask(), tell(y)
    pendulum = ilctrack.ode_model(f, h, states=["theta", "omega"], inputs=["tau"])

Imports are lazy, so that ``import ilctrack`` (and the command line's start) stays cheap.
"""

from __future__ import annotations

# Nothing is imported at the top: the program's start (ilctrack.__main__) runs this
# file before it can catch a Ctrl-C, so it must be next to instant.
TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing

if TYPE_CHECKING:
    from typing import Any

    from ilctrack.config.experiment import ExperimentConfig
    from ilctrack.controllers.base import LawSpec
    from ilctrack.criterion.contraction import ContractionReport
    from ilctrack.experiment.runner import RunResult
    from ilctrack.results.comparison import Comparison

__all__ = [
    "Session",
    "__version__",
    "check_contraction",
    "compare",
    "laws",
    "load_config",
    "model_from_control",
    "ode_model",
    "run",
]


def __getattr__(name: str) -> Any:
    # __version__ on first use: importlib.metadata is not free, and the program's start
    # (ilctrack.__main__) imports this package before it can catch a Ctrl-C.
    if name == "Session":  # a learning session driven from Python: ask, tell
        from ilctrack.sessions.inprocess import Session

        return Session
    if name == "__version__":
        from importlib import metadata

        try:
            return metadata.version("ilctrack")
        except metadata.PackageNotFoundError:  # a source tree that is not installed
            return "0+unknown"
    raise AttributeError(f"module 'ilctrack' has no attribute {name!r}")


def load_config(source: Any, *, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    """A validated config from a YAML file (path) or a mapping, with ``--set``-style
    ``overrides`` (``"controller.tolerance=1e-4"``). Raises ``ilctrack.config.load.ConfigError``
    (a ValueError) with a one-line message naming the field."""
    from pathlib import Path

    from ilctrack.config.load import (
        ConfigError,
        apply_overrides,
        check_data_size,
        check_overrides,
        validate,
    )
    from ilctrack.config.load import load_config as _load_file

    overrides = check_overrides(overrides)
    if isinstance(source, str | Path):
        return _load_file(source, overrides)
    if not isinstance(source, dict):
        raise TypeError(f"load_config takes a path or a mapping, got {type(source).__name__}")
    import copy

    check_data_size(source, "config")  # before deepcopy, which recurses
    data = copy.deepcopy(source)
    try:
        apply_overrides(data, overrides)
    except ConfigError as exc:
        raise ConfigError(f"config: {exc}") from None
    return validate(data, "config", overrides)


def _current(config: Any, source: str = "config") -> ExperimentConfig:
    """``config`` validated afresh from its fields as they are now (configs hold lists,
    which a caller can change in place; ``model_copy(update=...)`` skips validation): what
    runs is what the result's ``config`` says ran. ConfigError or TypeError otherwise."""
    from ilctrack.config.load import revalidate

    return revalidate(config, source)


def run(config: ExperimentConfig, *, on_trial=None, source=None) -> RunResult:
    """Run one experiment; ``on_trial(k, error_norm)`` is called after every trial. The
    config is validated again first (see :func:`_current`), and ``result.config`` is the
    config that ran.

    ``source``: what runs the trials instead of the simulated plant: any object with
    ``ninputs``, ``noutputs``, ``trials`` (a count it keeps), ``run(u) -> y`` (an input
    ``(N, ninputs)`` open loop, its output ``(N, noutputs)``) and, for closed-loop laws,
    ``run_closed_loop(policy, N) -> (u, y)`` (see ilctrack.experiment.sources)."""
    from ilctrack.experiment.runner import run_experiment

    return run_experiment(_current(config), on_trial, source=source)


def __dir__() -> list[str]:
    return sorted([*__all__, "Session"])


def compare(
    configs: list[ExperimentConfig], *, on_trial=None, paper: bool | None = None
) -> Comparison:
    """Run several experiments and tabulate them (the paper's Table 1, measured); each
    config is validated again first, as by :func:`run`. The paper's own columns are added
    when ``paper`` is True, or (None) when every config is the paper's setup
    (``ilctrack.paper.configs.is_paper_setup``)."""
    from ilctrack.experiment.runner import run_experiment
    from ilctrack.results.comparison import compare as _compare

    if isinstance(configs, str | bytes) or not isinstance(configs, list | tuple):
        raise TypeError(f"configs: must be a list of configs, got {type(configs).__name__}")
    current = [_current(cfg, f"configs[{i}]") for i, cfg in enumerate(configs)]
    if paper is None:
        from ilctrack.paper.configs import is_paper_setup

        paper = all(is_paper_setup(cfg) for cfg in current)
    return _compare(current, run=lambda cfg: run_experiment(cfg, on_trial), paper=paper)


def check_contraction(config: ExperimentConfig) -> ContractionReport:
    """The configured law's own contraction verdict, with the paper's eq. 47 beside it."""
    from ilctrack.criterion.contraction import check_contraction as _check
    from ilctrack.criterion.contraction import require_computable

    config = _current(config)
    require_computable(config)
    return _check(config)


def ode_model(f, h, *, states, inputs, parameters=None, outputs=None):
    """A nonlinear model ``dx/dt = f(x, u, p)``, ``y = h(x, p)`` from Python functions,
    traced once with CasADi symbols (:func:`ilctrack.core.nonlinear.ode_model`): index
    ``x``, ``u``, ``p`` by name (``x["theta"]``, ``x.theta``) or position (``x[0]``). The
    result discretises (``.discretize(dt)``), simulates and linearises like a config's
    ``kind: ode`` model."""
    from ilctrack.core.nonlinear import ode_model as _ode_model

    return _ode_model(f, h, states=states, inputs=inputs, parameters=parameters, outputs=outputs)


def model_from_control(system: Any) -> dict:
    """A config's model mapping (for ``plant`` or ``nominal``) from a python-control
    ``StateSpace`` or ``TransferFunction``, continuous or discrete (its ``dt`` is kept and
    must equal the config's). Needs the optional extra ``pip install 'ilctrack[control]'``.
    A transfer function stays one (``kind: tf``, realised channel by channel), so MIMO
    needs no slycot."""
    try:
        import control
    except ImportError as exc:
        raise ImportError(
            "model_from_control needs python-control: pip install 'ilctrack[control]'"
        ) from exc

    def listed(value) -> list:
        return [float(v) for v in value]

    out: dict
    if isinstance(system, control.TransferFunction):
        p, m = system.noutputs, system.ninputs
        out = {
            "kind": "tf",
            "num": [[listed(system.num[i][j]) for j in range(m)] for i in range(p)],
            "den": [[listed(system.den[i][j]) for j in range(m)] for i in range(p)],
        }
    elif isinstance(system, control.StateSpace):
        out = {
            "kind": "ss",
            "A": system.A.tolist(),
            "B": system.B.tolist(),
            "C": system.C.tolist(),
            "D": system.D.tolist(),
        }
    else:
        raise TypeError(
            f"model_from_control takes a control.StateSpace or TransferFunction, got "
            f"{type(system).__name__}"
        )
    dt = system.dt
    if dt is True:
        raise ValueError("a discrete-time python-control model needs a numeric dt (dt=True)")
    if dt not in (None, 0):
        out["dt"] = float(dt)
    return out


def laws() -> dict[str, LawSpec]:
    """Every registered controller kind and its specification."""
    from ilctrack.controllers import REGISTRY

    return dict(REGISTRY)
