"""The control loop's per-cycle estimate in one compiled call.

Why it exists: the cycle's estimate used to be two or three ``kf_update`` calls
and a Python loop for the filtered difference, ~3 us per cycle through Numba's
dispatcher (eight array arguments each) and the interpreter, all of it between
SENSOR received and COMMAND sent. Here the estimator's vectors live in one
packed float64 buffer and its matrices in another, and one compiled call does the
whole update (MEASURED.md: pack a cycle's inputs
into one preallocated array and call once). The control loop calls the compiled
functions (``measure_counts``, ``predict_only``) from inside its cycle decision
(:mod:`rtctl.cycle_decision`); :class:`CycleEstimator` owns the buffers and calls
the same functions from Python.

Layout of the state buffer (views are exposed as attributes)::

    [n, m, diff_alpha, rate_hz, use_kalman, delay, measured]  header
    xhat (2n)  xdiff (2n)  xctl (2n)  y (n)  y_prev (n)
    applied (m)  applied_before (m)  pred (2n)
    [channels, restart]  then per encoder channel:
    [y index, scale, offset counts, modulus, value, last raw, seen, raw]

``applied`` is the force over the current period, ``applied_before`` over the
one before; ``xctl`` is what the controller sees: the chosen estimate, predicted
one period on when the SENSOR is a period old (``delay = 1``).

The encoder channels let the loop hand over a SENSOR's raw wrapped counts:
``counts_step`` unwraps them (as ``firmware_protocol.CountUnwrapper``), scales
them into ``y`` and (re)starts the estimates on the first measurement after
arming, inside the same compiled call (the two unwrappers were ~1.5 us of the
cycle in Python).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .estimate import KalmanDesign

HEADER = 7
_MEASURED = 6


@njit(cache=True, nogil=True)
def _predict_update(s, o_x, o_y, o_u, mats, n, m, use_gain, o_pred):
    """x <- Ad x + Bd (u - tau_eq) [+ L (y - prediction)], in place in ``s``."""
    nx = 2 * n
    o_bd = nx * nx
    o_l = o_bd + nx * m
    o_tau = o_l + nx * n
    for i in range(nx):
        acc = 0.0
        for j in range(nx):
            acc += mats[i * nx + j] * s[o_x + j]
        for j in range(m):
            acc += mats[o_bd + i * m + j] * (s[o_u + j] - mats[o_tau + j])
        s[o_pred + i] = acc
    for i in range(nx):
        acc = s[o_pred + i]
        if use_gain:
            for j in range(n):
                acc += mats[o_l + i * n + j] * (s[o_y + j] - s[o_pred + j])
        s[o_x + i] = acc


@njit(cache=True, nogil=True)
def estimate_step(s, mats):
    """One cycle: fold y (if measured) into both estimates, then fill xctl."""
    n = int(s[0])
    m = int(s[1])
    alpha = s[2]
    rate = s[3]
    use_kalman = s[4] != 0.0
    delay = s[5] != 0.0
    measured = s[_MEASURED] != 0.0
    nx = 2 * n
    o_xhat = HEADER
    o_xdiff = o_xhat + nx
    o_xctl = o_xdiff + nx
    o_y = o_xctl + nx
    o_yprev = o_y + n
    o_applied = o_yprev + n
    o_before = o_applied + m
    o_pred = o_before + m
    # the input over the period that ended at the measurement
    o_umeas = o_applied if not delay else o_before
    _predict_update(s, o_xhat, o_y, o_umeas, mats, n, m, measured, o_pred)
    if measured:
        for i in range(n):
            r = (s[o_y + i] - s[o_yprev + i]) * rate
            s[o_xdiff + n + i] += alpha * (r - s[o_xdiff + n + i])
            s[o_xdiff + i] = s[o_y + i]
            s[o_yprev + i] = s[o_y + i]
    o_src = o_xhat if use_kalman else o_xdiff
    for i in range(nx):
        s[o_xctl + i] = s[o_src + i]
    if delay:
        # the measurement is one period old: predict it to now with the force applied since
        _predict_update(s, o_xctl, o_y, o_applied, mats, n, m, False, o_pred)


CHANNEL = 8  # slots per encoder channel
_IDX, _SCALE, _OFFSET, _MODULUS, _VALUE, _LAST, _SEEN, _RAW = range(CHANNEL)


@njit(cache=True, nogil=True)
def encoder_offset(n, m):
    """Where the encoder channels' block starts in the state buffer of an n-DOF, m-input plant."""
    return HEADER + 10 * n + 2 * m


@njit(cache=True, nogil=True)
def counts_step(s, mats):
    """Unwrap each channel's raw count into y, restart the estimates there if asked, then
    ``estimate_step`` with y measured."""
    n = int(s[0])
    m = int(s[1])
    nx = 2 * n
    o_xhat = HEADER
    o_xdiff = o_xhat + nx
    o_y = o_xdiff + 2 * nx
    o_yprev = o_y + n
    o_enc = encoder_offset(n, m)
    for c in range(int(s[o_enc])):
        o = o_enc + 2 + CHANNEL * c
        raw = int(s[o + _RAW])
        if s[o + _SEEN] == 0.0:
            value = raw  # the first sample at face value
            s[o + _SEEN] = 1.0
        else:
            modulus = int(s[o + _MODULUS])
            half = modulus // 2
            value = int(s[o + _VALUE]) + (raw - int(s[o + _LAST]) + half) % modulus - half
        s[o + _VALUE] = value
        s[o + _LAST] = raw
        s[o_y + int(s[o + _IDX])] = (value - s[o + _OFFSET]) * s[o + _SCALE]
    if s[o_enc + 1] != 0.0:
        for i in range(n):
            s[o_xhat + i] = s[o_y + i]
            s[o_xhat + n + i] = 0.0
            s[o_xdiff + i] = s[o_y + i]
            s[o_xdiff + n + i] = 0.0
            s[o_yprev + i] = s[o_y + i]
        s[o_enc + 1] = 0.0
    s[_MEASURED] = 1.0
    estimate_step(s, mats)


@njit(cache=True, nogil=True)
def measure_counts(s, mats, first, second, restart):
    """One measured cycle from the two encoder channels' raw wire counts: ``counts_step``
    with the raws (and the restart flag) written in first. Also called from the
    compiled cycle decision (:mod:`rtctl.cycle_decision`)."""
    o_enc = encoder_offset(int(s[0]), int(s[1]))
    channels = int(s[o_enc])
    if channels > 0:
        s[o_enc + 2 + _RAW] = first
    if channels > 1:
        s[o_enc + 2 + CHANNEL + _RAW] = second
    if restart:
        s[o_enc + 1] = 1.0
    counts_step(s, mats)


@njit(cache=True, nogil=True)
def predict_only(s, mats):
    """A cycle without a measurement: both estimates predicted one period on."""
    s[_MEASURED] = 0.0
    estimate_step(s, mats)


@njit(cache=True, nogil=True)
def xctl_offset(s):
    """Where ``xctl`` (the state the controller sees) starts in the state buffer."""
    return HEADER + 4 * int(s[0])


class CycleEstimator:
    """The loop's estimator buffers (the state and the matrices the compiled steps take)."""

    def __init__(self, kf: KalmanDesign, n: int, *, diff_alpha: float, rate_hz: float,
                 use_kalman: bool, delay_cycles: int,
                 encoders: tuple[tuple[int, float, int, int], ...] = ()) -> None:
        """``encoders``: for :meth:`update_counts`, one ``(y index, units per count, offset
        counts, wire bits)`` per channel; y[index] = (unwrapped count - offset) x units."""
        m = kf.Bd.shape[1]
        nx = 2 * n
        self.n, self.m = n, m
        o_enc = encoder_offset(n, m)
        self.state = np.zeros(o_enc + 2 + CHANNEL * len(encoders))
        self.state[:_MEASURED] = [n, m, diff_alpha, rate_hz, 1.0 if use_kalman else 0.0, float(delay_cycles)]
        self.state[o_enc] = len(encoders)
        for c, (index, scale, offset, bits) in enumerate(encoders):
            o = o_enc + 2 + CHANNEL * c
            self.state[o + _IDX], self.state[o + _SCALE], self.state[o + _OFFSET] = index, scale, offset
            self.state[o + _MODULUS] = 1 << bits
        self.mats = np.ascontiguousarray(np.concatenate([kf.Ad.ravel(), kf.Bd.ravel(), kf.L.ravel(), kf.tau_eq]),
                                         dtype=np.float64)
        views, offset = {}, HEADER
        for name, size in (("xhat", nx), ("xdiff", nx), ("xctl", nx), ("y", n), ("y_prev", n),
                           ("applied", m), ("applied_before", m), ("pred", nx)):
            views[name] = self.state[offset:offset + size]
            offset += size
        self.xhat, self.xdiff, self.xctl = views["xhat"], views["xdiff"], views["xctl"]
        self.y, self.y_prev = views["y"], views["y_prev"]
        self.applied, self.applied_before = views["applied"], views["applied_before"]

    def start(self) -> None:
        """First measurement in ``y``: both estimates start there, at rest."""
        n = self.n
        self.xhat[:n] = self.y
        self.xhat[n:] = 0.0
        self.xdiff[:n] = self.y
        self.xdiff[n:] = 0.0
        self.y_prev[:] = self.y

    # The loop's cycle calls the compiled steps from its decision, not these: they are the
    # estimator's Python-side calls (tests, tools), through Numba's dispatcher.
    def update(self, measured: bool) -> None:
        """One cycle's estimate: with the new ``y`` if ``measured``, else prediction only."""
        self.state[_MEASURED] = 1.0 if measured else 0.0
        estimate_step(self.state, self.mats)

    def update_counts(self, first: int, second: int, restart: bool) -> None:
        """One measured cycle from the two encoder channels' raw wire counts (in the order
        of ``encoders``); ``restart``: the estimates start afresh at this measurement."""
        measure_counts(self.state, self.mats, first, second, restart)
