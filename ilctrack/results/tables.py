"""Results as tables (pandas, an optional extra: ``pip install ilctrack[pandas]``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ilctrack.core.csvio import format_table

if TYPE_CHECKING:
    from ilctrack.experiment.runner import RunResult


def run_dataframe(result: RunResult):
    """One row per (trial, sample): ``trial``, ``t_u``, ``t_y``, the inputs, the outputs and
    the reference, named from the config's ``signals`` (``u0``, ``y0``, ``r0`` without)."""
    try:
        import pandas as pd
    except ImportError as exc:
        raise ImportError(
            "RunResult.to_dataframe needs pandas: pip install 'ilctrack[pandas]'"
        ) from exc
    K, N, m = result.inputs.shape
    p = result.outputs.shape[2]
    signals = result.config.signals
    inputs = [s.name for s in signals.inputs] if signals.inputs else [f"u{i}" for i in range(m)]
    outputs = [s.name for s in signals.outputs] if signals.outputs else [f"y{i}" for i in range(p)]
    data = {
        "trial": np.repeat(np.arange(K), N),
        "t_u": np.tile(result.t_u, K),
        "t_y": np.tile(result.t_y, K),
    }
    for i, name in enumerate(inputs):
        data[name] = result.inputs[:, :, i].reshape(-1)
    for i, name in enumerate(outputs):
        data[name] = result.outputs[:, :, i].reshape(-1)
        data[f"{name}_ref"] = np.tile(result.reference[:, i], K)
    return pd.DataFrame(data)


def trial_csv(cfg, arrays: dict[str, np.ndarray], k: int) -> str:
    """Trial ``k`` of a result's arrays (trials.npz) as CSV text: ``t_u``, the inputs,
    ``t_y``, the outputs, then the reference as ``<output>_ref``; floats as repr."""
    N = arrays["u"].shape[1]
    t_u = arrays.get("t_u", cfg.dt * np.arange(N))
    t_y = arrays.get("t_y", cfg.dt * np.arange(1, N + 1))
    signals = cfg.signals
    m, p = arrays["u"].shape[2], arrays["y"].shape[2]
    inputs = [s.name for s in signals.inputs] if signals.inputs else [f"u{i}" for i in range(m)]
    outputs = [s.name for s in signals.outputs] if signals.outputs else [f"y{i}" for i in range(p)]
    header = ["t_u", *inputs, "t_y", *outputs, *(f"{o}_ref" for o in outputs)]
    columns = np.column_stack([t_u, arrays["u"][k], t_y, arrays["y"][k], arrays["reference"]])
    return format_table(header, columns)
