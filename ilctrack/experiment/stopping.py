"""When a run of trials stops: the stopping rule, as a pure function of the error norms.

After every trial the loop asks :func:`stop_status` with the error norm of every trial so
far (``errors[k]``, the configured norm of trial k's error). A learning law stops

* ``diverged`` when the latest error is not a finite number, or exceeds
  ``divergence_factor`` times the first trial's (the bound, default 1e6);
* ``converged`` when ``norm(e) < tolerance``;
* ``diverged`` on sustained growth: the error rose at each of the last ``growth_window``
  trials and stands above the first trial's (0 switches this off);

and otherwise runs on (``max_iterations`` is the loop's). A controller that does not learn
(``learns=False``: MPC, collocation) has no tolerance, growth rule or bound: it runs every
planned trial (and ends ``completed``); only a non-finite error stops it as ``diverged``.

The growth window was 5 and is 10 by default, measured (README, "Every learning law
stops when ..."): P/PD-type ILC rises for several trials in a row before it learns
(the bad learning transient of a law whose operator has spectral radius below 1 but a
2-norm above it; Longman 2000, "Iterative learning control and repetitive control for
engineering practice", Int. J. Control 73(10)). On the paper's plant with D-type ILC
(``configs/ilc_pd.yaml``) at every velocity gain of ``configs/sweep_velocity_gain.yaml``
(0.1 ... 2.5, 49 points, up to 1000 updates), the longest run of consecutive rises that
ends above the first trial's error is 7 trials (gain 0.75; 5 at 0.95), and each of those
runs converges; a window of 5 called both diverged. Every shipped config ends as it did
with the window of 5. A true divergence of a linear law grows geometrically, at every trial once its
slowest mode dominates: ILC-QP at velocity gain 2.1 (error x1.1 a trial) is caught after
10 updates, with the error at 2.6 times the first trial's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import StrEnum

DEFAULT_GROWTH_WINDOW = 10


class RunStatus(StrEnum):
    CONVERGED = "converged"  # norm(e) < tolerance
    MAX_ITERATIONS = "max_iterations"  # a learning law ran every update without converging
    COMPLETED = "completed"  # a controller that does not learn (dc, mpc) ran its trials
    DIVERGED = "diverged"  # non-finite error, past the bound, or sustained growth
    SOLVER_FAILED = "solver_failed"  # a solve did not end optimal; see solver_status


def rises_at_end(errors: Sequence[float]) -> int:
    """How many of the last trials each had a larger error than the trial before."""
    count = 0
    for k in range(len(errors) - 1, 0, -1):
        if not errors[k] > errors[k - 1]:
            break
        count += 1
    return count


def stop_status(
    errors: Sequence[float],
    *,
    tolerance: float,
    divergence_factor: float | None,
    growth_window: int,
    learns: bool = True,
) -> tuple[RunStatus | None, str]:
    """``(status, message)`` if the run must stop after the latest trial, else ``(None, "")``.

    ``errors`` holds the error norm of every trial so far (at least one), in order. The
    rule is the module docstring's; the message says which part of it stopped the run
    (empty for ``converged``).
    """
    if not errors:
        raise ValueError("stop_status needs the error of at least one trial")
    latest, first, k = errors[-1], errors[0], len(errors) - 1
    if not math.isfinite(latest):
        return RunStatus.DIVERGED, f"trial {k}'s error is not a finite number: it blew up"
    if learns and divergence_factor is not None and k > 0:
        bound = divergence_factor * first
        if latest > bound:
            return RunStatus.DIVERGED, (
                f"error norm {latest:.3g} exceeded the bound {bound:.3g} "
                f"(divergence_factor x the first trial's error)"
            )
    if not learns:  # a static plan runs every planned trial: its error is not judged
        return None, ""
    if latest < tolerance:
        return RunStatus.CONVERGED, ""
    if growth_window and latest > first:
        rising = rises_at_end(errors)
        if rising >= growth_window:
            return RunStatus.DIVERGED, (
                f"sustained growth: the error rose at each of the last {rising} trials, "
                f"to {latest / first:.3g} times the first trial's "
                f"(controller.growth_window = {growth_window})"
            )
    return None, ""
