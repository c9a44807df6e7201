"""Closed-loop simulation of a plant under its compiled kernel (used by ``rtctl sim``
and by the tuner).

The loops themselves are Numba code compiled *inside* each generated kernel
module (``ROLLOUT_SOURCE`` is appended to it by :mod:`rtctl.design.codegen`), so
that they call that module's ``step`` and the plant's ``rhs`` directly and are
cached on disk with them. Two modes:

- ``zoh``: the digital loop: the kernel runs once per control period, its input
  is held (zero-order hold) over ``substeps`` RK4 steps of the plant, optionally
  after ``delay`` whole control periods of transport delay; chi is advanced by
  the kernel (forward Euler, frozen while the input saturates);
- ``continuous``: the law is evaluated at every RK4 stage and chi is integrated
  with the plant state: the ideal continuous-time closed loop.

This module also has the Python side: :func:`simulate` allocates the log and
calls the compiled loop, and :class:`SimResult` reads the log.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from .layout import KernelLayout

if TYPE_CHECKING:  # pragma: no cover
    from .estimate import KalmanDesign
    from .kernel import Kernel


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


# Outcomes of one run of ``rollout_outcomes`` (also printed into the generated code).
OUTCOME_NOT_RUN = -1
OUTCOME_CONVERGED = 0
OUTCOME_NOT_CONVERGED = 1
OUTCOME_PSI_SINGULAR = 2
OUTCOME_NON_FINITE = 3
OUTCOME_STATE_LIMIT = 4
DIVERGENCE_GUARD = 999.0  # state bounds this large are divergence guards, not limits
_OUTCOME_LINES = "\n".join(f"{k} = {v}" for k, v in dict(globals()).items()
                           if k.startswith("OUTCOME_") or k == "DIVERGENCE_GUARD")

ROLLOUT_SOURCE = '''
from rtctl.estimate import kf_update, quantise

''' + _OUTCOME_LINES + '''


@njit(cache=True, nogil=True)
def _log_row(log, k, buf, x, chi_used, status):
    for i in range(NX):
        log[k, LOG_X + i] = x[i]
        log[k, LOG_XHAT + i] = buf[BUF_X + i]
    for i in range(N2):
        log[k, LOG_CHI + i] = chi_used[i]
        log[k, LOG_U + i] = buf[BUF_U + i]
        log[k, LOG_Z1 + i] = buf[BUF_Z1 + i]
        log[k, LOG_Z2 + i] = buf[BUF_Z2 + i]
    for j in range(M_IN):
        log[k, LOG_TAU + j] = buf[BUF_TAU + j]
    log[k, LOG_PSI_DET] = buf[BUF_PSI_DET]
    log[k, LOG_STATUS] = status


@njit(cache=True, nogil=True)
def _finite(v, n):
    for i in range(n):
        if not math.isfinite(v[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def _controller_view(k, x, buf, meas_on, res, Ad, Bd, Lk, tau_eq, xhat, y, pred, applied):
    \"\"\"Write into buf the state the controller sees at step k: the true state, or the
    Kalman estimate from quantised positions and the input applied over the last period.\"\"\"
    if meas_on == 0:
        for i in range(NX):
            buf[BUF_X + i] = x[i]
        return
    quantise(x[:N], res, y)
    if k == 0:
        for i in range(N):
            xhat[i] = y[i]
            xhat[N + i] = 0.0
    else:
        kf_update(xhat, y, applied, Ad, Bd, Lk, tau_eq, pred)
    for i in range(NX):
        buf[BUF_X + i] = xhat[i]


@njit(cache=True, nogil=True)
def _apply_and_integrate(k, buf, x, P, h, substeps, delay, pending, applied, work):
    \"\"\"Queue this step's command behind ``delay`` periods, hold what is due over the period.\"\"\"
    slot = k % (delay + 1)
    for j in range(M_IN):
        pending[slot, j] = buf[BUF_TAU + j]
    for j in range(M_IN):
        applied[j] = pending[(k - delay) % (delay + 1), j] if k >= delay else 0.0
    for _ in range(substeps):
        rk4_step(x, applied, P, h, work)


@njit(cache=True, nogil=True)
def simulate_zoh(buf, x, P, h, substeps, delay, log, work, pending, applied, chi_used, k0,
                 meas_on, res, Ad, Bd, Lk, tau_eq, xhat, y, pred):
    \"\"\"Digital loop; returns the number of log rows written (stops at a bad status).

    ``k0`` is the control-step index of the first row (runs are done in chunks).\"\"\"
    rows = log.shape[0]
    for r in range(rows):
        k = k0 + r
        _controller_view(k, x, buf, meas_on, res, Ad, Bd, Lk, tau_eq, xhat, y, pred, applied)
        for i in range(N2):
            chi_used[i] = buf[BUF_CHI + i]
        status = step(buf)
        _log_row(log, r, buf, x, chi_used, status)
        if status != 0:
            return r + 1
        _apply_and_integrate(k, buf, x, P, h, substeps, delay, pending, applied, work)
        if not _finite(x, NX):
            return r + 1
    return rows


@njit(cache=True, nogil=True)
def _closed_loop_rhs(xa, buf, P, out):
    for i in range(NX):
        buf[BUF_X + i] = xa[i]
    for i in range(N2):
        buf[BUF_CHI + i] = xa[NX + i]
    status = step(buf)
    rhs(xa[:NX], buf[BUF_TAU:BUF_TAU + M_IN], P, out[:NX])
    for i in range(N2):
        out[NX + i] = buf[BUF_Z1 + i]
    return status


@njit(cache=True, nogil=True)
def simulate_continuous(buf, xa, P, h, substeps, log, work):
    \"\"\"Continuous loop (law at every RK4 stage, chi a state); returns log rows written.\"\"\"
    rows = log.shape[0]
    na = NX + N2
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xt = work[4]
    buf[BUF_DT] = 0.0
    for k in range(rows):
        status = _closed_loop_rhs(xa, buf, P, k1)
        _log_row(log, k, buf, xa[:NX], xa[NX:], status)
        if status != 0:
            return k + 1
        for _ in range(substeps):
            s = _closed_loop_rhs(xa, buf, P, k1)
            for i in range(na):
                xt[i] = xa[i] + 0.5 * h * k1[i]
            s = max(s, _closed_loop_rhs(xt, buf, P, k2))
            for i in range(na):
                xt[i] = xa[i] + 0.5 * h * k2[i]
            s = max(s, _closed_loop_rhs(xt, buf, P, k3))
            for i in range(na):
                xt[i] = xa[i] + h * k3[i]
            s = max(s, _closed_loop_rhs(xt, buf, P, k4))
            for i in range(na):
                xa[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            if s != 0:
                break
        if not _finite(xa, na):
            return k + 1
    return rows


@njit(cache=True, nogil=True)
def rollout_outcomes(buf, x0s, P, h, substeps, delay, n_ctrl, state_bound, tol, out,
                     meas_on, res, Ad, Bd, Lk, tau_eq, stop_on_failure):
    \"\"\"Digital closed loop from each row of x0s; out[b] = (outcome, settle_steps, peak |tau|).

    With ``stop_on_failure`` the rows after the first failed one are not run
    (outcome -1): a region search that walks outwards needs no more.

    A run fails as soon as a state leaves ``state_bound`` (|x_i| <= bound_i), psi
    becomes near-singular or a value is non-finite; it converged when every state is
    within ``tol`` at the end; settle_steps is the first step after which it stayed there.
    \"\"\"
    for b in range(x0s.shape[0]):
        bb = buf.copy()
        x = x0s[b].copy()
        work = np.zeros((5, NX))
        pending = np.zeros((delay + 1, M_IN))
        applied = np.zeros(M_IN)
        xhat = np.zeros(NX)
        y = np.zeros(N)
        pred = np.zeros(NX)
        outcome = OUTCOME_NOT_CONVERGED
        last_outside = -1
        peak = 0.0
        for k in range(n_ctrl):
            inside = True
            for i in range(NX):
                if abs(x[i]) > state_bound[i]:
                    # a bound of DIVERGENCE_GUARD or more is no physical limit, only a guard: diverged
                    outcome = OUTCOME_STATE_LIMIT if state_bound[i] < DIVERGENCE_GUARD else OUTCOME_NON_FINITE
                if abs(x[i]) > tol[i]:
                    inside = False
            if outcome == OUTCOME_STATE_LIMIT or outcome == OUTCOME_NON_FINITE:
                break
            if not inside:
                last_outside = k
            _controller_view(k, x, bb, meas_on, res, Ad, Bd, Lk, tau_eq, xhat, y, pred, applied)
            status = step(bb)
            if status == 1:
                outcome = OUTCOME_PSI_SINGULAR
                break
            if status != 0:
                outcome = OUTCOME_NON_FINITE
                break
            for j in range(M_IN):
                peak = max(peak, abs(bb[BUF_TAU + j]))
            _apply_and_integrate(k, bb, x, P, h, substeps, delay, pending, applied, work)
            if not _finite(x, NX):
                outcome = OUTCOME_NON_FINITE
                break
        if outcome == OUTCOME_NOT_CONVERGED and last_outside < n_ctrl - 1:
            outcome = OUTCOME_CONVERGED
        out[b, 0] = outcome
        out[b, 1] = last_outside + 1
        out[b, 2] = peak
        if stop_on_failure and outcome != OUTCOME_CONVERGED:
            for rest in range(b + 1, x0s.shape[0]):
                out[rest, 0] = OUTCOME_NOT_RUN
            return


@njit(cache=True, nogil=True)
def psi_det_batch(buf, X, out):
    \"\"\"det psi of the law at each row of X (chi and gains from buf).\"\"\"
    bb = buf.copy()
    for b in range(X.shape[0]):
        for i in range(NX):
            bb[BUF_X + i] = X[b, i]
        step(bb)
        out[b] = bb[BUF_PSI_DET]
'''

OUTCOME_NAMES = {-1: "not run", 0: "converged", 1: "not converged", 2: "psi near-singular", 3: "non-finite", 4: "state limit"}


def _measurement_args(kernel: "Kernel", estimator: "KalmanDesign | None", rate_hz: float) -> tuple:
    """The (meas_on, resolution, Ad, Bd, L, tau_eq) arguments of the compiled loops."""
    from .estimate import no_estimator

    est = estimator or no_estimator(kernel.plant)
    if estimator is not None and abs(estimator.dt - 1.0 / rate_hz) > 1e-12:
        raise ValueError(f"the estimator was designed for {1 / estimator.dt:g} Hz, the loop runs at {rate_hz:g} Hz")
    return (1 if estimator is not None else 0, est.resolution, est.Ad, est.Bd, est.L, est.tau_eq)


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
) -> np.ndarray:
    """Outcomes of the digital loop from many initial states: rows (outcome, settle_s, peak |tau|).

    With ``estimator`` the controller sees the Kalman estimate from quantised
    positions instead of the true state."""
    layout = kernel.layout
    nx = 2 * layout.n
    internal_hz = internal_hz or max(10.0 * rate_hz, 10_000.0)
    substeps = max(1, int(round(internal_hz / rate_hz)))
    h = 1.0 / (rate_hz * substeps)
    buf = buf.copy()
    buf[layout.slice("dt")] = 1.0 / rate_hz
    bound = np.full(nx, np.inf) if state_bound is None else np.asarray(state_bound, dtype=np.float64)
    tolv = np.broadcast_to(np.asarray(tol, dtype=np.float64), (nx,)).copy()
    out = np.zeros((len(x0s), 3))
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    meas = _measurement_args(kernel, estimator, rate_hz)
    kernel.module.rollout_outcomes(buf, np.ascontiguousarray(x0s, dtype=np.float64), P, h, substeps,
                                   int(delay_steps), int(round(duration_s * rate_hz)), bound, tolv, out, *meas,
                                   bool(stop_on_failure))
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
) -> SimResult:
    """Run the closed loop from ``x0`` for ``duration_s``; ``buf`` holds gains and limits.

    In ``zoh`` mode the log has one row per control period (``rate_hz``); in
    ``continuous`` mode ``rate_hz`` is only the logging rate. The plant is
    integrated with RK4 at ``internal_hz`` (default: 10 x ``rate_hz``, at least
    10 kHz). ``progress(done_rows, total_rows)`` is called between chunks. With
    ``estimator`` (zoh only) the controller sees the Kalman estimate from quantised
    positions; the log keeps both the true state and what the controller saw.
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
        meas = _measurement_args(kernel, estimator, rate_hz)
        xhat, y, pred = np.zeros(2 * layout.n), np.zeros(layout.n), np.zeros(2 * layout.n)

        def run(chunk: np.ndarray, k0: int) -> int:
            return mod.simulate_zoh(buf, x, P, h, substeps, int(delay_steps), chunk, work,
                                    pending, applied, chi_used, k0, *meas, xhat, y, pred)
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
