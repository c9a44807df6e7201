"""The control cycle's decision in one compiled call: SENSOR -> estimate -> law -> checks -> COMMAND.

Why it exists: ``rtctl profile`` measured the loop's SYNC -> COMMAND p99 at 1.2-1.6x
the raw ping-pong of the same pty. What lay between the SENSOR read and the COMMAND
write was four compiled calls (SENSOR frame, estimator, kernel, COMMAND frame) and the
supervisor's checks in Python, ~13 us a cycle measured in place: each compiled call
costs ~2.5-3 us when the cycle's code runs cache-cold, against 0.5 us warm. Here they
are one call.

How: Numba can call a compiled function from another only when it is a global there at
compile time, and it caches a function only beside its own source file. So the body
lives in :mod:`rtctl.runtime.cycle_decision_template`, and :func:`load_decision_module` writes
that file's text once per kernel, with the kernel's ``step`` imported in place of the
placeholder, into the generated-code cache (as the kernels are); Numba then caches it.

What stays in Python (:class:`rtctl.runtime.loop.ControlLoop`): everything that is not on the
SENSOR -> COMMAND path -- the mode changes the operator asks for, the reference's value
(worked out while the SENSOR is on its way), the trip's reason text, the fault's safe
stop, telemetry. The decision only says what happened, in the ``io`` block below.

Two entries, one body:

* ``offer_frame``: the serial link's read, when it is exactly one intact SENSOR frame
  for this node (else DECLINED, with nothing changed, and the link's library path takes
  the bytes); when that decides to SEND, the COMMAND frame is built in the same call;
* ``offer_values``: a SENSOR already decoded (CAN, or the serial library path);
* ``decide_now``: the SENSOR wait is over (or a fresh enough SENSOR was folded in an
  earlier cycle): decide on the estimate carried to this cycle.

A SENSOR older than the loop waits for (``loop.sensor_delay_cycles``) is folded into
the estimate and the wait goes on (FOLDED_ONLY); one not newer than the last folded is
ignored (STALE_ONLY); see :mod:`rtctl.controller.cycle_estimator`.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np
from numba import types

import firmware_protocol as fp
from firmware_protocol import njit_frames, serial_framing
from firmware_protocol.njit_frames import CRC_TABLE, MAX_WIRE_FRAME, command_plan, entry_point, sensor_plan
from plants import codegen

from ..controller.layout import STATUS_OK
from ..controller import cycle_estimator
from .link import OFFER_DECIDED, OFFER_DECLINED, OFFER_TAKEN, SENSOR_FIELDS, SensorValues
from .modes import Mode
from .realtime import monotonic_ns

if TYPE_CHECKING:
    from ..controller.cycle_estimator import CycleEstimator
    from ..controller.kernel import Kernel

# -- the io block: the loop writes the inputs, the decision the outputs ----------------
# inputs, per cycle
MODE, CYCLE, COMMAND_CYCLE, EXPECT_ENABLED, REF, REF_CAUGHT = range(6)
# the SENSOR on offer (written by the loop for offer_values, by the frame entry otherwise)
SENSOR_CYCLE, CART_COUNTS, PEND_COUNTS, DRIVER_TIME, DRIVER_STATE = range(6, 11)
# constants, written once
# IX, ITH: the actuated and the unactuated coordinate (the travel limit's, the window's)
N, IX, ITH, O_X, O_CHI, O_REF, O_TAU, N2 = range(11, 19)
CATCH_ANGLE, CATCH_RATE, CART_LIMIT, ANGLE_WINDOW, DELAY, STATE_FAULT, STATE_ENABLED, MAX_AGE = range(19, 27)
# outputs: the decision
FORCE, KERNEL_STATUS, TRIP, CAUGHT, FRAME_LENGTH, AGE, HAVE = range(27, 34)
# outputs: this cycle's SENSORs (counted since prepare) and the newest one folded
FOLDED, LATE, STALE, LAST_STATE, LAST_CART, LAST_PEND, LAST_TIME = range(34, 41)
IO_SIZE = 41

# What the entries return: DECLINED (frame entry: not a SENSOR of ours), the cycle's
# decision (SEND, NO_SEND, TRIPPED), or a SENSOR taken without deciding yet.
DECLINED, SEND, NO_SEND, TRIPPED, FOLDED_ONLY, STALE_ONLY = range(6)
DECIDED = frozenset((SEND, NO_SEND, TRIPPED))

# Why a check tripped (io[TRIP]); the supervisor words the reason
TRIP_NONE, TRIP_DRIVER_FAULT, TRIP_DRIVER_NOT_ENABLED, TRIP_NON_FINITE, TRIP_CART_LIMIT, TRIP_ANGLE_WINDOW, \
    TRIP_KERNEL_STATUS = range(7)

# Plain ints for the compiled code (Numba freezes module-level ints as constants)
MODE_CATCHING, MODE_RUNNING = int(Mode.CATCHING), int(Mode.RUNNING)
KERNEL_OK = STATUS_OK
WIRE_MASK = (1 << 16) - 1  # the wire's cycle counter is the host's modulo 65536
FIELD_CYCLE, FIELD_CART, FIELD_PEND, FIELD_TIME, FIELD_STATE = (
    SENSOR_FIELDS.index(name) for name in ("cycle", "cart_counts", "pend_counts", "driver_time_us", "state"))

_PREFIX = "rtctl_decision"
_TEMPLATE = Path(__file__).with_name("cycle_decision_template.py")
_PLACEHOLDER = "kernel_step = None  # rtctl: replaced by the kernel's import"
# Numba does not recompile a cached caller when a compiled callee in another file
# changes, so every file whose compiled functions (or constants) the decision uses is
# part of its key.
_SOURCES = (
    _TEMPLATE,
    Path(__file__),
    Path(cycle_estimator.__file__),
    Path(njit_frames.__file__),
    Path(serial_framing.__file__),
)


def decision_source(kernel_module: str) -> str:
    """The generated module's text: the template with ``kernel_module``'s ``step`` imported."""
    text = _TEMPLATE.read_text()
    if text.count(_PLACEHOLDER) != 1:
        raise RuntimeError(f"{_TEMPLATE.name} must hold the line {_PLACEHOLDER!r} exactly once")
    header = f"# Generated by rtctl.runtime.cycle_decision from {_TEMPLATE.name} for {kernel_module}: do not edit.\n"
    return header + text.replace(_PLACEHOLDER, f"from {kernel_module} import step as kernel_step")


def load_decision_module(kernel: "Kernel") -> ModuleType:
    """The compiled decision for ``kernel``: from the generated-code cache, or written there."""
    fingerprint = hashlib.sha256(b"".join(path.read_bytes() for path in _SOURCES)).hexdigest()[:16]
    key = codegen.cache_key("decision", kernel.module.__name__, fingerprint)
    module = codegen.import_cached_module(_PREFIX, key)
    if module is None:
        module = codegen.load_generated_module(_PREFIX, key, decision_source(kernel.module.__name__))
    return module


_F64 = types.Array(types.float64, 1, "C")
_I64 = types.Array(types.int64, 1, "C")
_U8 = types.Array(types.uint8, 1, "C")
_CHUNK = types.Bytes(types.uint8, 1, "C", readonly=True)


class CycleDecision:
    """One loop's decision: its io block, its compiled entries, and the serial link's
    hook (:meth:`handle`, the link's ``SensorHandler``)."""

    def __init__(self, kernel: "Kernel", kernel_buffer: np.ndarray, estimator: "CycleEstimator", *,
                 node_id: int, actuated: int, unactuated: int, delay_cycles: int, max_age_cycles: int,
                 catch_angle: float, catch_rate: float, travel_limit: float, angle_window: float,
                 driver_fault_state: int, driver_enabled_state: int) -> None:
        module = load_decision_module(kernel)
        L = kernel.layout
        self.io = io = np.zeros(IO_SIZE)
        io[N], io[IX], io[ITH], io[N2] = kernel.plant.n, actuated, unactuated, kernel.plant.n2
        io[O_X], io[O_CHI], io[O_REF], io[O_TAU] = L.offset("x"), L.offset("chi"), L.offset("ref"), L.offset("tau")
        io[CATCH_ANGLE], io[CATCH_RATE] = catch_angle, catch_rate
        io[CART_LIMIT], io[ANGLE_WINDOW], io[DELAY], io[MAX_AGE] = travel_limit, angle_window, delay_cycles, max_age_cycles
        io[STATE_FAULT], io[STATE_ENABLED] = driver_fault_state, driver_enabled_state
        self.delay = delay_cycles
        self._kbuf = kernel_buffer
        self._estimator = estimator
        self._est, self._mats = estimator.state, estimator.mats
        self._offer_values = entry_point(module.offer_values, (_F64, _F64, _F64, _F64))
        self._decide_now = entry_point(module.decide_now, (_F64, _F64, _F64, _F64))
        self._sensor_work = sensor_plan(node_id)
        if self._sensor_work is None:  # a DBC edit the compiled frames cannot follow
            raise RuntimeError("rig.dbc's SENSOR has a signal the compiled frame decoder cannot check")
        self._tmp = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        self._command_work = command_plan(node_id)
        self._out = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        self._rehearsal_out = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)  # never the frame the link may write
        self._body = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        self._view = memoryview(self._out)
        self._offer_frame = entry_point(module.offer_frame,
                                        (_CHUNK, _I64, _U8, _I64, _F64, _F64, _F64, _F64, _F64, _U8, _U8))
        self.reply: memoryview | None = None
        self.code = DECLINED
        self.read_ns = 0
        # rehearse(): a whole decision on scratch copies, on a SENSOR frame built for it
        self._rehearsal = tuple(np.zeros_like(a) for a in (self.io, self._est, self._kbuf))
        self._rehearsal_frame = fp.encode_serial(fp.Sensor(
            cycle=0, cart_counts=0, pend_counts=0, driver_time_us=0, state=fp.DriverState(driver_enabled_state),
            command_missed=False, watchdog_armed=True), node_id)
        self._warm_up()

    def _warm_up(self) -> None:
        """Every entry once on scratch copies: loaded from the cache now, not in a cycle."""
        for call in (self._offer_values, self._decide_now):
            call(self.io.copy(), self._est.copy(), self._mats, self._kbuf.copy())
        self._offer_frame(b"", self._sensor_work.copy(), self._tmp, CRC_TABLE, self.io.copy(), self._est.copy(),
                          self._mats, self._kbuf.copy(), self._command_work.copy(), self._out, self._body)

    def rehearse(self) -> None:
        """Run a whole decision (frame decoded, estimate, law in the loop's current mode,
        checks, COMMAND frame) on scratch copies of the live buffers, changing nothing the
        loop sees: called while the loop spins before a deadline, so that the cycle's
        code and data are in the CPU's caches when the SENSOR comes (a cold compiled
        call costs ~2.5-3 us against ~0.5 warm)."""
        io, est, kbuf = self._rehearsal
        np.copyto(io, self.io)
        np.copyto(est, self._est)
        np.copyto(kbuf, self._kbuf)
        # the prepared frame is SENSOR(0): make it exactly as fresh as the loop waits for
        io[COMMAND_CYCLE] = self.delay
        io[FOLDED] = io[LATE] = io[STALE] = 0.0
        est[cycle_estimator.HAVE] = 1.0
        est[cycle_estimator.LAST_CYCLE] = io[CYCLE] - self.delay - 1
        self._offer_frame(self._rehearsal_frame, self._sensor_work, self._tmp, CRC_TABLE, io, est, self._mats,
                          kbuf, self._command_work, self._rehearsal_out, self._body)

    def prepare(self, mode: int, cycle: int, command_cycle: int, expect_enabled: bool, ref: float,
                ref_caught: float) -> None:
        """This cycle's inputs (the loop writes them while the SENSOR is on its way)."""
        io = self.io
        io[MODE] = mode
        io[CYCLE] = cycle
        io[COMMAND_CYCLE] = command_cycle
        io[EXPECT_ENABLED] = 1.0 if expect_enabled else 0.0
        io[REF] = ref
        io[REF_CAUGHT] = ref_caught
        io[FOLDED] = io[LATE] = io[STALE] = 0.0
        io[LAST_STATE] = -1.0
        self.code = DECLINED
        self.reply = None

    def fresh(self) -> bool:
        """A SENSOR as fresh as the loop waits for was folded already (in an earlier cycle)."""
        est = self._est
        return est[cycle_estimator.HAVE] != 0.0 and est[cycle_estimator.LAST_CYCLE] >= self.io[CYCLE] - self.delay

    def handle(self, chunk: bytes) -> int:
        """The serial link's hook: ``chunk`` if it is exactly one SENSOR frame of ours is
        offered; OFFER_DECIDED when that decided the cycle (then ``reply`` is the COMMAND
        frame to write, or None), OFFER_TAKEN when it was folded or ignored (keep
        reading), OFFER_DECLINED (nothing changed) for anything else."""
        self.read_ns = monotonic_ns()  # a SENSOR is in: the loop's SYNC -> SENSOR ends here
        code = self._offer_frame(chunk, self._sensor_work, self._tmp, CRC_TABLE, self.io, self._est, self._mats,
                                 self._kbuf, self._command_work, self._out, self._body)
        if code == DECLINED:
            return OFFER_DECLINED
        if code == FOLDED_ONLY or code == STALE_ONLY:
            return OFFER_TAKEN
        self.code = code
        n = int(self.io[FRAME_LENGTH])
        self.reply = self._view[:n] if code == SEND and n else None
        return OFFER_DECIDED

    def offer_values(self, sensor: SensorValues) -> int:
        """Offer a decoded SENSOR (its ``recv_cycle`` values): a code of DECIDED, or
        FOLDED_ONLY / STALE_ONLY (not decided yet)."""
        io = self.io
        io[SENSOR_CYCLE] = sensor[FIELD_CYCLE]
        io[CART_COUNTS] = sensor[FIELD_CART]
        io[PEND_COUNTS] = sensor[FIELD_PEND]
        io[DRIVER_TIME] = sensor[FIELD_TIME]
        io[DRIVER_STATE] = sensor[FIELD_STATE]
        code = self._offer_values(io, self._est, self._mats, self._kbuf)
        if code in DECIDED:
            self.code = code
        return code

    def decide_now(self) -> int:
        """Decide the cycle on the estimate carried to it (no fresher SENSOR is coming)."""
        self.code = self._decide_now(self.io, self._est, self._mats, self._kbuf)
        return self.code

    @property
    def sent_frame(self) -> bool:
        """The last decision's COMMAND frame went out from the link's read (``handle``)."""
        return self.reply is not None
