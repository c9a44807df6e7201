"""Template of the generated decision module (see :mod:`rtctl.runtime.cycle_decision`).

This file is not imported to be run: ``load_decision_module`` copies its text with the
placeholder block below replaced by an import of one kernel's ``step``
(:func:`rtctl.controller.templates.template_body`). It is a valid
module so that linters and readers see ordinary code. The io block's slots, the
return codes and the trip codes are the constants of :mod:`rtctl.runtime.decision_io`.

Every SENSOR the link reads is offered (``offer``): a stale one (not newer than the
last folded, or older than the force history) is ignored; a newer one is folded into
the estimate; if it is as fresh as the loop waits for (at most ``DELAY`` cycles old)
the cycle is decided at once. At the SENSOR timeout the loop decides on what it has
(``decide_now``): the estimate carried to this cycle.

The order of the checks is the supervisor's: a driver fault or a driver that left
ENABLED first (from the newest SENSOR folded this cycle), then the state (non-finite,
cart limit, pendulum window, kernel status; while swinging the pendulum's rate and
angle bounds instead of the window); the first that trips is the reason, and
the decision still finishes the cycle's estimate and law so telemetry shows what the
law would have done.
"""

import math

import numpy as np
from numba import njit

from firmware_protocol.njit_frames import (command_frame_of, command_payload_of, sensor_from_frame,
                                           sensor_from_payload, sensor_value)
from rtctl.runtime.decision_io import (
    AGE, ANGLE_WINDOW, BACK_ANGLE, DEADLINE, CART_COUNTS, CART_LIMIT, CATCH_ANGLE, CATCH_RATE, CAUGHT, COMMAND_CYCLE, CYCLE,
    DEADBAND, DEADBAND_RAMP, DECLINED, DELAY, DRIVER_STATE, DRIVER_TIME, DROPPED, EXPECT_ENABLED, FIELD_CART,
    FIELD_CYCLE, FIELD_PEND, FIELD_STATE, FIELD_TIME, FOLDED, FOLDED_ONLY, FORCE, FRAME_LENGTH, HANDOVER_ANGLE,
    HANDOVER_BAND, HANDOVER_LEAD, HAVE,
    INPUT_LIMIT, ITH, IX, KERNEL_OK, KERNEL_STATUS, LAST_CART, LAST_PEND, LAST_STATE, LAST_TIME, LATE, MAX_AGE,
    MAY_REPLY, MODE, MODE_CATCHING, MODE_RUNNING, MODE_SWINGING, N, N2, N_SWING_GAINS, N_SWING_PARAMS, NO_SEND, O_CHI,
    O_REF, O_TAU, O_X, PEND_COUNTS, PLAN_ALPHA, PLAN_DEV_THETA, PLAN_DEV_X, PLAN_HANDOVER_ANGLE, PLAN_OFFSET, PLAN_OFFSET_X,
    PLAN_ON, PLAN_RATE_THETA, PLAN_RATE_X, PLAN_ROWS, PLAN_SEEN, PLAN_START, REF, REF_CAUGHT, SEND, SENSOR_CYCLE, STALE, STALE_ONLY, STATE_ENABLED,
    STATE_FAULT, SWING_ANGLE_LIMIT, SWING_FREE0, SWING_GAINS, SWING_LIMIT, SWING_NX, SWING_PARAMS, SWING_RATE,
    SWING_S0, SWING_TAU, SWING_UNIT0, SWING_RATE_LIMIT, SWING_RETRIES, TRIP,
    TRIPPED, TRIP_ANGLE_WINDOW, TRIP_CART_LIMIT, TRIP_DRIVER_FAULT, TRIP_DRIVER_NOT_ENABLED, TRIP_KERNEL_STATUS,
    TRIP_NONE, TRIP_NON_FINITE, TRIP_SWING_ANGLE, TRIP_SWING_RATE, TURNS, WIRE_MASK,
)
from rtctl.controller.cycle_estimator import (RATE, adopt_model_free, measure_counts, measurement, predict_to,
                                              rebase_turns, record_force, set_model_free_rates, xctl_offset)
from rtctl.controller.swingup import handover_ready, model_terms, swing_input

TWO_PI = 2.0 * math.pi

# rtctl: placeholders begin (the generated module imports one kernel's step, the plant's
# right-hand side and the parameter values it runs at here)
kernel_step = None
plant_rhs = None
PLANT_PARAMS = np.zeros(1)
# rtctl: placeholders end


@njit(cache=True, nogil=True, inline="always")
def through_deadband(force, deadband, ramp, limit):
    """The COMMAND that makes a motor with a dead zone of ``deadband`` (it gives
    sign(F) max(|F| - deadband, 0) for a command F) give ``force``: ``force + sign(force)
    deadband``, within the input limit. Near zero the step is a ramp: over ``|force| <
    ramp`` the COMMAND is the force times 1 + deadband / ramp, so the law's force crossing
    zero at rest does not become a +-deadband step each time (which costs force at rest
    where the dead zone was measured too wide), and zero stays zero (no force while not
    balancing, or after a trip)."""
    if deadband <= 0.0:
        return force
    if force > ramp:
        wire = force + deadband
    elif force < -ramp:
        wire = force - deadband
    else:
        wire = force * (1.0 + deadband / ramp)
    return min(max(wire, -limit), limit)


@njit(cache=True, nogil=True, inline="always")
def _plan_row(io, deadline):
    """The plan's row for ``deadline`` (counted as io[DEADLINE]: a deadline the loop skipped
    under load still moves the plan on, as the rig's time does): its first before the
    start, its last (upright at rest) after its end."""
    i = deadline - int(io[PLAN_START])
    last = int(io[PLAN_ROWS]) - 1
    return last if i > last else (0 if i < 0 else i)


@njit(cache=True, nogil=True, inline="always")
def track_deviation(io, plan, est, k, ix, ith, v, w):
    """The measured deviation from the plan and its filtered rates, from the newest
    measurement (once per measurement): the plan's rates are exact, only the slow
    deviation is differenced, over the deadlines between the measurements. The first
    takes the rates the difference filter had."""
    xm, j = measurement(est, ix)
    thm, _ = measurement(est, ith)
    at = j + int(io[DEADLINE]) - k  # the measurement's deadline
    if at == int(io[PLAN_SEEN]):
        return
    r = _plan_row(io, at)
    dx, dth = xm - io[PLAN_OFFSET_X] - plan[r, 0], thm - io[PLAN_OFFSET] - plan[r, 1]
    if io[PLAN_SEEN] < 0.0:
        io[PLAN_RATE_X], io[PLAN_RATE_THETA] = v - plan[r, 2], w - plan[r, 3]
    else:
        per_s = est[RATE] / (at - io[PLAN_SEEN])
        a = io[PLAN_ALPHA]
        io[PLAN_RATE_X] += a * ((dx - io[PLAN_DEV_X]) * per_s - io[PLAN_RATE_X])
        io[PLAN_RATE_THETA] += a * ((dth - io[PLAN_DEV_THETA]) * per_s - io[PLAN_RATE_THETA])
    io[PLAN_DEV_X], io[PLAN_DEV_THETA], io[PLAN_SEEN] = dx, dth, float(at)


@njit(cache=True, nogil=True, inline="always")
def tracking_force(io, plan, x, theta):
    """The tracked plan's force this cycle: ``u_ff(i) - K(i) (state - ref(i))`` with ``i``
    the deadlines since the plan began, the angle offset by the whole turns the pendulum
    hung at, the cart (the arm) by where it began, and the rates' deviation the filtered
    one; clamped."""
    i = _plan_row(io, int(io[DEADLINE]))
    force = plan[i, 4] - (plan[i, 5] * (x - io[PLAN_OFFSET_X] - plan[i, 0])
                          + plan[i, 6] * (theta - io[PLAN_OFFSET] - plan[i, 1])
                          + plan[i, 7] * io[PLAN_RATE_X] + plan[i, 8] * io[PLAN_RATE_THETA])
    limit = io[SWING_LIMIT]
    return min(max(force, -limit), limit)


@njit(cache=True, nogil=True, inline="always")
def energy_swing_force(io, est, o_x, n, ix, ith):
    """The energy law's input at the estimate, through the plant's own model: the input is
    affine in the model, so its right-hand side at no input and at a unit input give the
    acceleration the law asks for (in the io block's scratch: nothing allocated)."""
    s = io[SWING_S0:SWING_S0 + SWING_NX]
    for i in range(2 * n):
        s[i] = est[o_x + i]
    tau = io[SWING_TAU:SWING_TAU + 1]
    free = io[SWING_FREE0:SWING_FREE0 + SWING_NX]
    unit = io[SWING_UNIT0:SWING_UNIT0 + SWING_NX]
    tau[0] = 0.0
    plant_rhs(s, tau, PLANT_PARAMS, free)
    tau[0] = 1.0
    plant_rhs(s, tau, PLANT_PARAMS, unit)
    f, per_input, coupling = model_terms(free, unit, ix, ith, n)
    return swing_input(s[ix], s[n + ix], s[ith], s[n + ith], f, per_input, coupling,
                       io[SWING_GAINS:SWING_GAINS + N_SWING_GAINS], io[SWING_PARAMS:SWING_PARAMS + N_SWING_PARAMS],
                       io[SWING_LIMIT])


@njit(cache=True, nogil=True, inline="always")
def _engage(io, est, mats, kbuf, k):
    """The law takes over (a catch): its integrators from zero, the Kalman filter from the
    model-free estimate (a hand, or the swing, brought the pendulum here)."""
    o_chi = int(io[O_CHI])
    for i in range(int(io[N2])):
        kbuf[o_chi + i] = 0.0
    adopt_model_free(est)
    predict_to(est, mats, k, False)


@njit(cache=True, nogil=True)
def decide(io, est, mats, kbuf, plan):
    """Estimate carried to this cycle; the catch, the swing's handover or a failed catch's
    return to swinging; the law (or the swing-up: the tracked plan while io[PLAN_ON], else
    the energy law); the checks; the force into the estimator's force history and, through
    the motor's dead zone, into io[FORCE] (the COMMAND's). SEND, NO_SEND (no estimate yet)
    or TRIPPED."""
    k = int(io[CYCLE])
    mode = int(io[MODE])
    # until the catch the model-free estimate (a hand may be holding the pendulum; the
    # swing is far from the linear model)
    age = predict_to(est, mats, k, mode != MODE_RUNNING)
    have = 0 <= age <= io[MAX_AGE]
    io[AGE] = age
    io[HAVE] = 1.0 if have else 0.0
    trip = TRIP_NONE
    if io[FOLDED] > 0.0:
        state = int(io[LAST_STATE])
        if state == int(io[STATE_FAULT]):
            trip = TRIP_DRIVER_FAULT
        elif io[EXPECT_ENABLED] != 0.0 and state != int(io[STATE_ENABLED]):
            trip = TRIP_DRIVER_NOT_ENABLED
    n = int(io[N])
    ith = int(io[ITH])
    o_x = xctl_offset(est)
    theta = est[o_x + ith]
    theta_rate = est[o_x + n + ith]
    caught = False
    dropped = False
    turns = 0.0
    swing_rate = theta_rate
    ix = int(io[IX])
    i = 0
    if have and mode == MODE_CATCHING:
        caught = abs(theta) < io[CATCH_ANGLE] and abs(theta_rate) < io[CATCH_RATE]
    elif have and mode == MODE_SWINGING:
        tracking = io[PLAN_ON] != 0.0
        if tracking:  # the rates the plan's plus the deviation's: they judge the handover and the bound
            track_deviation(io, plan, est, k, ix, ith, est[o_x + n + ix], theta_rate)
            i = _plan_row(io, int(io[DEADLINE]))
            theta_rate = plan[i, 3] + io[PLAN_RATE_THETA]
            swing_rate = theta_rate
        # the handover: the angle modulo a turn inside the window, with the energy to reach
        # upright, inside the chain's catch band; the estimate rebased by the whole turns the
        # swing went round, so the law sees the angle from upright
        turns = float(round(theta / TWO_PI))
        window = io[PLAN_HANDOVER_ANGLE] if tracking else io[HANDOVER_ANGLE]
        if handover_ready(theta - turns * TWO_PI, theta_rate, io[SWING_PARAMS:SWING_PARAMS + N_SWING_PARAMS],
                          window, io[HANDOVER_LEAD], io[HANDOVER_BAND]):
            caught = True
            if tracking:  # the Kalman filter starts from these rates, not the counts' differences
                set_model_free_rates(est, ix, plan[i, 2] + io[PLAN_RATE_X], ith, theta_rate)
            if turns != 0.0:
                rebase_turns(est, ith, turns)
        else:
            turns = 0.0
            if tracking and int(io[DEADLINE]) - io[PLAN_START] >= io[PLAN_ROWS]:
                io[PLAN_ON] = 0.0  # the plan ended without a handover: the energy law swings on
    elif have and mode == MODE_RUNNING and io[SWING_RETRIES] > 0.0 and abs(theta) > io[BACK_ANGLE]:
        # a catch from the swing that failed: swing again, on the energy law (the plan starts
        # only from hanging); the retries are bounded, once none is left the angle window
        # trips as in any run
        io[SWING_RETRIES] -= 1.0
        io[PLAN_ON] = 0.0
        mode = MODE_SWINGING
        dropped = True
        predict_to(est, mats, k, True)
    if caught:
        mode = MODE_RUNNING
        _engage(io, est, mats, kbuf, k)
    x = est[o_x + ix]
    v = est[o_x + n + ix]
    theta = est[o_x + ith]
    theta_rate = est[o_x + n + ith]
    status = KERNEL_OK
    force = 0.0
    if mode == MODE_RUNNING and have:
        o_k = int(io[O_X])
        for i in range(2 * n):
            kbuf[o_k + i] = est[o_x + i]
        kbuf[int(io[O_REF])] = io[REF_CAUGHT] if caught else io[REF]
        status = kernel_step(kbuf)
        if status == KERNEL_OK:
            force = kbuf[int(io[O_TAU])]
    elif mode == MODE_SWINGING and have and io[PLAN_ON] != 0.0:
        force = tracking_force(io, plan, x, theta)
    elif mode == MODE_SWINGING and have:
        force = energy_swing_force(io, est, o_x, n, ix, ith)
    if io[PLAN_ON] == 0.0:  # the energy law's swing: the counts' difference
        swing_rate = theta_rate
    io[SWING_RATE] = swing_rate
    if have and trip == TRIP_NONE:
        balancing = mode == MODE_RUNNING
        swinging = mode == MODE_SWINGING
        if not (math.isfinite(x) and math.isfinite(theta)):
            trip = TRIP_NON_FINITE
        elif abs(x) > io[CART_LIMIT]:
            trip = TRIP_CART_LIMIT
        elif balancing and abs(theta) > io[ANGLE_WINDOW]:
            trip = TRIP_ANGLE_WINDOW
        elif balancing and status != KERNEL_OK:
            trip = TRIP_KERNEL_STATUS
        elif swinging and abs(swing_rate) > io[SWING_RATE_LIMIT]:
            trip = TRIP_SWING_RATE
        elif swinging and abs(theta) > io[SWING_ANGLE_LIMIT]:
            trip = TRIP_SWING_ANGLE
    io[MODE] = mode
    io[CAUGHT] = 1.0 if caught else 0.0
    io[DROPPED] = 1.0 if dropped else 0.0
    io[TURNS] = turns
    io[KERNEL_STATUS] = status
    io[TRIP] = trip
    io[FRAME_LENGTH] = 0.0
    if trip != TRIP_NONE:
        force = 0.0
    record_force(est, k, force)  # what the motor gives: the model's input
    io[FORCE] = through_deadband(force, io[DEADBAND], io[DEADBAND_RAMP], io[INPUT_LIMIT])  # what the wire carries
    if trip != TRIP_NONE:
        return TRIPPED
    # A COMMAND goes out whenever there is an estimate to act on (this cycle's SENSOR,
    # or the last one carried to now): the driver takes only the last SYNC's cycle.
    return SEND if have else NO_SEND


@njit(cache=True, nogil=True)
def offer(io, est, mats, kbuf, plan):
    """The SENSOR whose values are in io: STALE_ONLY (ignored), FOLDED_ONLY (folded in,
    older than the loop waits for: keep waiting), or the cycle's decision."""
    age = (int(io[COMMAND_CYCLE]) - int(io[SENSOR_CYCLE])) & WIRE_MASK
    if age > io[MAX_AGE]:
        io[STALE] += 1.0
        return STALE_ONLY
    if not measure_counts(est, mats, int(io[CART_COUNTS]), int(io[PEND_COUNTS]), int(io[CYCLE]) - age):
        io[STALE] += 1.0
        return STALE_ONLY
    io[FOLDED] += 1.0
    io[LAST_STATE] = io[DRIVER_STATE]
    io[LAST_CART] = io[CART_COUNTS]
    io[LAST_PEND] = io[PEND_COUNTS]
    io[LAST_TIME] = io[DRIVER_TIME]
    if age > io[DELAY]:
        io[LATE] += 1.0
        return FOLDED_ONLY
    return decide(io, est, mats, kbuf, plan)


@njit(cache=True, nogil=True)
def decide_now(io, est, mats, kbuf, plan):
    """The cycle's decision on what the estimator has (the SENSOR wait is over)."""
    return decide(io, est, mats, kbuf, plan)


@njit(cache=True, nogil=True, inline="always")  # in each entry: no call between them
def _offer_decoded(swork, io, est, mats, kbuf, plan):
    """``offer`` on the SENSOR the frame decoder left in ``swork``."""
    io[SENSOR_CYCLE] = sensor_value(swork, FIELD_CYCLE)
    io[CART_COUNTS] = sensor_value(swork, FIELD_CART)
    io[PEND_COUNTS] = sensor_value(swork, FIELD_PEND)
    io[DRIVER_TIME] = sensor_value(swork, FIELD_TIME)
    io[DRIVER_STATE] = sensor_value(swork, FIELD_STATE)
    return offer(io, est, mats, kbuf, plan)


@njit(cache=True, nogil=True)
def offer_frame(chunk, swork, tmp, table, io, est, mats, kbuf, plan, cwork, out, body):
    """Serial: ``chunk`` if it is exactly one intact SENSOR frame for this node: offered,
    and when that decides to SEND, the COMMAND frame built into ``out`` (its length in
    io[FRAME_LENGTH]; 0 when the force cannot be framed, or the loop holds the COMMAND back:
    io[MAY_REPLY] = 0). Else DECLINED, nothing changed."""
    if sensor_from_frame(chunk, swork, tmp, table) == 0:
        return DECLINED
    code = _offer_decoded(swork, io, est, mats, kbuf, plan)
    if code == SEND and io[MAY_REPLY] != 0.0:
        io[FRAME_LENGTH] = command_frame_of(cwork, int(io[COMMAND_CYCLE]), io[FORCE], out, table, body)
    return code


@njit(cache=True, nogil=True)
def offer_payload(data, swork, io, est, mats, kbuf, plan, cwork, out):
    """CAN: the data bytes of a frame with this node's SENSOR id, if they are a valid
    SENSOR: offered, and when that decides to SEND, the COMMAND's data bytes built into
    ``out`` (their count in io[FRAME_LENGTH]). Else DECLINED, nothing changed."""
    if sensor_from_payload(data, swork) == 0:
        return DECLINED
    code = _offer_decoded(swork, io, est, mats, kbuf, plan)
    if code == SEND and io[MAY_REPLY] != 0.0:
        io[FRAME_LENGTH] = command_payload_of(cwork, int(io[COMMAND_CYCLE]), io[FORCE], out)
    return code
