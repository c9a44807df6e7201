"""The constants both sides of the closed-loop simulation loops read: outcome codes,
summary columns, estimator starts, the log's columns. The loops themselves are the
template ``rollout_template.py`` (appended to each generated kernel module by
:mod:`rtctl.controller.templates`); the Python side that allocates and calls them is
:mod:`rtctl.sim.rollout`. This module imports nothing of the kernel's, so the template
and the generators take the constants from it without an import circle.
"""

from __future__ import annotations

from .layout import KernelLayout


def log_columns(layout: KernelLayout) -> dict[str, int]:
    """Offsets of each quantity in a row of the simulation log (and the row width)."""
    n, n2, m = layout.n, layout.n2, layout.m
    cols: dict[str, int] = {}
    at = 0
    for name, size in (("x", 2 * n), ("xhat", 2 * n), ("chi", n2), ("u", n2), ("tau", m), ("z1", n2), ("z2", n2), ("psi_det", 1), ("status", 1)):
        cols[name] = at
        at += size
    cols["width"] = at
    return cols


# Outcomes of one run of ``rollout_outcomes`` (the generated loops import them).
OUTCOME_NOT_RUN = -1
OUTCOME_CONVERGED = 0
OUTCOME_NOT_CONVERGED = 1
OUTCOME_PSI_SINGULAR = 2
OUTCOME_NON_FINITE = 3
OUTCOME_STATE_LIMIT = 4
DIVERGENCE_GUARD = 999.0  # state bounds this large are divergence guards, not limits

# Columns of one run of ``batch_runs`` (the generated loops import them too).
COL_OUTCOME = 0      # OUTCOME_*
COL_SETTLE = 1       # control steps until every state stays within tol
COL_PEAK = 2         # largest |tau| applied
COL_RMS_REST = 3     # RMS of tau - tau_eq over the second half of the run
COL_SWING = 4        # control steps until the swing coordinate stays within swing_tol
COL_STEPS = 5        # control steps run
COL_FINAL = 6        # then ROW_BLOCKS blocks of 2n: the final state, max |x_i| over the second half, and the
ROW_BLOCKS = 3       # mean of x_i over it (where a limit cycle at rest is centred: a slow pole moves it)


def row_width(nx: int) -> int:
    """Columns of one run's figures for a state of ``nx`` entries."""
    return COL_FINAL + ROW_BLOCKS * nx

ESTIMATOR_EXACT = 0  # the controller sees the true state
ESTIMATOR_COLD = 1   # Kalman filter started at the first reading at rest (as the runtime restarts it at arming)
ESTIMATOR_WARM = 2   # Kalman filter started on the true state (it has been watching the motion)

OUTCOME_NAMES = {-1: "not run", 0: "converged", 1: "not converged", 2: "psi near-singular", 3: "non-finite", 4: "state limit"}
