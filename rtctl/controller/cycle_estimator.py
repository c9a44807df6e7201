"""The control loop's estimate: measurements folded in when they come, predicted to now.

A SENSOR is latched by the driver at SYNC(j) and reaches the host some time later:
in the same period (the usual case on a quiet machine), a period or more later (a
busy machine, a slow link, an injected delay), or never (a lost frame). The loop
acts at cycle k on whatever it has, so the estimator keeps two things apart:

* the filtered state ``xm`` at the cycle ``jm`` of the newest measurement folded in
  (Kalman filter on the linearisation, :mod:`rtctl.controller.estimate`: its steady gain, or the
  time-varying gains that re-learn the velocities after a restart or a push, an
  innovation beyond a few counts; a reading no motion of the rig can give, an encoder
  glitch, is held off for a few periods; beside it a filtered difference of the counts);
* the forces commanded in the last ``H`` cycles (``record_force``), the input each
  period really had.

``fold`` takes a measurement of cycle ``j > jm`` whenever it arrives: ``xm`` is
predicted open loop across the cycles whose SENSORs never came, then predicted and
updated at ``j``. ``predict_to(k)`` gives ``xctl``, what the controller sees: the
chosen estimate carried from ``jm`` to ``k`` with the forces applied since. A
SENSOR one period old (``loop.sensor_delay_cycles = 1``), three periods old (an
injected 3 ms at 1 kHz), late, or lost all go through the same two calls; a
SENSOR older than ``jm`` (duplicated, reordered, or overtaken) is stale and
ignored.

Why one packed buffer and module-level compiled functions: the cycle's compiled
decision (:mod:`rtctl.runtime.cycle_decision`) calls them from inside its own compiled
call (Numba calls a compiled function from another only as a global), and one
array argument is the cheapest call from Python (MEASURED.md). The buffer's
layout is :class:`EstimatorLayout`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .estimate import KalmanDesign, MatsLayout, estimator_mats
from .layout import PackedBlocks

# -- the header: named slots (the blocks after it are placed by EstimatorLayout) --------
N, M, DIFF_ALPHA, RATE, USE_KALMAN, HIST, LAST_CYCLE, HAVE = range(8)
O_XM, O_XDIFF, O_XCTL, O_Y, O_YPREV, O_PRED, O_WORK, O_HIST, O_ENC = range(8, 17)
# the gain schedule: its length S, the step of it the next update uses (>= S: the steady
# gain), and how many pushes it has seen since the buffer was made
SCHED_LEN, SCHED_AT, PUSHES = range(17, 20)
# where each matrix starts in the matrices' array (estimate.MatsLayout, written at creation)
M_AD, M_BD, M_L, M_TAU, M_PUSH, M_SCHED = range(20, 26)
# the glitch gate (estimate.GATE_COUNTS): where its thresholds start, how many readings in a
# row it has held off now, how many since the buffer was made, where the residual the last
# reading it let through left starts (the ``resid`` block), and how many settled readings
# in a row have come without a push (it opens after a schedule's length of them)
M_GATE, GATED_RUN, GATED, O_RESID, QUIET = range(26, 31)
HEADER = 31

CHANNEL = 9  # slots per encoder channel
_IDX, _SCALE, _OFFSET, _MODULUS, _VALUE, _LAST, _SEEN, _RAW, _TURN = range(CHANNEL)


@dataclass(frozen=True)
class EstimatorLayout(PackedBlocks):
    """Where each block of the state buffer starts (after the header's named slots), for
    an n-DOF, m-input plant with a force history of ``history`` cycles and ``channels``
    encoder channels."""

    START = HEADER
    n: int
    m: int
    history: int
    channels: int

    @property
    def blocks(self) -> tuple[tuple[str, int], ...]:
        nx = 2 * self.n
        return (("xm", nx), ("xdiff", nx), ("xctl", nx), ("y", self.n), ("y_prev", self.n), ("pred", nx),
                ("work", nx), ("hist", self.history * self.m), ("resid", self.n),
                ("enc", 2 + CHANNEL * self.channels))


def history_length(cycles: int) -> int:
    """The force history's length: a power of two above ``cycles`` (the oldest
    measurement the estimator must still be able to carry to now), at least 8."""
    return max(8, 1 << math.ceil(math.log2(cycles + 1)))


@njit(cache=True, nogil=True)
def _predict(s, mats, o_from, o_to, u_cycle):
    """s[o_to] <- Ad s[o_from] + Bd (u(u_cycle) - tau_eq); o_from may equal o_to."""
    nx = 2 * int(s[N])
    m = int(s[M])
    o_ad, o_bd, o_tau = int(s[M_AD]), int(s[M_BD]), int(s[M_TAU])
    o_u = int(s[O_HIST]) + (u_cycle % int(s[HIST])) * m
    o_w = int(s[O_WORK])
    for i in range(nx):
        acc = 0.0
        for j in range(nx):
            acc += mats[o_ad + i * nx + j] * s[o_from + j]
        for j in range(m):
            acc += mats[o_bd + i * m + j] * (s[o_u + j] - mats[o_tau + j])
        s[o_w + i] = acc
    for i in range(nx):
        s[o_to + i] = s[o_w + i]


@njit(cache=True, nogil=True)
def _start(s, j):
    """Both estimates start at the measurement y of cycle j, at rest."""
    n = int(s[N])
    o_xm, o_xd, o_y, o_yp = int(s[O_XM]), int(s[O_XDIFF]), int(s[O_Y]), int(s[O_YPREV])
    for i in range(n):
        s[o_xm + i] = s[o_y + i]
        s[o_xm + n + i] = 0.0
        s[o_xd + i] = s[o_y + i]
        s[o_xd + n + i] = 0.0
        s[o_yp + i] = s[o_y + i]
    s[LAST_CYCLE] = j
    s[HAVE] = 1.0
    s[SCHED_AT] = 0.0  # the velocities are unknown: the time-varying gains from here
    s[GATED_RUN] = 0.0
    s[QUIET] = 0.0  # and no gate until quiet: the model's misses are the filter's to learn
    o_r = int(s[O_RESID])
    for i in range(n):
        s[o_r + i] = 0.0


@njit(cache=True, nogil=True)
def _beyond_gate(s, mats, gap):
    """Whether the reading moved on some gated coordinate by more than its gate beyond what
    the estimate predicted, since the last reading let through: (y - pred) - (y_t - xm_t),
    the innovation less the residual the update left then. What the model misses grows
    slowly, however large the estimate's error has grown (a law far from its linearisation,
    a filter still learning the velocities); a glitch jumps. The gate grows with the ``gap``
    periods since the previous reading (lost SENSORs: the model has had longer to miss), not
    with the readings held off: a glitch that stays is believed by the hold, not let in
    by a gate grown wide."""
    n = int(s[N])
    o_y, o_pred, o_r, o_gate = int(s[O_Y]), int(s[O_PRED]), int(s[O_RESID]), int(s[M_GATE])
    for r in range(n):
        if mats[o_gate + r] > 0.0 and abs(s[o_y + r] - s[o_pred + r] - s[o_r + r]) > mats[o_gate + r] * gap:
            return True
    return False


@njit(cache=True, nogil=True)
def _calm(s, mats):
    """Whether every gated coordinate is predicted to move, and to change its velocity, by
    no more than its push threshold in a period (the pendulum: 2 counts, 6 rad/s and 6000
    rad/s^2 at 1 kHz; balancing, the cart-pole's stays under 1 rad/s and 30 rad/s^2): a
    balancing rig, not a violent transient. ``xm`` still holds the estimate the
    prediction started from."""
    n = int(s[N])
    o_pred, o_xm, o_gate, o_push = int(s[O_PRED]), int(s[O_XM]), int(s[M_GATE]), int(s[M_PUSH])
    for r in range(n):
        if mats[o_gate + r] > 0.0:
            bound = mats[o_push + r] * s[RATE]
            if abs(s[o_pred + n + r]) > bound or abs(s[o_pred + n + r] - s[o_xm + n + r]) > bound:
                return False
    return True


@njit(cache=True, nogil=True)
def fold(s, mats, j):
    """Fold the measurement in ``y`` (latched at host cycle ``j``) into the estimates.

    Returns False, changing nothing, when it is not newer than the last one folded
    (stale). The first measurement after :func:`restart`, or one older than the force
    history reaches, starts both estimates there."""
    if s[HAVE] != 0.0 and j <= s[LAST_CYCLE]:
        return False
    if s[HAVE] == 0.0 or j - s[LAST_CYCLE] >= s[HIST]:
        _start(s, j)
        return True
    n = int(s[N])
    o_xm, o_y, o_pred = int(s[O_XM]), int(s[O_Y]), int(s[O_PRED])
    jm = int(s[LAST_CYCLE])
    # across the cycles whose SENSORs never came: open loop, with the forces applied then
    for c in range(jm, j - 1):
        _predict(s, mats, o_xm, o_xm, c)
    # the period that ended at the measurement, then the update
    _predict(s, mats, o_xm, o_pred, j - 1)
    nx = 2 * n
    o_l, o_push = int(s[M_L]), int(s[M_PUSH])
    at, steps = int(s[SCHED_AT]), int(s[SCHED_LEN])
    gated = False
    settled = at >= steps and steps > 0
    quiet = settled and s[QUIET] >= steps
    # A glitch? Only where the filter predicts the rig to a fraction of a count: quiet (the
    # steady gain, and a schedule's length of readings since it settled without a push)
    # while the gated coordinates are calm (their motion and its change within the push
    # threshold a period). Not while a schedule re-learns the velocities of a start or of a
    # push, nor through a violent transient, pushed again and again: there the linear model
    # misses by more than the gate, and a gate open there held off the rig's own motion (the
    # VTOL's LQR lost its digital book start, the acrobot's LQR half its digital reach). A
    # glitch whose first sample is small enough to pass for a push (2-6 counts) therefore
    # goes through: the schedule's first gain reads 4 counts as 9 rad/s, and the readings
    # after it, true or not, no longer look like the prediction.
    if quiet and _calm(s, mats) and _beyond_gate(s, mats, j - jm):
        if s[GATED_RUN] < mats[int(s[M_GATE]) + n]:  # the hold, after the thresholds
            gated = True  # keep the prediction; the counts still feed the difference below
            s[GATED_RUN] += 1.0
            s[GATED] += 1.0
        else:  # held off for as long as a glitch lasts: the rig did move. The positions
            # jump to the reading (else the schedule's next innovations are held off in turn)
            # and the schedule re-learns the velocities from there, as after a push
            for r in range(n):
                if mats[int(s[M_GATE]) + r] > 0.0:
                    s[o_pred + r] = s[o_y + r]
            at = 0
            s[PUSHES] += 1.0
            s[GATED_RUN] = 0.0
            s[QUIET] = 0.0
    else:
        s[GATED_RUN] = 0.0
        if settled:  # is this innovation a push the model did not predict?
            s[QUIET] += 1.0
            for r in range(n):
                if mats[o_push + r] > 0.0 and abs(s[o_y + r] - s[o_pred + r]) > mats[o_push + r]:
                    at = 0
                    s[PUSHES] += 1.0
                    s[QUIET] = 0.0
                    break
    # xm is always the Kalman estimate; USE_KALMAN picks what xctl carries
    if gated:  # the prediction stands; the schedule and the residual wait for a reading let in
        for i in range(nx):
            s[o_xm + i] = s[o_pred + i]
    else:
        if at < steps:
            o_l = int(s[M_SCHED]) + at * nx * n  # step ``at`` of the schedule's S gains
            s[SCHED_AT] = at + 1
        for i in range(nx):
            acc = s[o_pred + i]
            for r in range(n):
                acc += mats[o_l + i * n + r] * (s[o_y + r] - s[o_pred + r])
            s[o_xm + i] = acc
        o_r = int(s[O_RESID])  # the residual this update leaves: where the next reading is judged from
        for r in range(n):
            s[o_r + r] = s[o_y + r] - s[o_xm + r]
    # the filtered difference, over the cycles since the previous measurement
    o_xd, o_yp = int(s[O_XDIFF]), int(s[O_YPREV])
    gap = j - jm
    alpha = s[DIFF_ALPHA]
    for i in range(n):
        rate = (s[o_y + i] - s[o_yp + i]) * s[RATE] / gap
        s[o_xd + n + i] += alpha * (rate - s[o_xd + n + i])
        s[o_xd + i] = s[o_y + i]
        s[o_yp + i] = s[o_y + i]
    s[LAST_CYCLE] = j
    return True


@njit(cache=True, nogil=True)
def predict_to(s, mats, k, model_free):
    """``xctl``: the chosen estimate carried from the last measurement to cycle ``k`` with
    the forces applied since; returns the measurement's age ``k - jm`` in cycles (-1:
    no estimate yet, xctl untouched).

    ``model_free``: carry the filtered difference instead of the Kalman estimate. Before
    the catch a hand moves the pendulum, which the model knows nothing of: a pendulum
    held still at 0.1 rad drove the filter to 0.138 rad and 0.37 rad/s (the model says
    it must fall), outside the catch window for good."""
    if s[HAVE] == 0.0:
        return -1
    n = int(s[N])
    o_ctl = int(s[O_XCTL])
    o_src = int(s[O_XM]) if s[USE_KALMAN] != 0.0 and not model_free else int(s[O_XDIFF])
    for i in range(2 * n):
        s[o_ctl + i] = s[o_src + i]
    jm = int(s[LAST_CYCLE])
    age = k - jm
    steps = age if age < s[HIST] else int(s[HIST]) - 1
    for c in range(k - steps, k):
        _predict(s, mats, o_ctl, o_ctl, c)
    return age


@njit(cache=True, nogil=True)
def adopt_model_free(s):
    """The Kalman estimate starts from the filtered difference (at the catch: from here
    on the model describes the rig)."""
    o_xm, o_xd = int(s[O_XM]), int(s[O_XDIFF])
    for i in range(2 * int(s[N])):
        s[o_xm + i] = s[o_xd + i]
    settle(s)


@njit(cache=True, nogil=True)
def settle(s):
    """The estimate is taken as settled: the steady gain from here, until a push."""
    s[SCHED_AT] = s[SCHED_LEN]
    s[GATED_RUN] = 0.0
    s[QUIET] = 0.0  # the gate opens once it has stayed settled a while


@njit(cache=True, nogil=True)
def record_force(s, k, force):
    """The force commanded in cycle ``k`` (it acts over the period that starts at SYNC(k));
    every input of a multi-input plant gets ``force`` (the runtime's plants have one)."""
    m = int(s[M])
    o = int(s[O_HIST]) + (k % int(s[HIST])) * m
    for i in range(m):
        s[o + i] = force


@njit(cache=True, nogil=True)
def first_count(raw, offset, modulus, turn):
    """The first count of a channel, reduced as every later one is: the wire's value nearest
    to ``offset`` modulo the wire's width, then, for an angle (``turn`` counts a revolution,
    0 for a length), within half a turn of it. Taken at face value, a count whose zero sits
    near the wire's wrap read a pendulum at +0.1 rad as -6.18 rad."""
    half = modulus // 2
    delta = (raw - offset + half) % modulus - half
    if turn > 0:
        delta = (delta + turn // 2) % turn - turn // 2
    return offset + delta


def forget_counts(state: np.ndarray) -> None:
    """The next SENSOR's counts are a first sample again (a driver that rebooted restarted
    its accumulators: the old wrap tracking no longer applies)."""
    o_enc = int(state[O_ENC])
    for c in range(int(state[o_enc])):
        state[o_enc + 2 + CHANNEL * c + _SEEN] = 0.0


@njit(cache=True, nogil=True)
def unwrap_counts(s, first, second):
    """The two encoder channels' raw wire counts, unwrapped and scaled into ``y``."""
    o_enc = int(s[O_ENC])
    o_y = int(s[O_Y])
    channels = int(s[o_enc])
    for c in range(channels):
        o = o_enc + 2 + CHANNEL * c
        raw = first if c == 0 else second
        modulus = int(s[o + _MODULUS])
        half = modulus // 2
        if s[o + _SEEN] == 0.0:
            value = first_count(raw, int(s[o + _OFFSET]), modulus, int(s[o + _TURN]))
            s[o + _SEEN] = 1.0
        else:
            value = int(s[o + _VALUE]) + (raw - int(s[o + _LAST]) + half) % modulus - half
        s[o + _VALUE] = value
        s[o + _LAST] = raw
        s[o + _RAW] = raw
        s[o_y + int(s[o + _IDX])] = (value - s[o + _OFFSET]) * s[o + _SCALE]


@njit(cache=True, nogil=True)
def measure_counts(s, mats, first, second, j):
    """A SENSOR's raw counts latched at host cycle ``j``: unwrapped, scaled and folded in.
    The unwrappers see every SENSOR that is not older than the last one folded (their
    wrap tracking needs the newest count); returns what :func:`fold` returns."""
    if s[HAVE] != 0.0 and j <= s[LAST_CYCLE]:
        return False
    unwrap_counts(s, first, second)
    return fold(s, mats, j)


@njit(cache=True, nogil=True)
def rebase_turns(s, index, turns):
    """The angle ``y[index]``, every estimate of it and its channel's count, less ``turns``
    whole turns: at a catch from a swing-up the law balances about upright, not 2 pi k
    from it, and the Kalman filter's linear model must see the same. False (nothing
    changed) when no channel of that index counts turns."""
    o_enc = int(s[O_ENC])
    for c in range(int(s[o_enc])):
        o = o_enc + 2 + CHANNEL * c
        if int(s[o + _IDX]) != index or s[o + _TURN] <= 0.0:
            continue
        counts = turns * s[o + _TURN] * (1.0 if s[o + _SCALE] > 0.0 else -1.0)
        s[o + _VALUE] -= counts
        shift = counts * s[o + _SCALE]  # turns x 2 pi, in the channel's own scale
        for block in (O_XM, O_XDIFF, O_XCTL, O_PRED, O_Y, O_YPREV):
            s[int(s[block]) + index] -= shift
        return True
    return False


@njit(cache=True, nogil=True)
def restart(s):
    """The next measurement starts the estimates afresh (after arming)."""
    s[HAVE] = 0.0


@njit(cache=True, nogil=True)
def measurement(s, i):
    """Coordinate ``i`` of the newest measurement folded, and the cycle it was taken in."""
    return s[int(s[O_Y]) + i], int(s[LAST_CYCLE])


@njit(cache=True, nogil=True)
def set_model_free_rates(s, i, rate_i, j, rate_j):
    """The filtered difference's rates of coordinates ``i`` and ``j``, and the controller's
    estimate's (a swing that knew them better: its plan's rates and the deviation's)."""
    n = int(s[N])
    o_xd, o_ctl = int(s[O_XDIFF]), int(s[O_XCTL])
    s[o_xd + n + i], s[o_xd + n + j] = rate_i, rate_j
    s[o_ctl + n + i], s[o_ctl + n + j] = rate_i, rate_j


@njit(cache=True, nogil=True)
def xctl_offset(s):
    """Where ``xctl`` (the state the controller sees) starts in the state buffer."""
    return int(s[O_XCTL])


class CycleEstimator:
    """The loop's estimator buffers (the packed state and the matrices the compiled steps
    take), with views of the blocks by name."""

    def __init__(self, kf: KalmanDesign, n: int, *, diff_alpha: float, rate_hz: float,
                 use_kalman: bool, history: int,
                 encoders: tuple[tuple[int, float, int, int], ...] = ()) -> None:
        """``history``: how many cycles of commanded force are kept (:func:`history_length`);
        ``encoders``: one ``(y index, units per count, offset counts, wire bits[, counts a
        turn])`` per channel (counts a turn: for an angle, 0 or absent for a length);
        y[index] = (unwrapped count - offset) x units."""
        m = kf.Bd.shape[1]
        self.n, self.m = n, m
        self.layout = L = EstimatorLayout(n, m, history, len(encoders))
        self.state = s = np.zeros(L.size)
        s[N], s[M], s[DIFF_ALPHA], s[RATE] = n, m, diff_alpha, rate_hz
        s[USE_KALMAN], s[HIST] = (1.0 if use_kalman else 0.0), history
        s[SCHED_LEN] = s[SCHED_AT] = kf.gain_schedule().shape[0]
        self.mats_layout = ML = MatsLayout.of(kf)
        for slot, name in zip((M_AD, M_BD, M_L, M_TAU, M_PUSH, M_GATE, M_SCHED),
                              ("Ad", "Bd", "L", "tau_eq", "push", "gate", "schedule")):
            s[slot] = ML.offset(name)
        for slot, name in zip((O_XM, O_XDIFF, O_XCTL, O_Y, O_YPREV, O_PRED, O_WORK, O_HIST, O_RESID, O_ENC),
                              ("xm", "xdiff", "xctl", "y", "y_prev", "pred", "work", "hist", "resid", "enc")):
            s[slot] = L.offset(name)
        o_enc = L.offset("enc")
        s[o_enc] = len(encoders)
        for c, (index, scale, offset, bits, *turn) in enumerate(encoders):
            o = o_enc + 2 + CHANNEL * c
            s[o + _IDX], s[o + _SCALE], s[o + _OFFSET] = index, scale, offset
            s[o + _MODULUS] = 1 << bits
            s[o + _TURN] = turn[0] if turn else 0
        self.mats = estimator_mats(kf)
        for name, size in L.blocks:
            setattr(self, name, s[L.offset(name):L.offset(name) + size])
        self.xhat = self.xm  # the filtered estimate at the last measurement (telemetry's name)

    @property
    def have(self) -> bool:
        return self.state[HAVE] != 0.0

    @property
    def pushes(self) -> int:
        """How many innovations beyond the push threshold restarted the gain schedule."""
        return int(self.state[PUSHES])

    @property
    def outliers(self) -> int:
        """How many readings the glitch gate held off (the prediction kept instead)."""
        return int(self.state[GATED])

    @property
    def last_cycle(self) -> int:
        """Host cycle of the newest measurement folded in (meaningless before the first)."""
        return int(self.state[LAST_CYCLE])

    # The loop's cycle calls the compiled functions from its decision; these are the
    # estimator's Python-side calls (the simulator, tests, tools), through the dispatcher.
    def fold_y(self, j: int) -> bool:
        """Fold the measurement already written into ``y``, latched at cycle ``j``."""
        return bool(fold(self.state, self.mats, j))

    def forget_counts(self) -> None:
        """The next SENSOR's counts are a first sample (after a driver's reboot)."""
        forget_counts(self.state)

    def fold_counts(self, first: int, second: int, j: int) -> bool:
        """Fold a SENSOR's raw wire counts latched at cycle ``j`` (in ``encoders`` order)."""
        return bool(measure_counts(self.state, self.mats, first, second, j))

    def predict_to(self, k: int, model_free: bool = False) -> int:
        """Fill ``xctl`` for cycle ``k``; the measurement's age in cycles (-1: none yet)."""
        return int(predict_to(self.state, self.mats, k, model_free))

    def record_force(self, k: int, force: float) -> None:
        record_force(self.state, k, force)

    def restart(self) -> None:
        restart(self.state)
