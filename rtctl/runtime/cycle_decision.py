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

One compiled route per transport, one body behind them:

* ``offer_frame`` (serial): a wire frame the link read, when it is exactly one intact
  SENSOR frame for this node (else DECLINED, with nothing changed); when that decides
  to SEND, the COMMAND frame is built in the same call. The loop offers every SENSOR
  frame the link hands it this way: the usual read that is exactly one frame, and each
  SENSOR frame the link's stream decoder cut out of any other read;
* ``offer_payload`` (CAN): the data bytes of a frame with this node's SENSOR id; when
  that decides to SEND, the COMMAND's data bytes are built in the same call;
* ``decide_now``: the SENSOR wait is over (or a fresh enough SENSOR was folded in an
  earlier cycle): decide on the estimate carried to this cycle.

Whether the COMMAND is built on the read, for the loop to write at once, is the loop's
to say (``prepare(..., may_reply)``): not when a Python-side check (a latched fault, a
full telemetry ring) could stop the cycle first; then the loop writes it after those checks.

A SENSOR older than the loop waits for (``loop.sensor_delay_cycles``) is folded into
the estimate and the wait goes on (FOLDED_ONLY); one not newer than the last folded is
ignored (STALE_ONLY); see :mod:`rtctl.controller.cycle_estimator`.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Sequence

import numpy as np
from numba import types

import firmware_protocol as fp
from firmware_protocol import njit_frames, serial_framing
from firmware_protocol.njit_frames import CRC_TABLE, MAX_WIRE_FRAME, command_plan, entry_point, sensor_plan
from plants import codegen
from plants.numeric import plant_module_name

from ..controller import cycle_estimator
from ..controller import swingup as swingup_law
from ..controller.templates import template_body
from .decision_io import (ANGLE_WINDOW, BACK_ANGLE, CART_LIMIT, DEADLINE, CATCH_ANGLE, CATCH_RATE, COMMAND_CYCLE, CYCLE,
                          DEADBAND, DEADBAND_RAMP, DECLINED, DELAY, EXPECT_ENABLED, FOLDED, FOLDED_ONLY, FRAME_LENGTH,
                          HANDOVER_ANGLE, HANDOVER_BAND, HANDOVER_LEAD, INPUT_LIMIT, IO_SIZE, ITH, IX, LAST_STATE,
                          LATE, MAX_AGE, MAY_REPLY, MODE,
                          N, N2, N_SWING_GAINS, N_SWING_PARAMS, O_CHI, O_REF, O_TAU, O_X, PLAN_HANDOVER_ANGLE,
                          PLAN_ALPHA, PLAN_ON, PLAN_OFFSET, PLAN_OFFSET_X, PLAN_ROWS, PLAN_SEEN, PLAN_START, PLAN_WIDTH, REF,
                          REF_CAUGHT, SEND,
                          STALE, STALE_ONLY, STATE_ENABLED, STATE_FAULT, SWING_ANGLE_LIMIT, SWING_GAINS, SWING_LIMIT,
                          SWING_PARAMS, SWING_RATE_LIMIT, SWING_RETRIES)
from .realtime import monotonic_ns

if TYPE_CHECKING:
    from ..controller.cycle_estimator import CycleEstimator
    from ..controller.kernel import Kernel
    from .rig_model import RigModel

# What an offer of SENSOR bytes came to (``CycleDecision.offer``)
OFFER_DECLINED, OFFER_TAKEN, OFFER_DECIDED = 0, 1, 2

_PREFIX = "rtctl_decision"
_TEMPLATE = Path(__file__).with_name("cycle_decision_template.py")
# Numba does not recompile a cached caller when a compiled callee in another file
# changes, so every file whose compiled functions (or constants) the decision uses is
# part of its key.
_SOURCES = (
    _TEMPLATE,
    Path(__file__),
    Path(__file__).with_name("decision_io.py"),
    Path(cycle_estimator.__file__),
    Path(njit_frames.__file__),
    Path(serial_framing.__file__),
    Path(swingup_law.__file__),
)


def decision_source(kernel_module: str, plant_module: str = "", params: Sequence[float] = ()) -> str:
    """The generated module's text: the template with ``kernel_module``'s ``step`` imported,
    and the plant's compiled right-hand side (``plant_module``'s ``rhs``) with the parameter
    values it is evaluated at (the energy swing-up's model)."""
    header = f"# Generated by rtctl.runtime.cycle_decision from {_TEMPLATE.name} for {kernel_module}: do not edit.\n"
    values = ", ".join(repr(float(v)) for v in params) or "0.0"
    lines = f"from {kernel_module} import step as kernel_step\n"
    lines += f"from {plant_module} import rhs as plant_rhs\n" if plant_module else "plant_rhs = None\n"
    lines += f"PLANT_PARAMS = np.array([{values}])\n"
    return header + template_body(_TEMPLATE, lines)


def load_decision_module(kernel: "Kernel") -> ModuleType:
    """The compiled decision for ``kernel``: from the generated-code cache, or written there."""
    fingerprint = hashlib.sha256(b"".join(path.read_bytes() for path in _SOURCES)).hexdigest()[:16]
    plant_module = plant_module_name(kernel.plant)
    params = tuple(float(v) for v in kernel.params)
    key = codegen.cache_key("decision", kernel.module.__name__, plant_module, params, fingerprint)
    module = codegen.import_cached_module(_PREFIX, key)
    if module is None:
        module = codegen.load_generated_module(_PREFIX, key,
                                               decision_source(kernel.module.__name__, plant_module, params))
    return module


_F64 = types.Array(types.float64, 1, "C")
_F64_2D = types.Array(types.float64, 2, "C")
_I64 = types.Array(types.int64, 1, "C")
_U8 = types.Array(types.uint8, 1, "C")
_CHUNK = types.Bytes(types.uint8, 1, "C", readonly=True)
_PAYLOAD = types.ByteArray(types.uint8, 1, "C")


class CycleDecision:
    """One loop's decision: its io block, its compiled entries, and :meth:`offer`, which
    the loop calls with the SENSOR bytes the link read."""

    def __init__(self, kernel: "Kernel", kernel_buffer: np.ndarray, estimator: "CycleEstimator", rig: "RigModel",
                 *, node_id: int, delay_cycles: int, max_age_cycles: int, catch_angle: float, catch_rate: float,
                 wire: str = "serial") -> None:
        """``rig``: which coordinates the encoders read, the travel limit and angle window,
        the input clamp and the motor's dead zone the COMMAND steps over. ``wire``: the
        transport's kind ("serial" or "can"): which entry :meth:`offer` and the rehearsal run."""
        if rig.deadband > 0.0 and not 0.0 < rig.deadband_ramp:
            raise ValueError(f"a dead zone of {rig.deadband:g} needs a ramp width > 0, not {rig.deadband_ramp:g}")
        module = load_decision_module(kernel)
        L = kernel.layout
        self.io = io = np.zeros(IO_SIZE)
        io[N], io[N2] = kernel.plant.n, kernel.plant.n2
        io[IX], io[ITH] = rig.actuated.coordinate, rig.unactuated.coordinate
        io[O_X], io[O_CHI], io[O_REF], io[O_TAU] = L.offset("x"), L.offset("chi"), L.offset("ref"), L.offset("tau")
        io[CATCH_ANGLE], io[CATCH_RATE] = catch_angle, catch_rate
        io[CART_LIMIT], io[ANGLE_WINDOW] = rig.travel_limit, rig.angle_window
        io[DELAY], io[MAX_AGE] = delay_cycles, max_age_cycles
        io[STATE_FAULT], io[STATE_ENABLED] = int(fp.DriverState.FAULT), int(fp.DriverState.ENABLED)
        io[INPUT_LIMIT], io[DEADBAND], io[DEADBAND_RAMP] = rig.input_limit, rig.deadband, rig.deadband_ramp
        self.delay = delay_cycles
        self._kbuf = kernel_buffer
        self._estimator = estimator
        self._est, self._mats = estimator.state, estimator.mats
        self._swing_plan = np.zeros((1, PLAN_WIDTH))  # no tracked plan until configure_swingup gives one
        self._decide_entry = entry_point(module.decide_now, (_F64, _F64, _F64, _F64, _F64_2D))
        self._sensor_work = sensor_plan(node_id)
        if self._sensor_work is None:  # a DBC edit the compiled frames cannot follow
            raise RuntimeError("rig.dbc's SENSOR has a signal the compiled frame decoder cannot check")
        self._tmp = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        self._command_work = command_plan(node_id)
        self._out = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        self._rehearsal_out = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)  # never the frame the loop may write
        self._body = np.zeros(MAX_WIRE_FRAME, dtype=np.uint8)
        self._view = memoryview(self._out)
        self._frame_entry = entry_point(module.offer_frame,
                                        (_CHUNK, _I64, _U8, _I64, _F64, _F64, _F64, _F64, _F64_2D, _F64, _U8,
                                         _U8))
        # python-can hands over a frame's data as a bytearray; tools and tests may pass bytes
        self._payload_entry = {kind: entry_point(module.offer_payload,
                                                 (kind, _I64, _F64, _F64, _F64, _F64, _F64_2D, _F64, _U8))
                               for kind in (_PAYLOAD, _CHUNK)}
        self.wire = wire
        self.offer = self.offer_frame if wire == "serial" else self.offer_payload
        self.reply: memoryview | None = None
        self.code = DECLINED
        self.read_ns = 0
        # rehearse(): a whole decision on scratch copies, on a SENSOR frame built for it
        self._rehearsal = tuple(np.zeros_like(a) for a in (self.io, self._est, self._kbuf))
        rehearsal_sensor = fp.Sensor(cycle=0, cart_counts=0, pend_counts=0, driver_time_us=0,
                                     state=fp.DriverState.ENABLED, command_missed=False,
                                     watchdog_armed=True)
        self._rehearsal_frame = fp.encode_serial(rehearsal_sensor, node_id)
        self._rehearsal_payload = bytearray(fp.encode_can(rehearsal_sensor, node_id).data)
        self._warm_up()

    def configure_swingup(self, gains: np.ndarray, params: np.ndarray, *, force_limit: float, handover_rad: float,
                          rate_limit: float, angle_limit: float, plan: np.ndarray | None = None,
                          plan_handover_rad: float = 0.0, plan_alpha: float = 1.0, lead_s: float = 0.0,
                          band_rad: float = math.inf) -> None:
        """The swing-up's constants: the energy law's gains and the pendulum's (I, G)
        (:func:`rtctl.controller.swingup.swing_input`'s arrays), its clamp, the handover
        window (a catch that leaves twice it swings again), the bounds while swinging; the
        tracked plan (rows of ``PLAN_WIDTH``, one a cycle) with its handover window and the
        weight of each new difference in its deviation's rates (``plan_alpha``), if any; the
        chain's catch band (``lead_s``, ``band_rad``; the default: none)."""
        io = self.io
        if len(gains) != N_SWING_GAINS or len(params) != N_SWING_PARAMS:
            raise ValueError(f"the swing-up takes {N_SWING_GAINS} gains and {N_SWING_PARAMS} pendulum constants, "
                             f"not {len(gains)} and {len(params)}")
        if plan is not None:
            if plan.ndim != 2 or plan.shape[1] != PLAN_WIDTH or len(plan) < 2 or not np.all(np.isfinite(plan)):
                raise ValueError(f"a tracked plan is finite rows of {PLAN_WIDTH} values, not {plan.shape}")
            if not 0.0 < plan_handover_rad < math.pi / 2:
                raise ValueError(f"the plan's handover window must be in (0, pi/2), not {plan_handover_rad!r}")
            self._swing_plan = np.ascontiguousarray(plan, dtype=np.float64)
        io[PLAN_ROWS] = 0.0 if plan is None else len(plan)
        io[PLAN_HANDOVER_ANGLE] = plan_handover_rad if plan is not None else 0.0
        if not 0.0 < plan_alpha <= 1.0:
            raise ValueError(f"the plan's rate filter weight must be in (0, 1], not {plan_alpha!r}")
        io[PLAN_ALPHA] = plan_alpha
        if not (0.0 <= lead_s < 2.0 and band_rad > 0.0):
            raise ValueError(f"the catch band needs a lead in [0, 2) s and a band > 0, not {lead_s!r}, {band_rad!r}")
        io[HANDOVER_LEAD], io[HANDOVER_BAND] = lead_s, band_rad
        io[SWING_GAINS:SWING_GAINS + N_SWING_GAINS] = gains
        io[SWING_PARAMS:SWING_PARAMS + N_SWING_PARAMS] = params
        io[SWING_LIMIT], io[HANDOVER_ANGLE], io[BACK_ANGLE] = force_limit, handover_rad, 2.0 * handover_rad
        io[SWING_RATE_LIMIT], io[SWING_ANGLE_LIMIT] = rate_limit, angle_limit
        if plan is not None:  # a catch that fails swings again on the energy law: its window too
            io[BACK_ANGLE] = 2.0 * max(handover_rad, plan_handover_rad)

    def start_swing(self, deadline: int, theta: float, track: bool = True, actuated: float = 0.0) -> bool:
        """A swing-up begins at ``deadline`` (as ``prepare``'s) with the pendulum at ``theta``
        (unwrapped, hanging) and the actuated coordinate at ``actuated``: the plan, if there is
        one and ``track``, is tracked from its first row, its angle offset by the whole turns
        the pendulum hangs at and its cart (arm) by ``actuated`` (the dynamics do not depend
        on where it is; the caller checks the travel); else the energy law swings. Whether a
        plan is tracked."""
        io = self.io
        io[PLAN_START] = deadline
        io[PLAN_OFFSET] = 2.0 * math.pi * round((theta - math.pi) / (2.0 * math.pi))
        io[PLAN_OFFSET_X] = actuated
        io[PLAN_ON] = 1.0 if track and io[PLAN_ROWS] > 0.0 else 0.0
        io[PLAN_SEEN] = -1.0  # the deviation's rates start from the difference filter's
        return io[PLAN_ON] != 0.0

    @property
    def tracking(self) -> bool:
        """The swing is tracking the plan (not the energy law)."""
        return self.io[PLAN_ON] != 0.0

    @property
    def swing_retries(self) -> int:
        """Failed catches from the swing that may still swing again (0: a failure trips)."""
        return int(self.io[SWING_RETRIES])

    @swing_retries.setter
    def swing_retries(self, retries: int) -> None:
        self.io[SWING_RETRIES] = retries

    def _frame_args(self, io: np.ndarray, est: np.ndarray, kbuf: np.ndarray, out: np.ndarray) -> tuple:
        """The arrays the serial entry takes after the frame (``offer_frame`` writes them out)."""
        return (self._sensor_work, self._tmp, CRC_TABLE, io, est, self._mats, kbuf, self._swing_plan,
                self._command_work, out, self._body)

    def _payload_args(self, io: np.ndarray, est: np.ndarray, kbuf: np.ndarray, out: np.ndarray) -> tuple:
        """The arrays the CAN entry takes after the data bytes (``offer_payload`` writes them out)."""
        return (self._sensor_work, io, est, self._mats, kbuf, self._swing_plan, self._command_work, out)

    def _warm_up(self) -> None:
        """Every entry once on scratch copies: loaded from the cache now, not in a cycle."""
        io, est, kbuf = (a.copy() for a in (self.io, self._est, self._kbuf))
        self._decide_entry(io, est, self._mats, kbuf, self._swing_plan)
        self._frame_entry(b"", *self._frame_args(io, est, kbuf, self._rehearsal_out))
        for kind, data in ((_PAYLOAD, bytearray()), (_CHUNK, b"")):
            self._payload_entry[kind](data, *self._payload_args(io, est, kbuf, self._rehearsal_out))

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
        io[MAY_REPLY] = 1.0  # the whole path, COMMAND frame included (into a buffer the link never writes)
        io[FOLDED] = io[LATE] = io[STALE] = 0.0
        est[cycle_estimator.HAVE] = 1.0
        est[cycle_estimator.LAST_CYCLE] = io[CYCLE] - self.delay - 1
        out = self._rehearsal_out
        if self.wire == "can":
            self._payload_entry[_PAYLOAD](self._rehearsal_payload, *self._payload_args(io, est, kbuf, out))
        else:
            self._frame_entry(self._rehearsal_frame, *self._frame_args(io, est, kbuf, out))

    def prepare(self, mode: int, cycle: int, command_cycle: int, expect_enabled: bool, ref: float,
                ref_caught: float, may_reply: bool = True, deadline: int | None = None) -> None:
        """This cycle's inputs (the loop writes them while the SENSOR is on its way);
        ``may_reply``: the decision may build the COMMAND on a read, for the loop to write at once;
        ``deadline``: the cycle's deadline from the clock's start (default: the cycle)."""
        io = self.io
        io[MAY_REPLY] = 1.0 if may_reply else 0.0
        io[DEADLINE] = cycle if deadline is None else deadline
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

    def offer_frame(self, chunk: bytes) -> int:
        """Serial: ``chunk``, if it is exactly one SENSOR frame of ours; OFFER_DECIDED when
        that decided the cycle (then ``reply`` is the COMMAND frame to write, or None),
        OFFER_TAKEN when it was folded or ignored (keep reading), OFFER_DECLINED (nothing
        changed) for anything else."""
        self.read_ns = monotonic_ns()  # a SENSOR is in: the loop's SYNC -> SENSOR ends here
        code = self._frame_entry(chunk, self._sensor_work, self._tmp, CRC_TABLE, self.io, self._est, self._mats,
                                 self._kbuf, self._swing_plan, self._command_work, self._out, self._body)
        # what follows is offer_payload's too, written out in each: a method call more
        # is ~0.1 us of the ~2 us this hook costs a cycle (rtctl profile's kernel figure)
        if code == DECLINED:
            return OFFER_DECLINED
        if code == FOLDED_ONLY or code == STALE_ONLY:
            return OFFER_TAKEN
        self.code = code
        n = int(self.io[FRAME_LENGTH])
        self.reply = self._view[:n] if code == SEND and n else None
        return OFFER_DECIDED

    def offer_payload(self, data: bytes | bytearray) -> int:
        """CAN: the data bytes of a frame with our SENSOR id, offered as ``offer_frame``
        offers a frame (``reply``: the COMMAND's data bytes, or None)."""
        self.read_ns = monotonic_ns()
        code = self._payload_entry[_PAYLOAD if type(data) is bytearray else _CHUNK](
            data, self._sensor_work, self.io, self._est, self._mats, self._kbuf, self._swing_plan, self._command_work,
            self._out)
        if code == DECLINED:
            return OFFER_DECLINED
        if code == FOLDED_ONLY or code == STALE_ONLY:
            return OFFER_TAKEN
        self.code = code
        n = int(self.io[FRAME_LENGTH])
        self.reply = self._view[:n] if code == SEND and n else None
        return OFFER_DECIDED

    def decide_now(self) -> int:
        """Decide the cycle on the estimate carried to it (no fresher SENSOR is coming)."""
        self.code = self._decide_entry(self.io, self._est, self._mats, self._kbuf, self._swing_plan)
        return self.code

    @property
    def sent_frame(self) -> bool:
        """The last decision built its COMMAND on the read (the loop writes ``reply`` at once)."""
        return self.reply is not None
