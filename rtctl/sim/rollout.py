"""Closed-loop simulation of a plant under its compiled kernel (used by ``rtctl sim``,
the tuner and the certificates).

The loops themselves are Numba code compiled *inside* each generated kernel
module (``rollout_template.py``'s text, appended by :mod:`rtctl.controller.codegen`), so
that they call that module's ``step`` (one law, or a chain's switch and its law) and
the plant's ``rhs`` directly and are cached on disk with them. Two modes:

- ``zoh``: the digital loop: the kernel runs once per control period, its input
  is held (zero-order hold) over ``substeps`` RK4 steps of the plant; chi is
  advanced by the kernel (forward Euler, frozen while the input saturates). With
  exact states an optional delay of whole periods holds back the command; with
  encoders the controller sees the runtime's own estimator (:mod:`rtctl.controller.cycle_estimator`,
  its compiled ``fold`` and ``predict_to``): quantised readings reach it ``delay``
  periods late, are folded in when they come and carried to now with the forces
  commanded since, as in the loop;
- ``continuous``: the law is evaluated at every RK4 stage and chi is integrated
  with the plant state: the ideal continuous-time closed loop.

Batches for the tuner and the certificates: :func:`batch_runs` (every controller
buffer from every initial state, in parallel with ``prange``, each controller with its
own tolerance and Kalman gain), :func:`batch_bisect`, :func:`rollout_batch` (one after
the other, optionally stopping at the first failure). This module also has the
Python side: :func:`simulate` allocates the log and calls the compiled loop, and
:class:`SimResult` reads the log.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..controller.layout import KernelLayout
# the loops' constants live beside their source (rollout_loops); they are read through here too
from ..controller.rollout_loops import (  # noqa: F401
    log_columns, OUTCOME_NOT_RUN, OUTCOME_CONVERGED, OUTCOME_NOT_CONVERGED, OUTCOME_PSI_SINGULAR,
    OUTCOME_NON_FINITE, OUTCOME_STATE_LIMIT, DIVERGENCE_GUARD, COL_OUTCOME, COL_SETTLE, COL_PEAK,
    COL_RMS_REST, COL_SWING, COL_STEPS, COL_FINAL, ESTIMATOR_EXACT, ESTIMATOR_COLD, ESTIMATOR_WARM,
    OUTCOME_NAMES, row_width)

if TYPE_CHECKING:  # pragma: no cover
    from ..controller.estimate import KalmanDesign
    from ..controller.kernel import Kernel


def estimator_arrays(kernel: "Kernel", estimator: "KalmanDesign | None", rate_hz: float,
                     delay_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The runtime estimator's packed state (a template each run copies) and matrices for
    the compiled loops (:mod:`rtctl.controller.cycle_estimator`); placeholders for exact states."""
    from ..controller.cycle_estimator import CycleEstimator, history_length
    from ..controller.estimate import no_estimator

    est = estimator or no_estimator(kernel.plant)
    if estimator is not None and abs(estimator.dt - 1.0 / rate_hz) > 1e-12:
        raise ValueError(f"the estimator was designed for {1 / estimator.dt:g} Hz, the loop runs at {rate_hz:g} Hz")
    ce = CycleEstimator(est, kernel.plant.n, diff_alpha=1.0, rate_hz=rate_hz, use_kalman=True,
                        history=history_length(int(delay_steps) + 1))
    return ce.state.copy(), ce.mats


def _measurement_args(kernel: "Kernel", estimator: "KalmanDesign | None", rate_hz: float,
                      start: str = "cold") -> tuple[int, np.ndarray, np.ndarray]:
    """(meas_on, resolution, tau_eq) of the compiled loops."""
    from ..controller.estimate import no_estimator

    if start not in ("cold", "warm"):
        raise ValueError(f"the estimator starts 'cold' or 'warm', not {start!r}")
    est = estimator or no_estimator(kernel.plant)
    meas = ESTIMATOR_EXACT if estimator is None else (ESTIMATOR_COLD if start == "cold" else ESTIMATOR_WARM)
    return meas, np.asarray(est.resolution, dtype=np.float64), np.asarray(est.tau_eq, dtype=np.float64)


@dataclass(frozen=True)
class LoopSpec:
    """How the compiled loops run: rates, delay, limits, tolerance, estimator.

    With an estimator, ``delay_steps`` is the SENSOR's latency (the runtime's
    ``loop.sensor_delay_cycles``): the estimator folds each reading when it comes and
    carries it to now; with exact states it is a delay of the command."""

    duration_s: float
    rate_hz: float = 1000.0
    internal_hz: float | None = None
    delay_steps: int = 0
    state_bound: np.ndarray | None = None
    tol: np.ndarray | float = 1e-2
    estimator: "KalmanDesign | None" = None
    estimator_start: str = "cold"
    swing_index: int = -1                 # a coordinate whose own settling (within swing_tol) is timed
    swing_tol: float = 0.0

    def args(self, kernel: "Kernel") -> tuple:
        nx = 2 * kernel.layout.n
        internal = self.internal_hz or max(10.0 * self.rate_hz, 10_000.0)
        substeps = max(1, int(round(internal / self.rate_hz)))
        h = 1.0 / (self.rate_hz * substeps)
        bound = np.full(nx, np.inf) if self.state_bound is None else np.asarray(self.state_bound, dtype=np.float64)
        tolv = np.broadcast_to(np.asarray(self.tol, dtype=np.float64), (nx,)).copy()
        meas, res, tau_eq = _measurement_args(kernel, self.estimator, self.rate_hz, self.estimator_start)
        return h, substeps, int(self.delay_steps), int(round(self.duration_s * self.rate_hz)), bound, tolv, meas, \
            res, tau_eq


def _buffers(kernel: "Kernel", bufs: np.ndarray, rate_hz: float) -> np.ndarray:
    bufs = np.array(np.atleast_2d(bufs), dtype=np.float64, order="C")
    bufs[:, kernel.layout.slice("dt")] = 1.0 / rate_hz
    return bufs


def _per_buffer(kernel: "Kernel", spec: LoopSpec, B: int, tolv: np.ndarray, tols: np.ndarray | None,
                filters: "list[KalmanDesign] | None") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tolerances (B, 2n), the estimator's template and matrices (B, .): the spec's, or
    one tolerance and Kalman filter per controller (of the spec's rate and schedule length)."""
    t = np.broadcast_to(tolv, (B, len(tolv))) if tols is None else np.asarray(tols, dtype=np.float64)
    if t.shape[0] != B:
        raise ValueError("tols need one row per controller")
    est0, mats = estimator_arrays(kernel, spec.estimator, spec.rate_hz, spec.delay_steps)
    if filters is None or spec.estimator is None:
        M = np.broadcast_to(mats, (B, len(mats)))
    else:
        from ..controller.estimate import estimator_mats

        if len(filters) != B:
            raise ValueError("filters need one per controller")
        M = np.stack([estimator_mats(f) for f in filters])
        if M.shape[1] != len(mats):
            raise ValueError("every controller's filter must have the spec's gain schedule length")
    return np.ascontiguousarray(t), est0, np.ascontiguousarray(M)


def batch_runs(kernel: "Kernel", bufs: np.ndarray, x0s: np.ndarray, spec: LoopSpec,
               params: np.ndarray | None = None, tols: np.ndarray | None = None,
               filters: "list[KalmanDesign] | None" = None) -> np.ndarray:
    """Every controller buffer (rows of ``bufs``) from every initial state, in parallel:
    an array (B, S, row_width(2n)) of each run's figures (``COL_*``; settle times in steps).
    ``tols`` (B, 2n) and ``filters`` (B Kalman designs) give each controller its own
    tolerance and filter (the estimator is part of a design)."""
    bufs = _buffers(kernel, bufs, spec.rate_hz)
    x0s = np.ascontiguousarray(np.atleast_2d(x0s), dtype=np.float64)
    nx = 2 * kernel.layout.n
    out = np.zeros((len(bufs), len(x0s), row_width(nx)))
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    h, substeps, delay, n_ctrl, bound, tolv, meas, res, tau_eq = spec.args(kernel)
    T, est0, M = _per_buffer(kernel, spec, len(bufs), tolv, tols, filters)
    kernel.module.batch_runs(bufs, x0s, P, h, substeps, delay, n_ctrl, bound, T, meas, res, est0, M, tau_eq,
                             int(spec.swing_index), float(spec.swing_tol), out)
    return out


def batch_pairs(kernel: "Kernel", bufs: np.ndarray, x0s: np.ndarray, which: np.ndarray, spec: LoopSpec,
                params: np.ndarray | None = None, tols: np.ndarray | None = None,
                filters: "list[KalmanDesign] | None" = None) -> np.ndarray:
    """Run s from x0s[s] under the controller bufs[which[s]], all in parallel: (S, columns)."""
    bufs = _buffers(kernel, bufs, spec.rate_hz)
    x0s = np.ascontiguousarray(np.atleast_2d(x0s), dtype=np.float64)
    nx = 2 * kernel.layout.n
    out = np.zeros((len(x0s), row_width(nx)))
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    h, substeps, delay, n_ctrl, bound, tolv, meas, res, tau_eq = spec.args(kernel)
    T, est0, M = _per_buffer(kernel, spec, len(bufs), tolv, tols, filters)
    kernel.module.batch_pairs(bufs, x0s, np.ascontiguousarray(which, dtype=np.int64), P, h, substeps, delay,
                              n_ctrl, bound, T, meas, res, est0, M, tau_eq, int(spec.swing_index),
                              float(spec.swing_tol), out)
    return out


def batch_bisect(kernel: "Kernel", bufs: np.ndarray, dirs: np.ndarray, spec: LoopSpec, *, lo: float, hi: float,
                 iters: int, params: np.ndarray | None = None, tols: np.ndarray | None = None,
                 filters: "list[KalmanDesign] | None" = None) -> np.ndarray:
    """Largest recovered scale of every direction for every controller, by bisection in
    [lo, hi] (assumes the recovered scales of a direction are an interval from 0):
    (B, D, 2) = (scale, settle seconds at it; -1 when lo fails)."""
    bufs = _buffers(kernel, bufs, spec.rate_hz)
    dirs = np.ascontiguousarray(np.atleast_2d(dirs), dtype=np.float64)
    out = np.zeros((len(bufs), len(dirs), 2))
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    h, substeps, delay, n_ctrl, bound, tolv, meas, res, tau_eq = spec.args(kernel)
    T, est0, M = _per_buffer(kernel, spec, len(bufs), tolv, tols, filters)
    kernel.module.batch_bisect(bufs, dirs, float(lo), float(hi), int(iters), P, h, substeps, delay, n_ctrl, bound,
                               T, meas, res, est0, M, tau_eq, out)
    ok = out[:, :, 1] >= 0
    out[:, :, 1] = np.where(ok, out[:, :, 1] / spec.rate_hz, -1.0)
    return out


def rollout_batch(
    kernel: "Kernel",
    buf: np.ndarray,
    x0s: np.ndarray,
    *,
    duration_s: float,
    rate_hz: float = 1000.0,
    internal_hz: float | None = None,
    delay_steps: int = 0,
    state_bound: np.ndarray | None = None,
    tol: np.ndarray | float = 1e-2,
    params: np.ndarray | None = None,
    estimator: "KalmanDesign | None" = None,
    stop_on_failure: bool = False,
    estimator_start: str = "cold",
) -> np.ndarray:
    """Outcomes of the digital loop from many initial states, one after the other: rows
    (outcome, settle_s, peak |tau|).

    With ``estimator`` the controller sees the runtime estimator's view from quantised
    positions delayed by ``delay_steps`` (the SENSOR's latency) instead of the true state."""
    spec = LoopSpec(duration_s=duration_s, rate_hz=rate_hz, internal_hz=internal_hz, delay_steps=delay_steps,
                    state_bound=state_bound, tol=tol, estimator=estimator, estimator_start=estimator_start)
    buf = _buffers(kernel, buf, rate_hz)[0]
    out = np.zeros((len(x0s), 3))
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    h, substeps, delay, n_ctrl, bound, tolv, meas, res, tau_eq = spec.args(kernel)
    est0, mats = estimator_arrays(kernel, estimator, rate_hz, delay_steps)
    kernel.module.rollout_outcomes(buf, np.ascontiguousarray(x0s, dtype=np.float64), P, h, substeps, delay, n_ctrl,
                                   bound, tolv, out, meas, res, est0, mats, tau_eq, bool(stop_on_failure))
    out[:, 1] /= rate_hz
    return out


@dataclass(frozen=True)
class SimResult:
    """A closed-loop run: the log at the control (or logging) rate and its meaning."""

    plant_name: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    t: np.ndarray
    log: np.ndarray
    columns: dict[str, int]
    layout: KernelLayout
    mode: str

    def column(self, name: str, size: int) -> np.ndarray:
        start = self.columns[name]
        return self.log[:, start:start + size]

    @property
    def states(self) -> np.ndarray:
        return self.column("x", 2 * self.layout.n)

    @property
    def estimates(self) -> np.ndarray:
        """The state the controller saw (equal to ``states`` without an estimator)."""
        return self.column("xhat", 2 * self.layout.n)

    @property
    def tau(self) -> np.ndarray:
        return self.column("tau", self.layout.m)

    @property
    def u(self) -> np.ndarray:
        return self.column("u", self.layout.n2)

    @property
    def status(self) -> np.ndarray:
        return self.log[:, self.columns["status"]].astype(int)


def simulate(
    kernel: "Kernel",
    buf: np.ndarray,
    x0: np.ndarray,
    *,
    duration_s: float,
    rate_hz: float,
    internal_hz: float | None = None,
    mode: str = "zoh",
    delay_steps: int = 0,
    params: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
    chunk_rows: int = 5000,
    estimator: "KalmanDesign | None" = None,
    estimator_start: str = "cold",
) -> SimResult:
    """Run the closed loop from ``x0`` for ``duration_s``; ``buf`` holds gains and limits.

    In ``zoh`` mode the log has one row per control period (``rate_hz``); in
    ``continuous`` mode ``rate_hz`` is only the logging rate. The plant is
    integrated with RK4 at ``internal_hz`` (default: 10 x ``rate_hz``, at least
    10 kHz). ``progress(done_rows, total_rows)`` is called between chunks. With
    ``estimator`` (zoh only) the controller sees the runtime estimator's view
    (:mod:`rtctl.controller.cycle_estimator`) of quantised positions that reach it ``delay_steps``
    periods late (started at rest, or ``estimator_start="warm"`` on the true velocity);
    the log keeps both the true state and what the controller saw.
    """
    if duration_s <= 0 or rate_hz <= 0:
        raise ValueError("duration and rate must be positive")
    if mode not in ("zoh", "continuous"):
        raise ValueError(f"mode must be 'zoh' or 'continuous', not {mode!r}")
    internal_hz = internal_hz or max(10.0 * rate_hz, 10_000.0)
    substeps = max(1, int(round(internal_hz / rate_hz)))
    h = 1.0 / (rate_hz * substeps)
    rows = int(round(duration_s * rate_hz)) + 1
    layout = kernel.layout
    cols = log_columns(layout)
    log = np.full((rows, cols["width"]), np.nan)
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    x = np.array(x0, dtype=np.float64)
    buf = buf.copy()
    mod = kernel.module
    if delay_steps < 0:
        raise ValueError("delay_steps must be >= 0")
    if mode == "zoh":
        buf[layout.slice("dt")] = 1.0 / rate_hz
        work = np.zeros((5, 2 * layout.n))
        pending = np.zeros((delay_steps + 1, layout.m))
        applied, chi_used = np.zeros(layout.m), np.zeros(layout.n2)
        meas, res, _ = _measurement_args(kernel, estimator, rate_hz, estimator_start)
        est, mats = estimator_arrays(kernel, estimator, rate_hz, delay_steps)
        ring = np.zeros((delay_steps + 1, 2 * layout.n))

        def run(chunk: np.ndarray, k0: int) -> int:
            return mod.simulate_zoh(buf, x, P, h, substeps, int(delay_steps), chunk, work,
                                    pending, applied, chi_used, k0, meas, res, est, mats, ring)
    else:
        if estimator is not None or delay_steps:
            raise ValueError("the continuous mode has no estimator or delay: use mode='zoh'")
        xa = np.concatenate([x, buf[layout.slice("chi")]])
        work = np.zeros((5, 2 * layout.n + layout.n2))

        def run(chunk: np.ndarray, k0: int) -> int:
            return mod.simulate_continuous(buf, xa, P, h, substeps, chunk, work)

    written = 0
    while written < rows:
        start, end = written, min(rows, written + chunk_rows)
        done = run(log[start:end], start)
        written = start + done
        if progress is not None:
            progress(written, rows)
        if done < end - start:
            break  # the loop stopped early: bad status or non-finite state
    log = log[:written]
    return SimResult(
        plant_name=kernel.plant.name,
        state_names=kernel.plant.state_names,
        input_names=kernel.plant.input_names,
        t=np.arange(written) / rate_hz,
        log=log,
        columns=cols,
        layout=layout,
        mode=mode,
    )
