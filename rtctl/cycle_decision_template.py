"""Template of the generated decision module (see :mod:`rtctl.cycle_decision`).

This file is not imported to be run: ``load_decision_module`` copies its text with the
placeholder line below replaced by an import of one kernel's ``step``. It is a valid
module so that linters and readers see ordinary code. The io block's slots, the
return codes and the trip codes are the constants of :mod:`rtctl.cycle_decision`.

The order of the checks is the supervisor's: a driver fault or a driver that left
ENABLED first, then the state (non-finite, cart limit, pendulum window, kernel
status); the first that trips is the reason, and the decision still finishes the
cycle's estimate and law so telemetry shows what the law would have done.
"""

import math

from numba import njit

from firmware_protocol.njit_frames import command_frame_of, sensor_from_frame, sensor_value
from rtctl.cycle_decision import (
    ANGLE_WINDOW, CART_COUNTS, CART_LIMIT, CATCH_ANGLE, CATCH_RATE, CAUGHT, COMMAND_CYCLE, DECLINED, DELAY,
    DRIVER_STATE, DRIVER_TIME, EXPECT_CYCLE, EXPECT_ENABLED, FIELD_CART, FIELD_CYCLE, FIELD_PEND, FIELD_STATE,
    FIELD_TIME, FORCE, FRAME_LENGTH, HAVE_ESTIMATE, ITH, IX, KERNEL_OK, KERNEL_STATUS, MEASURED, MODE,
    MODE_CATCHING, MODE_RUNNING, N, N2, NO_SEND, O_CHI, O_REF, O_TAU, O_X, PEND_COUNTS, REF, REF_CAUGHT, SEND,
    SENSOR_CYCLE, STATE_ENABLED, STATE_FAULT, TRIP, TRIP_ANGLE_WINDOW, TRIP_CART_LIMIT, TRIP_DRIVER_FAULT,
    TRIP_DRIVER_NOT_ENABLED, TRIP_KERNEL_STATUS, TRIP_NON_FINITE, TRIP_NONE, TRIPPED,
)
from rtctl.cycle_estimator import measure_counts, predict_only, xctl_offset

kernel_step = None  # rtctl: replaced by the kernel's import


@njit(cache=True, nogil=True)
def decide(io, est, mats, kbuf):
    """Estimate, catch, law, checks; the force into io[FORCE]; SEND, NO_SEND or TRIPPED."""
    measured = io[MEASURED] != 0.0
    have = io[HAVE_ESTIMATE] != 0.0
    if measured:
        # unwrapped, scaled, (re)started after arming and estimated, in the estimator's code
        measure_counts(est, mats, int(io[CART_COUNTS]), int(io[PEND_COUNTS]), not have)
        have = True
    elif have:
        predict_only(est, mats)  # no measurement this cycle
    io[HAVE_ESTIMATE] = 1.0 if have else 0.0
    trip = TRIP_NONE
    if measured:
        state = int(io[DRIVER_STATE])
        if state == int(io[STATE_FAULT]):
            trip = TRIP_DRIVER_FAULT
        elif io[EXPECT_ENABLED] != 0.0 and state != int(io[STATE_ENABLED]):
            trip = TRIP_DRIVER_NOT_ENABLED
    n = int(io[N])
    o_x = xctl_offset(est)
    x = est[o_x + int(io[IX])]
    theta = est[o_x + int(io[ITH])]
    theta_rate = est[o_x + n + int(io[ITH])]
    mode = int(io[MODE])
    caught = False
    if mode == MODE_CATCHING and have and abs(theta) < io[CATCH_ANGLE] and abs(theta_rate) < io[CATCH_RATE]:
        mode = MODE_RUNNING
        caught = True
        o_chi = int(io[O_CHI])
        for i in range(int(io[N2])):
            kbuf[o_chi + i] = 0.0  # the integrators start from zero at the catch
    status = KERNEL_OK
    force = 0.0
    if mode == MODE_RUNNING:
        o_k = int(io[O_X])
        for i in range(2 * n):
            kbuf[o_k + i] = est[o_x + i]
        kbuf[int(io[O_REF])] = io[REF_CAUGHT] if caught else io[REF]
        status = kernel_step(kbuf)
        if status == KERNEL_OK:
            force = kbuf[int(io[O_TAU])]
    if have and trip == TRIP_NONE:
        balancing = mode == MODE_RUNNING
        if not (math.isfinite(x) and math.isfinite(theta)):
            trip = TRIP_NON_FINITE
        elif abs(x) > io[CART_LIMIT]:
            trip = TRIP_CART_LIMIT
        elif balancing and abs(theta) > io[ANGLE_WINDOW]:
            trip = TRIP_ANGLE_WINDOW
        elif balancing and status != KERNEL_OK:
            trip = TRIP_KERNEL_STATUS
    io[MODE] = mode
    io[CAUGHT] = 1.0 if caught else 0.0
    io[KERNEL_STATUS] = status
    io[TRIP] = trip
    io[FRAME_LENGTH] = 0.0
    if trip != TRIP_NONE:
        io[FORCE] = 0.0
        return TRIPPED
    io[FORCE] = force
    # The driver ignores a COMMAND for any cycle but the last SYNC's: one goes out only
    # when there is something fresh to act on (this SENSOR, or in delay mode the
    # estimate predicted to this cycle).
    if measured or (io[DELAY] != 0.0 and have):
        return SEND
    return NO_SEND


@njit(cache=True, nogil=True)
def decide_from_values(io, est, mats, kbuf):
    """``decide`` on the SENSOR values the loop wrote into io (or on none: io[MEASURED] = 0)."""
    return decide(io, est, mats, kbuf)


@njit(cache=True, nogil=True)
def decide_from_frame(chunk, swork, tmp, table, io, est, mats, kbuf, cwork, out, body):
    """``chunk`` if it is exactly one intact SENSOR frame for io[EXPECT_CYCLE]: decoded,
    decided and, to SEND, the COMMAND frame built into ``out`` (its length in
    io[FRAME_LENGTH]; 0 when the force cannot be framed). Else DECLINED, nothing changed."""
    if sensor_from_frame(chunk, swork, tmp, table) == 0:
        return DECLINED
    if sensor_value(swork, FIELD_CYCLE) != int(io[EXPECT_CYCLE]):
        return DECLINED  # stale, or the next cycle's: the loop sorts those out
    io[SENSOR_CYCLE] = sensor_value(swork, FIELD_CYCLE)
    io[CART_COUNTS] = sensor_value(swork, FIELD_CART)
    io[PEND_COUNTS] = sensor_value(swork, FIELD_PEND)
    io[DRIVER_TIME] = sensor_value(swork, FIELD_TIME)
    io[DRIVER_STATE] = sensor_value(swork, FIELD_STATE)
    io[MEASURED] = 1.0
    code = decide(io, est, mats, kbuf)
    if code == SEND:
        io[FRAME_LENGTH] = command_frame_of(cwork, int(io[COMMAND_CYCLE]), io[FORCE], out, table, body)
    return code
