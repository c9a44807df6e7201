"""Closed-loop simulation of a plant under its compiled kernel (used by ``rtctl sim``,
the tuner and the certificates).

The loops themselves are Numba code compiled *inside* each generated kernel
module (``ROLLOUT_SOURCE`` is appended to it by :mod:`rtctl.design.codegen`), so
that they call that module's ``step`` (one law, or a chain's switch and its law) and
the plant's ``rhs`` directly and are cached on disk with them. Two modes:

- ``zoh``: the digital loop: the kernel runs once per control period, its input
  is held (zero-order hold) over ``substeps`` RK4 steps of the plant; chi is
  advanced by the kernel (forward Euler, frozen while the input saturates). With
  exact states an optional delay of whole periods holds back the command; with
  encoders the controller sees the runtime's own estimator (:mod:`rtctl.cycle_estimator`,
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

# Columns of one run of ``batch_runs`` (printed into the generated code too).
COL_OUTCOME = 0      # OUTCOME_*
COL_SETTLE = 1       # control steps until every state stays within tol
COL_PEAK = 2         # largest |tau| applied
COL_RMS_REST = 3     # RMS of tau - tau_eq over the second half of the run
COL_SWING = 4        # control steps until the swing coordinate stays within swing_tol
COL_STEPS = 5        # control steps run
COL_FINAL = 6        # then the final state (2n), then max |x_i| over the second half (2n)
_COL_LINES = "\n".join(f"{k} = {v}" for k, v in dict(globals()).items() if k.startswith("COL_"))

ESTIMATOR_EXACT = 0  # the controller sees the true state
ESTIMATOR_COLD = 1   # Kalman filter started at the first reading at rest (as the runtime restarts it at arming)
ESTIMATOR_WARM = 2   # Kalman filter started on the true state (it has been watching the motion)

ROLLOUT_SOURCE = '''
from rtctl.cycle_estimator import HAVE as EST_HAVE, HIST as EST_HIST, O_HIST as EST_O_HIST, O_XCTL as EST_O_XCTL
from rtctl.cycle_estimator import O_XM as EST_O_XM, O_Y as EST_O_Y, fold as est_fold, predict_to as est_predict_to
''' + _OUTCOME_LINES + '''
''' + _COL_LINES + '''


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
def _controller_view(k, x, buf, meas_on, res, delay, est, mats, ring):
    \"\"\"Write into buf the state the controller sees at step k; False when it has none yet.

    Exact states (meas_on 0): the true state. Digital: the runtime's own estimator
    (rtctl.cycle_estimator): the quantised positions latched at step k reach it ``delay``
    periods later (the SENSOR's latency); each is folded in when it comes and the estimate
    is carried to now with the forces commanded since (predict_to). The first reading
    starts it at rest (meas_on 1: a push the estimator has not seen) or, meas_on 2, on the
    true velocity (the catch: the estimate adopted from a difference that tracked the motion).\"\"\"
    if meas_on == 0:
        for i in range(NX):
            buf[BUF_X + i] = x[i]
        return True
    slot = k % (delay + 1)
    for i in range(N):
        r = res[i]
        ring[slot, i] = x[i] if r == 0.0 else r * np.floor(x[i] / r + 0.5)
        ring[slot, N + i] = x[N + i]
    if k >= delay:
        j = k - delay
        js = j % (delay + 1)
        o_y = int(est[EST_O_Y])
        for i in range(N):
            est[o_y + i] = ring[js, i]
        first = est[EST_HAVE] == 0.0
        est_fold(est, mats, j)
        if first and meas_on == 2:
            o_xm = int(est[EST_O_XM])
            for i in range(N):
                est[o_xm + N + i] = ring[js, N + i]
    if est_predict_to(est, mats, k, False) < 0:
        return False
    o_c = int(est[EST_O_XCTL])
    for i in range(NX):
        buf[BUF_X + i] = est[o_c + i]
    return True


@njit(cache=True, nogil=True)
def _record(est, k, buf):
    \"\"\"The forces commanded at step k into the estimator's history (every input).\"\"\"
    o = int(est[EST_O_HIST]) + (k % int(est[EST_HIST])) * M_IN
    for j in range(M_IN):
        est[o + j] = buf[BUF_TAU + j]


@njit(cache=True, nogil=True)
def _control(k, x, buf, meas_on, res, delay, est, mats, ring):
    \"\"\"The controller's step k: its view, the kernel (zero force before it has a view).\"\"\"
    if not _controller_view(k, x, buf, meas_on, res, delay, est, mats, ring):
        for j in range(M_IN):
            buf[BUF_TAU + j] = 0.0
        return 0
    return step(buf)


@njit(cache=True, nogil=True)
def _apply_and_integrate(k, buf, x, P, h, substeps, delay, pending, applied, work, meas_on, est):
    \"\"\"Exact states: queue this step's command behind ``delay`` periods; digital: the delay
    was the SENSOR's, the command acts now (and is recorded for the estimator). Hold what
    is due over the period.\"\"\"
    if meas_on == 0:
        slot = k % (delay + 1)
        for j in range(M_IN):
            pending[slot, j] = buf[BUF_TAU + j]
        for j in range(M_IN):
            applied[j] = pending[(k - delay) % (delay + 1), j] if k >= delay else 0.0
    else:
        _record(est, k, buf)
        for j in range(M_IN):
            applied[j] = buf[BUF_TAU + j]
    for _ in range(substeps):
        rk4_step(x, applied, P, h, work)


@njit(cache=True, nogil=True)
def simulate_zoh(buf, x, P, h, substeps, delay, log, work, pending, applied, chi_used, k0,
                 meas_on, res, est, mats, ring):
    \"\"\"Digital loop; returns the number of log rows written (stops at a bad status).

    ``k0`` is the control-step index of the first row (runs are done in chunks).\"\"\"
    rows = log.shape[0]
    for r in range(rows):
        k = k0 + r
        status = _control(k, x, buf, meas_on, res, delay, est, mats, ring)
        for i in range(N2):
            chi_used[i] = buf[BUF_CHI + i]
        _log_row(log, r, buf, x, chi_used, status)
        if status != 0:
            return r + 1
        _apply_and_integrate(k, buf, x, P, h, substeps, delay, pending, applied, work, meas_on, est)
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
def _one_run(bb, x, P, h, substeps, delay, n_ctrl, state_bound, tol, meas_on, res, est0, mats, tau_eq,
             swing_index, swing_tol, row):
    \"\"\"One digital closed-loop run from x (changed in place) with the gains in bb; its figures into row.

    A run fails as soon as a state leaves ``state_bound`` (|x_i| <= bound_i), psi
    becomes near-singular or a value is non-finite; it converged when every state is
    within ``tol`` at the end; settle is the first step after which it stayed there.\"\"\"
    work = np.zeros((5, NX))
    pending = np.zeros((delay + 1, M_IN))
    applied = np.zeros(M_IN)
    est = est0.copy()
    ring = np.zeros((delay + 1, NX))
    outcome = OUTCOME_NOT_CONVERGED
    last_outside = -1
    last_swing = -1
    peak = 0.0
    sq = 0.0
    count = 0
    half = n_ctrl // 2
    for i in range(NX):
        row[COL_FINAL + NX + i] = 0.0
    k = 0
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
        if swing_index >= 0 and abs(x[swing_index]) > swing_tol:
            last_swing = k
        status = _control(k, x, bb, meas_on, res, delay, est, mats, ring)
        if status == 1:
            outcome = OUTCOME_PSI_SINGULAR
            break
        if status != 0:
            outcome = OUTCOME_NON_FINITE
            break
        for j in range(M_IN):
            peak = max(peak, abs(bb[BUF_TAU + j]))
        if k >= half:
            for j in range(M_IN):
                d = bb[BUF_TAU + j] - tau_eq[j]
                sq += d * d
            count += 1
            for i in range(NX):
                row[COL_FINAL + NX + i] = max(row[COL_FINAL + NX + i], abs(x[i]))
        _apply_and_integrate(k, bb, x, P, h, substeps, delay, pending, applied, work, meas_on, est)
        if not _finite(x, NX):
            outcome = OUTCOME_NON_FINITE
            break
    if outcome == OUTCOME_NOT_CONVERGED and last_outside < n_ctrl - 1:
        outcome = OUTCOME_CONVERGED
    row[COL_OUTCOME] = outcome
    row[COL_SETTLE] = last_outside + 1
    row[COL_PEAK] = peak
    row[COL_RMS_REST] = math.sqrt(sq / (count * M_IN)) if count > 0 else math.inf
    row[COL_SWING] = last_swing + 1
    row[COL_STEPS] = k + 1
    for i in range(NX):
        row[COL_FINAL + i] = x[i]
    return outcome


@njit(cache=True, nogil=True, parallel=True)
def batch_runs(bufs, x0s, P, h, substeps, delay, n_ctrl, state_bound, tols, meas_on, res, est0, matss, tau_eq,
               swing_index, swing_tol, out):
    \"\"\"Every buffer (row of bufs: a controller, judged within tols[b], its estimator's
    matrices matss[b]) from every initial state (row of x0s), in parallel: out[b, s] the
    figures of the run (COL_*).\"\"\"
    B = bufs.shape[0]
    S = x0s.shape[0]
    for t in prange(B * S):
        b = t // S
        s = t % S
        bb = bufs[b].copy()
        x = x0s[s].copy()
        _one_run(bb, x, P, h, substeps, delay, n_ctrl, state_bound, tols[b], meas_on, res, est0, matss[b], tau_eq,
                 swing_index, swing_tol, out[b, s])


@njit(cache=True, nogil=True, parallel=True)
def batch_pairs(bufs, x0s, which, P, h, substeps, delay, n_ctrl, state_bound, tols, meas_on, res, est0, matss,
                tau_eq, swing_index, swing_tol, out):
    \"\"\"Run s of out from x0s[s] with the controller bufs[which[s]] (tols, matss likewise), in parallel.\"\"\"
    for s in prange(x0s.shape[0]):
        b = which[s]
        bb = bufs[b].copy()
        x = x0s[s].copy()
        _one_run(bb, x, P, h, substeps, delay, n_ctrl, state_bound, tols[b], meas_on, res, est0, matss[b], tau_eq,
                 swing_index, swing_tol, out[s])


@njit(cache=True, nogil=True, parallel=True)
def batch_bisect(bufs, dirs, lo, hi, iters, P, h, substeps, delay, n_ctrl, state_bound, tols, meas_on, res,
                 est0, matss, tau_eq, out):
    \"\"\"For every buffer and direction, in parallel: the largest s in [lo, hi] with a converged
    run from s * direction, by ``iters`` bisection steps (0 when lo itself fails; hi when hi
    converges). out[b, d] = (s, settle steps at s).\"\"\"
    B = bufs.shape[0]
    D = dirs.shape[0]
    for t in prange(B * D):
        b = t // D
        d = t % D
        tol = tols[b]
        mats = matss[b]
        row = np.zeros(COL_FINAL + 2 * NX)
        x = np.zeros(NX)
        a = lo
        c = hi
        for i in range(NX):
            x[i] = c * dirs[d, i]
        if _one_run(bufs[b].copy(), x, P, h, substeps, delay, n_ctrl, state_bound, tol, meas_on, res, est0,
                    mats, tau_eq, -1, 0.0, row) == OUTCOME_CONVERGED:
            out[b, d, 0] = c
            out[b, d, 1] = row[COL_SETTLE]
            continue
        for i in range(NX):
            x[i] = a * dirs[d, i]
        if _one_run(bufs[b].copy(), x, P, h, substeps, delay, n_ctrl, state_bound, tol, meas_on, res, est0,
                    mats, tau_eq, -1, 0.0, row) != OUTCOME_CONVERGED:
            out[b, d, 0] = 0.0
            out[b, d, 1] = -1.0
            continue
        settle = row[COL_SETTLE]
        for _ in range(iters):
            m = 0.5 * (a + c)
            for i in range(NX):
                x[i] = m * dirs[d, i]
            if _one_run(bufs[b].copy(), x, P, h, substeps, delay, n_ctrl, state_bound, tol, meas_on, res, est0,
                        mats, tau_eq, -1, 0.0, row) == OUTCOME_CONVERGED:
                a = m
                settle = row[COL_SETTLE]
            else:
                c = m
        out[b, d, 0] = a
        out[b, d, 1] = settle


@njit(cache=True, nogil=True)
def rollout_outcomes(buf, x0s, P, h, substeps, delay, n_ctrl, state_bound, tol, out,
                     meas_on, res, est0, mats, tau_eq, stop_on_failure):
    \"\"\"Digital closed loop from each row of x0s, one after the other; out[b] = (outcome,
    settle_steps, peak |tau|). With ``stop_on_failure`` the rows after the first failed
    one are not run (outcome -1): a region search that walks outwards needs no more.\"\"\"
    row = np.zeros(COL_FINAL + 2 * NX)
    for b in range(x0s.shape[0]):
        outcome = _one_run(buf.copy(), x0s[b].copy(), P, h, substeps, delay, n_ctrl, state_bound, tol, meas_on,
                           res, est0, mats, tau_eq, -1, 0.0, row)
        out[b, 0] = outcome
        out[b, 1] = row[COL_SETTLE]
        out[b, 2] = row[COL_PEAK]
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


def estimator_arrays(kernel: "Kernel", estimator: "KalmanDesign | None", rate_hz: float, delay_steps: int,
                     filter_gain: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The runtime estimator's packed state (a template each run copies) and matrices for
    the compiled loops (:mod:`rtctl.cycle_estimator`); placeholders for exact states.
    ``filter_gain``: another Kalman gain L than the design's (the tuner's candidates)."""
    from .cycle_estimator import CycleEstimator, history_length
    from .estimate import no_estimator

    est = estimator or no_estimator(kernel.plant)
    if estimator is not None and abs(estimator.dt - 1.0 / rate_hz) > 1e-12:
        raise ValueError(f"the estimator was designed for {1 / estimator.dt:g} Hz, the loop runs at {rate_hz:g} Hz")
    ce = CycleEstimator(est, kernel.plant.n, diff_alpha=1.0, rate_hz=rate_hz, use_kalman=True,
                        history=history_length(int(delay_steps) + 1))
    mats = ce.mats
    if filter_gain is not None:
        L = np.asarray(filter_gain, dtype=np.float64)
        mats = np.ascontiguousarray(np.concatenate([est.Ad.ravel(), est.Bd.ravel(), L.ravel(), est.tau_eq]))
    return ce.state.copy(), mats


def _measurement_args(kernel: "Kernel", estimator: "KalmanDesign | None", rate_hz: float,
                      start: str = "cold") -> tuple[int, np.ndarray, np.ndarray]:
    """(meas_on, resolution, tau_eq) of the compiled loops."""
    from .estimate import no_estimator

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
                gains: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tolerances (B, 2n), the estimator's template and matrices (B, .): the spec's, or
    one tolerance and Kalman gain per controller."""
    t = np.broadcast_to(tolv, (B, len(tolv))) if tols is None else np.asarray(tols, dtype=np.float64)
    if t.shape[0] != B:
        raise ValueError("tols need one row per controller")
    est0, mats = estimator_arrays(kernel, spec.estimator, spec.rate_hz, spec.delay_steps)
    if gains is None:
        M = np.broadcast_to(mats, (B, len(mats)))
    else:
        g = np.asarray(gains, dtype=np.float64)
        if g.shape[0] != B:
            raise ValueError("filter gains need one per controller")
        M = np.stack([estimator_arrays(kernel, spec.estimator, spec.rate_hz, spec.delay_steps, gi)[1]
                      if spec.estimator is not None else mats for gi in g])
    return np.ascontiguousarray(t), est0, np.ascontiguousarray(M)


def batch_runs(kernel: "Kernel", bufs: np.ndarray, x0s: np.ndarray, spec: LoopSpec,
               params: np.ndarray | None = None, tols: np.ndarray | None = None,
               filter_gains: np.ndarray | None = None) -> np.ndarray:
    """Every controller buffer (rows of ``bufs``) from every initial state, in parallel:
    an array (B, S, COL_FINAL + 4n) of each run's figures (``COL_*``; settle times in steps).
    ``tols`` (B, 2n) and ``filter_gains`` (B, 2n, n) give each controller its own
    tolerance and Kalman gain (the estimator is part of a design)."""
    bufs = _buffers(kernel, bufs, spec.rate_hz)
    x0s = np.ascontiguousarray(np.atleast_2d(x0s), dtype=np.float64)
    nx = 2 * kernel.layout.n
    out = np.zeros((len(bufs), len(x0s), COL_FINAL + 2 * nx))
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    h, substeps, delay, n_ctrl, bound, tolv, meas, res, tau_eq = spec.args(kernel)
    T, est0, M = _per_buffer(kernel, spec, len(bufs), tolv, tols, filter_gains)
    kernel.module.batch_runs(bufs, x0s, P, h, substeps, delay, n_ctrl, bound, T, meas, res, est0, M, tau_eq,
                             int(spec.swing_index), float(spec.swing_tol), out)
    return out


def batch_pairs(kernel: "Kernel", bufs: np.ndarray, x0s: np.ndarray, which: np.ndarray, spec: LoopSpec,
                params: np.ndarray | None = None, tols: np.ndarray | None = None,
                filter_gains: np.ndarray | None = None) -> np.ndarray:
    """Run s from x0s[s] under the controller bufs[which[s]], all in parallel: (S, columns)."""
    bufs = _buffers(kernel, bufs, spec.rate_hz)
    x0s = np.ascontiguousarray(np.atleast_2d(x0s), dtype=np.float64)
    nx = 2 * kernel.layout.n
    out = np.zeros((len(x0s), COL_FINAL + 2 * nx))
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    h, substeps, delay, n_ctrl, bound, tolv, meas, res, tau_eq = spec.args(kernel)
    T, est0, M = _per_buffer(kernel, spec, len(bufs), tolv, tols, filter_gains)
    kernel.module.batch_pairs(bufs, x0s, np.ascontiguousarray(which, dtype=np.int64), P, h, substeps, delay,
                              n_ctrl, bound, T, meas, res, est0, M, tau_eq, int(spec.swing_index),
                              float(spec.swing_tol), out)
    return out


def batch_bisect(kernel: "Kernel", bufs: np.ndarray, dirs: np.ndarray, spec: LoopSpec, *, lo: float, hi: float,
                 iters: int, params: np.ndarray | None = None, tols: np.ndarray | None = None,
                 filter_gains: np.ndarray | None = None) -> np.ndarray:
    """Largest recovered scale of every direction for every controller, by bisection in
    [lo, hi] (assumes the recovered scales of a direction are an interval from 0):
    (B, D, 2) = (scale, settle seconds at it; -1 when lo fails)."""
    bufs = _buffers(kernel, bufs, spec.rate_hz)
    dirs = np.ascontiguousarray(np.atleast_2d(dirs), dtype=np.float64)
    out = np.zeros((len(bufs), len(dirs), 2))
    P = kernel.params if params is None else np.asarray(params, dtype=np.float64)
    h, substeps, delay, n_ctrl, bound, tolv, meas, res, tau_eq = spec.args(kernel)
    T, est0, M = _per_buffer(kernel, spec, len(bufs), tolv, tols, filter_gains)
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
    (:mod:`rtctl.cycle_estimator`) of quantised positions that reach it ``delay_steps``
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
