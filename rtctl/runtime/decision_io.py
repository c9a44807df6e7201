"""The cycle decision's io block and its codes: the one table both sides read.

The loop (:class:`rtctl.runtime.cycle_decision.CycleDecision`, in Python) writes the
inputs and reads the outputs; the generated decision
(:mod:`rtctl.runtime.cycle_decision_template`, compiled) reads the inputs and writes
the outputs. Each slot is declared once, in :data:`IO_BLOCKS`; the upper-case
constants are its offsets (Numba freezes a module-level int as a constant, so the
compiled code reads a slot as cheaply as a literal index), and a test checks that
every slot has its constant and every constant its slot.

This module sits below both sides, so neither imports the other for a name.
"""

from __future__ import annotations

import firmware_protocol as fp
from firmware_protocol.messages import field_names

from ..controller.layout import STATUS_OK
from .modes import Mode

IO_BLOCKS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("inputs, per cycle (may_reply: the entry builds the COMMAND for the link to write at once; "
     "deadline: the cycle's deadline counted from the clock's start, skipped ones included)",
     ("mode", "cycle", "command_cycle", "expect_enabled", "ref", "ref_caught", "may_reply", "deadline")),
    ("the SENSOR on offer (written by the frame or payload entry from the bytes it decoded)",
     ("sensor_cycle", "cart_counts", "pend_counts", "driver_time", "driver_state")),
    ("constants, written once: sizes, the actuated (ix) and unactuated (ith) coordinate, kernel offsets",
     ("n", "ix", "ith", "o_x", "o_chi", "o_ref", "o_tau", "n2")),
    ("constants, written once: the catch window, the limits, the wait, the motor's dead zone",
     ("catch_angle", "catch_rate", "cart_limit", "angle_window", "delay", "state_fault", "state_enabled",
      "max_age", "input_limit", "deadband", "deadband_ramp")),
    ("constants, written at a swing-up: the energy law's gains (rtctl.controller.swingup's order), the "
     "pendulum's inertia about its pivot and gravity moment, the input clamp, the handover window and "
     "where a catch has failed, the pendulum's rate and angle bounds while swinging",
     ("swing_k_energy", "swing_accel_max", "swing_k_x", "swing_k_v", "swing_energy_target",
      "pend_inertia", "pend_moment",
      "swing_limit", "handover_angle", "back_angle", "swing_rate_limit", "swing_angle_limit")),
    ("scratch of the energy law's model: the state (model order), the input, the right-hand side at "
     "no input and at a unit input",
     ("swing_s0", "swing_s1", "swing_s2", "swing_s3", "swing_tau", "swing_free0", "swing_free1",
      "swing_free2", "swing_free3", "swing_unit0", "swing_unit1", "swing_unit2", "swing_unit3")),
    ("constants, written at a swing-up: the tracked plan's rows (0: none, the energy law swings) and "
     "its handover window; the chain's catch band (the angle predicted handover_lead s ahead within "
     "handover_band of upright)",
     ("plan_rows", "plan_handover_angle", "plan_alpha", "handover_lead", "handover_band")),
    ("state, set at a command and changed by the decision: failed catches that may swing again; the "
     "plan's first deadline, the whole turns its angle is offset by, the actuated coordinate's offset "
     "(where the swing began), whether it is still tracked; the measured deviation from the plan (cart, "
     "pendulum), its filtered rates and the measurement's deadline",
     ("swing_retries", "plan_start", "plan_offset", "plan_offset_x", "plan_on", "plan_dev_x", "plan_dev_theta", "plan_rate_x",
      "plan_rate_theta", "plan_seen")),
    ("outputs: the decision (dropped: a catch from the swing failed, swinging again; turns: the "
     "whole turns the angle was rebased by at a catch from the swing; swing_rate: the pendulum's rate "
     "the swing's bound judged)",
     ("force", "kernel_status", "trip", "caught", "dropped", "turns", "frame_length", "age", "have",
      "swing_rate")),
    ("outputs: this cycle's SENSORs (counted since prepare) and the newest one folded",
     ("folded", "late", "stale", "last_state", "last_cart", "last_pend", "last_time")),
)
IO_NAMES: tuple[str, ...] = tuple(name for _, names in IO_BLOCKS for name in names)
IO_SIZE = len(IO_NAMES)


def io_slot(name: str) -> int:
    """The offset of slot ``name`` in the io block (KeyError naming it if there is none)."""
    try:
        return IO_NAMES.index(name)
    except ValueError:
        raise KeyError(f"the decision's io block has no slot {name!r}") from None


MODE, CYCLE, COMMAND_CYCLE = io_slot("mode"), io_slot("cycle"), io_slot("command_cycle")
EXPECT_ENABLED, REF, REF_CAUGHT = io_slot("expect_enabled"), io_slot("ref"), io_slot("ref_caught")
MAY_REPLY, DEADLINE = io_slot("may_reply"), io_slot("deadline")
SENSOR_CYCLE, CART_COUNTS, PEND_COUNTS = io_slot("sensor_cycle"), io_slot("cart_counts"), io_slot("pend_counts")
DRIVER_TIME, DRIVER_STATE = io_slot("driver_time"), io_slot("driver_state")
N, IX, ITH, N2 = io_slot("n"), io_slot("ix"), io_slot("ith"), io_slot("n2")
O_X, O_CHI, O_REF, O_TAU = io_slot("o_x"), io_slot("o_chi"), io_slot("o_ref"), io_slot("o_tau")
CATCH_ANGLE, CATCH_RATE = io_slot("catch_angle"), io_slot("catch_rate")
CART_LIMIT, ANGLE_WINDOW, DELAY, MAX_AGE = io_slot("cart_limit"), io_slot("angle_window"), io_slot("delay"), \
    io_slot("max_age")
STATE_FAULT, STATE_ENABLED = io_slot("state_fault"), io_slot("state_enabled")
INPUT_LIMIT, DEADBAND, DEADBAND_RAMP = io_slot("input_limit"), io_slot("deadband"), io_slot("deadband_ramp")
SWING_K_ENERGY, SWING_ACCEL_MAX, SWING_K_X, SWING_K_V = (io_slot("swing_k_energy"), io_slot("swing_accel_max"),
                                                         io_slot("swing_k_x"), io_slot("swing_k_v"))
SWING_ENERGY_TARGET = io_slot("swing_energy_target")
PEND_INERTIA, PEND_MOMENT = io_slot("pend_inertia"), io_slot("pend_moment")
SWING_GAINS, SWING_PARAMS = SWING_K_ENERGY, PEND_INERTIA  # where the law's two arrays start
# the energy law's model scratch: the state, the input, the right-hand side at no and at a unit input
SWING_S0, SWING_S1, SWING_S2, SWING_S3 = (io_slot("swing_s0"), io_slot("swing_s1"), io_slot("swing_s2"),
                                          io_slot("swing_s3"))
SWING_TAU = io_slot("swing_tau")
SWING_FREE0, SWING_FREE1, SWING_FREE2, SWING_FREE3 = (io_slot("swing_free0"), io_slot("swing_free1"),
                                                      io_slot("swing_free2"), io_slot("swing_free3"))
SWING_UNIT0, SWING_UNIT1, SWING_UNIT2, SWING_UNIT3 = (io_slot("swing_unit0"), io_slot("swing_unit1"),
                                                      io_slot("swing_unit2"), io_slot("swing_unit3"))
SWING_NX = SWING_TAU - SWING_S0  # the state the scratch holds: the rig's two coordinates and their rates
SWING_LIMIT, HANDOVER_ANGLE, BACK_ANGLE = io_slot("swing_limit"), io_slot("handover_angle"), io_slot("back_angle")
SWING_RATE_LIMIT, SWING_ANGLE_LIMIT = io_slot("swing_rate_limit"), io_slot("swing_angle_limit")
SWING_RETRIES = io_slot("swing_retries")
PLAN_ROWS, PLAN_HANDOVER_ANGLE = io_slot("plan_rows"), io_slot("plan_handover_angle")
PLAN_START, PLAN_OFFSET, PLAN_ON = io_slot("plan_start"), io_slot("plan_offset"), io_slot("plan_on")
PLAN_OFFSET_X = io_slot("plan_offset_x")
PLAN_ALPHA, PLAN_SEEN = io_slot("plan_alpha"), io_slot("plan_seen")
HANDOVER_LEAD, HANDOVER_BAND = io_slot("handover_lead"), io_slot("handover_band")
PLAN_DEV_X, PLAN_DEV_THETA = io_slot("plan_dev_x"), io_slot("plan_dev_theta")
PLAN_RATE_X, PLAN_RATE_THETA = io_slot("plan_rate_x"), io_slot("plan_rate_theta")
# a row of the tracked plan: the reference state (x, theta from the plan's hanging start at
# pi, x_dot, theta_dot), the feed-forward force, the tracking gain (4)
PLAN_WIDTH = 9
N_SWING_GAINS, N_SWING_PARAMS = SWING_PARAMS - SWING_GAINS, SWING_LIMIT - SWING_PARAMS
FORCE, KERNEL_STATUS, TRIP, CAUGHT = io_slot("force"), io_slot("kernel_status"), io_slot("trip"), io_slot("caught")
DROPPED, TURNS, SWING_RATE = io_slot("dropped"), io_slot("turns"), io_slot("swing_rate")
FRAME_LENGTH, AGE, HAVE = io_slot("frame_length"), io_slot("age"), io_slot("have")
FOLDED, LATE, STALE = io_slot("folded"), io_slot("late"), io_slot("stale")
LAST_STATE, LAST_CART, LAST_PEND, LAST_TIME = io_slot("last_state"), io_slot("last_cart"), io_slot("last_pend"), \
    io_slot("last_time")

# What the entries return: DECLINED (frame entry: not a SENSOR of ours), the cycle's
# decision (SEND, NO_SEND, TRIPPED), or a SENSOR taken without deciding yet.
DECLINED, SEND, NO_SEND, TRIPPED, FOLDED_ONLY, STALE_ONLY = range(6)
DECIDED = frozenset((SEND, NO_SEND, TRIPPED))

# Why a check tripped (io[TRIP]); the supervisor words the reason
TRIP_NONE, TRIP_DRIVER_FAULT, TRIP_DRIVER_NOT_ENABLED, TRIP_NON_FINITE, TRIP_CART_LIMIT, TRIP_ANGLE_WINDOW, \
    TRIP_KERNEL_STATUS, TRIP_SWING_RATE, TRIP_SWING_ANGLE = range(9)

# Plain ints for the compiled code (Numba freezes module-level ints as constants)
MODE_CATCHING, MODE_RUNNING, MODE_SWINGING = int(Mode.CATCHING), int(Mode.RUNNING), int(Mode.SWINGING)
KERNEL_OK = STATUS_OK
WIRE_MASK = (1 << 16) - 1  # the wire's cycle counter is the host's modulo 65536
# where each SENSOR signal the decision reads sits among the decoded signals (field order)
SENSOR_FIELDS: tuple[str, ...] = field_names(fp.Sensor)
FIELD_CYCLE, FIELD_CART, FIELD_PEND, FIELD_TIME, FIELD_STATE = (
    SENSOR_FIELDS.index(name) for name in ("cycle", "cart_counts", "pend_counts", "driver_time_us", "state"))
