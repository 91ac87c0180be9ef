"""``ilctrack export``: a run folder's trials as one CSV file a trial.

The trials are checked against the config and metrics.json before a file is written:
the arrays' widths against the config's signal names (the header), and the stored
trials against the number run. A long run keeps only its first and last trial
(:attr:`ilctrack.experiment.runner.RunResult.trials_kept`, ``(0, K - 1)``); their files
are named by the trial they hold (``trial-000.csv``, ``trial-017.csv``), not by their
place in trials.npz.

The files go into a hidden ``.<name>.partial`` folder beside the target, renamed to the
target when every file is written: a folder named like the target is always complete.
An earlier export there (only ``trial-NNN.csv`` files) is replaced; any other folder or
file is never overwritten.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ilctrack.results.folders import PARTIAL_SUFFIX, sigint_held
from ilctrack.results.tables import trial_csv

# The most trial files one export writes. A run of more trials than this keeps only its
# first and last (ilctrack.experiment.build.FULL_HISTORY_BYTES bounds what a run keeps),
# so only a hand-made trials.npz asks for more (a 930-byte one declared 300,000 trials).
MAX_EXPORT_TRIALS = 10_000
TRIAL_FILE = re.compile(r"trial-[0-9]{3,}\.csv")


class ExportRefused(ValueError):
    """A run folder whose trials cannot be exported as they are: one line naming the
    file and the problem."""


@dataclass(frozen=True)
class ExportPlan:
    """What an export writes: one file a stored trial, ``trials[i]`` the run's trial
    number of trials.npz's ``u[i]``."""

    trials: tuple[int, ...]

    def file_name(self, i: int) -> str:
        return f"trial-{self.trials[i]:03d}.csv"


def _names(signals, kind: str) -> list[str] | None:
    given = getattr(signals, kind)
    return [s.name for s in given] if given else None


def plan_export(cfg, arrays: dict[str, np.ndarray], metrics: dict[str, Any], folder: Path):
    """Check ``arrays`` (trials.npz) against ``cfg`` and ``metrics`` (metrics.json) and
    say which trial each stored one is. ExportRefused when they disagree:

    - ``u`` ``(K, N, ninputs)`` and ``y`` ``(K, N, noutputs)`` with ``N >= 1``,
      ``reference`` ``(N, noutputs)``, ``t_u`` and ``t_y`` ``(N,)`` when present;
    - ``ninputs`` and ``noutputs`` as many as the config's signal names (the header);
    - the stored trials are every trial run (``metrics["trials"]``) or, for a long run,
      the first and the last of them.
    """
    npz = folder / "trials.npz"
    for name in ("u", "y", "reference"):
        if name not in arrays:
            raise ExportRefused(f"{npz}: no array {name!r}")
    u, y, reference = arrays["u"], arrays["y"], arrays["reference"]
    if u.ndim != 3 or y.ndim != 3:
        raise ExportRefused(
            f"{npz}: u and y must be (trials, samples, signals), got {u.shape} and {y.shape}"
        )
    K, N, m = u.shape
    p = y.shape[2]
    if y.shape[:2] != (K, N):
        raise ExportRefused(f"{npz}: u is {u.shape} but y is {y.shape} (trials and samples differ)")
    if N < 1 or K < 1:
        raise ExportRefused(f"{npz}: holds {K} trials of {N} samples; nothing to export")
    if reference.shape != (N, p):
        raise ExportRefused(f"{npz}: reference is {reference.shape}; y says ({N}, {p})")
    for name in ("t_u", "t_y"):
        if name in arrays and arrays[name].shape != (N,):
            raise ExportRefused(f"{npz}: {name} is {arrays[name].shape}; expected ({N},)")
    for what, width in (("inputs", m), ("outputs", p)):
        names = _names(cfg.signals, what)
        if names is not None and len(names) != width:
            raise ExportRefused(
                f"{npz}: holds {width} {what} a sample, but config.yaml's signals.{what} "
                f"names {len(names)}: the header would not line up with the rows"
            )
    run = metrics.get("trials")
    if not isinstance(run, int) or isinstance(run, bool) or run < 1:
        raise ExportRefused(f"{folder / 'metrics.json'}: trials must be a count >= 1, got {run!r}")
    if K == run:
        trials = tuple(range(K))
    elif K == 2 and run > 2:  # a long run: its first and last trial (RunResult.trials_kept)
        trials = (0, run - 1)
    else:
        raise ExportRefused(
            f"{npz}: holds {K} trials, but metrics.json says {run} were run "
            f"(a run keeps every trial, or its first and last)"
        )
    if len(trials) > MAX_EXPORT_TRIALS:
        raise ExportRefused(
            f"{npz}: {len(trials)} trials; an export writes at most {MAX_EXPORT_TRIALS} files"
        )
    return ExportPlan(trials)


def _earlier_export(target: Path) -> bool:
    """Whether ``target`` is a folder of trial files only (an export's, to replace)."""
    if target.is_symlink() or not target.is_dir():
        return False
    return all(TRIAL_FILE.fullmatch(entry.name) for entry in target.iterdir())


def write_export(
    cfg,
    arrays: dict[str, np.ndarray],
    plan: ExportPlan,
    target: Path,
    *,
    on_file: Callable[[Path], None] | None = None,
) -> list[Path]:
    """Write ``plan``'s files into ``target`` at once: into ``.<target>.partial`` first,
    renamed to ``target`` at the end (an earlier export there is replaced; anything else
    refused with ExportRefused before a file is written). On any exception, Ctrl-C
    included, the partial folder is removed and ``target`` is as it was."""
    if os.path.lexists(target) and not _earlier_export(target):
        raise ExportRefused(
            f"--out {target}: exists and is not an earlier export (only trial-NNN.csv "
            "files); it is left as it is: remove it or choose another --out"
        )
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.parent / f".{target.name}{PARTIAL_SUFFIX}"
    old = target.parent / f".{target.name}.old"
    for leftover in (partial, old):  # left by a killed export
        if os.path.lexists(leftover):
            shutil.rmtree(leftover, ignore_errors=True)
    partial.mkdir()
    try:
        for i in range(len(plan.trials)):
            path = partial / plan.file_name(i)
            path.write_text(trial_csv(cfg, arrays, i))
            if on_file is not None:
                on_file(path)
        with sigint_held():  # the swap is not cut in two by a Ctrl-C
            if os.path.lexists(target):
                os.rename(target, old)
            os.rename(partial, target)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        if os.path.lexists(old) and not os.path.lexists(target):
            os.rename(old, target)  # put the earlier export back
        raise
    return [target / plan.file_name(i) for i in range(len(plan.trials))]
