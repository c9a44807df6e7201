"""Template of the closed-loop simulation loops compiled inside each generated kernel module.

This file is not imported to be run: :func:`rtctl.controller.templates.rollout_source`
appends its text, without the placeholder block below, to each generated kernel module
(:mod:`rtctl.controller.codegen`, :mod:`rtctl.controller.lqr`). That module's preamble
defines the sizes (``N``, ``NX``, ``N2``, ``M_IN``), the kernel buffer's and the log's
offsets (``BUF_*``, ``LOG_*``), the plant's ``rhs`` and ``rk4_step`` and the kernel's
``step``, so Numba compiles these loops against that kernel and that plant as globals
and caches them beside the generated file. It is a valid module so that linters and
readers see ordinary code. The outcome codes and summary columns are
:mod:`rtctl.controller.rollout_loops`' constants; the estimator is the runtime's own
(:mod:`rtctl.controller.cycle_estimator`).
"""

import math

import numpy as np
from numba import njit, prange

from rtctl.controller.cycle_estimator import HAVE as EST_HAVE, HIST as EST_HIST, O_HIST as EST_O_HIST
from rtctl.controller.cycle_estimator import O_XCTL as EST_O_XCTL, O_XM as EST_O_XM, O_Y as EST_O_Y
from rtctl.controller.cycle_estimator import fold as est_fold, predict_to as est_predict_to, settle as est_settle
from rtctl.controller.rollout_loops import (COL_FINAL, COL_OUTCOME, COL_PEAK, COL_RMS_REST, COL_SETTLE, COL_STEPS,
                                            COL_SWING, DIVERGENCE_GUARD, OUTCOME_CONVERGED, OUTCOME_NON_FINITE,
                                            OUTCOME_NOT_CONVERGED, OUTCOME_NOT_RUN, OUTCOME_PSI_SINGULAR,
                                            OUTCOME_STATE_LIMIT, ROW_BLOCKS)

# rtctl: placeholders begin (the generated kernel module's preamble defines these)
N = NX = N2 = M_IN = 1
BUF_X = BUF_CHI = BUF_DT = BUF_U = BUF_TAU = BUF_Z1 = BUF_Z2 = BUF_PSI_DET = 0
LOG_X = LOG_XHAT = LOG_CHI = LOG_U = LOG_TAU = LOG_Z1 = LOG_Z2 = LOG_PSI_DET = LOG_STATUS = 0
step = rhs = rk4_step = None
# rtctl: placeholders end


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
    """Write into buf the state the controller sees at step k; False when it has none yet.

    Exact states (meas_on 0): the true state. Digital: the runtime's own estimator
    (rtctl.controller.cycle_estimator): the quantised positions latched at step k reach it ``delay``
    periods later (the SENSOR's latency); each is folded in when it comes and the estimate
    is carried to now with the forces commanded since (predict_to). The first reading
    starts it at rest (meas_on 1: a push the estimator has not seen) or, meas_on 2, on the
    true velocity (the catch: the estimate adopted from a difference that tracked the motion)."""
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
        if first:
            # the filter had been running at rest (the push is one it has not seen: it must
            # find it in the innovations), or had watched the motion (meas_on 2)
            est_settle(est)
            if meas_on == 2:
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
    """The forces commanded at step k into the estimator's history (every input)."""
    o = int(est[EST_O_HIST]) + (k % int(est[EST_HIST])) * M_IN
    for j in range(M_IN):
        est[o + j] = buf[BUF_TAU + j]


@njit(cache=True, nogil=True)
def _control(k, x, buf, meas_on, res, delay, est, mats, ring):
    """The controller's step k: its view, the kernel (zero force before it has a view)."""
    if not _controller_view(k, x, buf, meas_on, res, delay, est, mats, ring):
        for j in range(M_IN):
            buf[BUF_TAU + j] = 0.0
        return 0
    return step(buf)


@njit(cache=True, nogil=True)
def _apply_and_integrate(k, buf, x, P, h, substeps, delay, pending, applied, work, meas_on, est):
    """Exact states: queue this step's command behind ``delay`` periods; digital: the delay
    was the SENSOR's, the command acts now (and is recorded for the estimator). Hold what
    is due over the period."""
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
    """Digital loop; returns the number of log rows written (stops at a bad status).

    ``k0`` is the control-step index of the first row (runs are done in chunks)."""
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
    """Continuous loop (law at every RK4 stage, chi a state); returns log rows written."""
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
    """One digital closed-loop run from x (changed in place) with the gains in bb; its figures into row.

    A run fails as soon as a state leaves ``state_bound`` (|x_i| <= bound_i), psi
    becomes near-singular or a value is non-finite; it converged when every state is
    within ``tol`` at the end; settle is the first step after which it stayed there."""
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
        row[COL_FINAL + 2 * NX + i] = 0.0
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
                row[COL_FINAL + 2 * NX + i] += x[i]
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
        row[COL_FINAL + 2 * NX + i] = row[COL_FINAL + 2 * NX + i] / count if count > 0 else math.nan
    return outcome


@njit(cache=True, nogil=True, parallel=True)
def batch_runs(bufs, x0s, P, h, substeps, delay, n_ctrl, state_bound, tols, meas_on, res, est0, matss, tau_eq,
               swing_index, swing_tol, out):
    """Every buffer (row of bufs: a controller, judged within tols[b], its estimator's
    matrices matss[b]) from every initial state (row of x0s), in parallel: out[b, s] the
    figures of the run (COL_*)."""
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
    """Run s of out from x0s[s] with the controller bufs[which[s]] (tols, matss likewise), in parallel."""
    for s in prange(x0s.shape[0]):
        b = which[s]
        bb = bufs[b].copy()
        x = x0s[s].copy()
        _one_run(bb, x, P, h, substeps, delay, n_ctrl, state_bound, tols[b], meas_on, res, est0, matss[b], tau_eq,
                 swing_index, swing_tol, out[s])


@njit(cache=True, nogil=True, parallel=True)
def batch_bisect(bufs, dirs, lo, hi, iters, P, h, substeps, delay, n_ctrl, state_bound, tols, meas_on, res,
                 est0, matss, tau_eq, out):
    """For every buffer and direction, in parallel: the largest s in [lo, hi] with a converged
    run from s * direction, by ``iters`` bisection steps (0 when lo itself fails; hi when hi
    converges). out[b, d] = (s, settle steps at s)."""
    B = bufs.shape[0]
    D = dirs.shape[0]
    for t in prange(B * D):
        b = t // D
        d = t % D
        tol = tols[b]
        mats = matss[b]
        row = np.zeros(COL_FINAL + ROW_BLOCKS * NX)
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
    """Digital closed loop from each row of x0s, one after the other; out[b] = (outcome,
    settle_steps, peak |tau|). With ``stop_on_failure`` the rows after the first failed
    one are not run (outcome -1): a region search that walks outwards needs no more."""
    row = np.zeros(COL_FINAL + ROW_BLOCKS * NX)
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
    """det psi of the law at each row of X (chi and gains from buf)."""
    bb = buf.copy()
    for b in range(X.shape[0]):
        for i in range(NX):
            bb[BUF_X + i] = X[b, i]
        step(bb)
        out[b] = bb[BUF_PSI_DET]
