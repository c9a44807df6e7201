"""The C driver firmware (``firmware_protocol/c/driver.c``) in the HIL rig, through ctypes.

Two layers:

* :class:`CDriver`: the core as a board runs it, frames in and frames out, on
  the host's HAL (``firmware_protocol/c/host/host_hal.c``) whose inputs (clock,
  encoder counts, e-stop input, fault causes, power readings) the caller sets.
  The differential test drives it beside the Python reference.
* :class:`CFirmware`: what ``hil/rig.py`` needs of a firmware (the attributes and
  methods of :class:`hil.firmware.Firmware`), on a :class:`CDriver`, with the rig's
  physics as the HAL. Unlike the Python reference it builds SENSOR at SYNC and
  sends the STATUS and POWER heartbeats itself (``builds_sensor``): every frame
  the host receives is the C core's. The rig's endpoints send messages, so each
  frame is decoded here, and re-encoded by the endpoint; a frame that does not
  encode back to the very bytes the C core sent is an error, never sent.

The library is built at first use with the system C compiler
(:mod:`firmware_protocol.c_build`).
"""

from __future__ import annotations

import ctypes
from functools import lru_cache
from typing import Callable

from firmware_protocol import (
    DriverState,
    EncoderReport,
    EstopReason,
    FaultFlags,
    LimitsConfig,
    Message,
    Power,
    Sensor,
    Status,
    Sync,
    WatchdogAction,
    WatchdogConfig,
)
from firmware_protocol.c_build import build_library
from firmware_protocol.dbc import dbc_message
from firmware_protocol.errors import ProtocolError
from firmware_protocol.cantools_codec import decode_payload, encode_payload
from firmware_protocol.ids import CMD_ID_BITS, MAX_CMD_ID

from .stepper import BRAKE, COAST, DRIVE
from .firmware import Transition

_u8, _u16, _u32, _i16, _i32 = ctypes.c_uint8, ctypes.c_uint16, ctypes.c_uint32, ctypes.c_int16, ctypes.c_int32
_QUEUE_FRAMES = 64  # HOST_QUEUE_FRAMES
_US_WRAP = 1 << 32


class CFirmwareError(RuntimeError):
    """The C driver did something the rig cannot pass on (a frame the codec rejects)."""


class DriverConfig(ctypes.Structure):
    _fields_ = [("node_id", _u8), ("fw_major", _u8), ("fw_minor", _u8), ("fw_patch", _u8),
                ("cart_counts_per_m_centi", _u32), ("pend_counts_per_rev", _u32), ("boot_force_limit_mn", _u16)]


class _HostFrame(ctypes.Structure):
    _fields_ = [("id", _u16), ("len", _u8), ("data", _u8 * 8)]


class HostHal(ctypes.Structure):
    """``struct host_hal``: the inputs set before a call, the outputs read after it."""

    _fields_ = [("now_us", _u32), ("cart_counts", _i32), ("pend_counts", _i32), ("estop_input", _u8),
                ("fault_causes", _u16), ("bus_voltage_10mv", _u16), ("motor_current_ma", _i16),
                ("zero_requests", _u32), ("power_mode", _u8), ("power_force_mn", _i16), ("power_calls", _u32),
                ("queued", _u32), ("overflow", _u32), ("frames", _HostFrame * _QUEUE_FRAMES)]


_STAT_NAMES = ("syncs", "fresh_commands", "stale_commands", "ignored_commands", "watchdog_trips", "estops",
               "rejected_set_watchdog", "rejected_set_limits", "rx_ignored", "tx_dropped")


class _Stats(ctypes.Structure):
    _fields_ = [(name, _u32) for name in _STAT_NAMES]


class HostView(ctypes.Structure):
    """``struct host_view``: a flat copy of the driver after a call."""

    _fields_ = [(n, _u8) for n in ("state", "handshake_ok", "armed", "motor_mode", "watchdog_action",
                                   "stale_commands", "have_sync", "command_for_last_sync")] \
        + [(n, _u16) for n in ("faults", "watchdog_timeout_us", "force_limit_mn", "last_command_cycle",
                               "last_sync_cycle")] \
        + [(n, _i16) for n in ("force_mn", "cart_min_counts", "cart_max_counts")] \
        + [(n, _u32) for n in ("now_us", "enabled_at_us", "last_fresh_us", "next_status_us", "next_power_us",
                               "next_deadline_us")] \
        + [("watchdog_running", _u8), ("watchdog_deadline_us", _u32), ("log_count", _u32), ("stats", _Stats)]


class CTransition(ctypes.Structure):
    _fields_ = [("t_us", _u32), ("faults", _u16), ("state", _u8), ("why", _u8), ("detail", _u8)]


# enum driver_why -> the reason the Python reference gives the same change
WHY_POWER_UP, WHY_LATCHED = 0, 11
_REASONS: dict[int, Callable[[int], str]] = {
    1: lambda _: "enable", 2: lambda _: "disable", 3: lambda _: "reset_fault",
    4: lambda _: "watchdog expired", 5: lambda _: "never armed",
    6: lambda _: "cart left the travel window", 7: lambda _: "enabled outside the travel window",
    8: lambda detail: f"estop {EstopReason(detail).name.lower()}", 9: lambda _: "e-stop input open",
    10: lambda detail: f"hello with protocol {detail}",
}

_LEVEL_CAUSES = (FaultFlags.UNDERVOLTAGE, FaultFlags.OVERTEMPERATURE, FaultFlags.CAN_BUS, FaultFlags.CART_LIMIT)

# HAL_POWER_* -> the stepper's power-stage modes
_MODES = {0: COAST, 1: BRAKE, 2: DRIVE}


@lru_cache(maxsize=1)
def load_library() -> ctypes.CDLL:
    """The C core built for this host (compiled at first use; CBuildError without a compiler)."""
    lib = ctypes.CDLL(str(build_library()))
    ptr, hal, view = ctypes.c_void_p, ctypes.POINTER(HostHal), ctypes.POINTER(HostView)
    for name in ("host_driver_size", "host_hal_size", "host_view_size"):
        getattr(lib, name).restype = ctypes.c_size_t
        getattr(lib, name).argtypes = []
    lib.host_init.argtypes = [ptr, hal, ctypes.POINTER(DriverConfig)]
    lib.host_on_frame.argtypes = [ptr, hal, _u16, ctypes.c_char_p, _u8]
    lib.host_poll.argtypes = [ptr, hal]
    lib.host_latch.argtypes = [ptr, hal, _u16]
    lib.host_view.argtypes = [ptr, view]
    lib.host_transition.argtypes = [ptr, _u32, ctypes.POINTER(CTransition)]
    lib.host_transition.restype = ctypes.c_bool
    lib.host_frame_valid.argtypes = [ptr, _u16, ctypes.c_char_p, _u8]
    lib.host_frame_valid.restype = ctypes.c_bool
    for name in ("host_init", "host_on_frame", "host_poll", "host_latch", "host_view"):
        getattr(lib, name).restype = None
    sizes = {"host_hal_size": HostHal, "host_view_size": HostView}
    for name, struct in sizes.items():
        if getattr(lib, name)() != ctypes.sizeof(struct):
            raise CFirmwareError(f"{name}: the C struct is {getattr(lib, name)()} bytes, ctypes has "
                                 f"{ctypes.sizeof(struct)}: hil/c_firmware.py and host_hal.h disagree")
    return lib


class CDriver:
    """The C core on the host HAL: set :attr:`hal`'s inputs, call, read the frames it sent."""

    def __init__(self, config: DriverConfig, lib: ctypes.CDLL | None = None) -> None:
        self.lib = lib or load_library()
        self.config = config
        self._driver = ctypes.create_string_buffer(self.lib.host_driver_size())
        self.hal = HostHal()
        self.view = HostView()
        self._transitions_seen = 0

    # -- calls: each returns the frames sent, (id, data) ---------------------------------
    def init(self, now_us: int) -> list[tuple[int, bytes]]:
        self.hal.now_us = now_us % _US_WRAP
        self._transitions_seen = 0
        self.lib.host_init(self._driver, self.hal, self.config)
        return self._after()

    def on_frame(self, arb_id: int, data: bytes, now_us: int) -> list[tuple[int, bytes]]:
        self.hal.now_us = now_us % _US_WRAP
        self.lib.host_on_frame(self._driver, self.hal, arb_id, bytes(data), len(data))
        return self._after()

    def poll(self, now_us: int) -> list[tuple[int, bytes]]:
        self.hal.now_us = now_us % _US_WRAP
        self.lib.host_poll(self._driver, self.hal)
        return self._after()

    def latch(self, flag: int, now_us: int) -> list[tuple[int, bytes]]:
        self.hal.now_us = now_us % _US_WRAP
        self.lib.host_latch(self._driver, self.hal, flag)
        return self._after()

    def frame_valid(self, arb_id: int, data: bytes) -> bool:
        """Would the core act on this frame (a valid host message for its node)?"""
        return bool(self.lib.host_frame_valid(self._driver, arb_id, bytes(data), len(data)))

    def _after(self) -> list[tuple[int, bytes]]:
        self.lib.host_view(self._driver, self.view)
        hal = self.hal
        frames = [(f.id, bytes(f.data[:f.len])) for f in hal.frames[:hal.queued]]
        hal.queued = 0
        return frames

    def new_transitions(self) -> list[CTransition]:
        """Transitions logged since the last call of this (the ring keeps the last 16)."""
        out = []
        while self._transitions_seen < self.view.log_count:
            entry = CTransition()
            if self.lib.host_transition(self._driver, self._transitions_seen, entry):
                out.append(entry)
            self._transitions_seen += 1
        return out

    def stats(self) -> dict[str, int]:
        return {name: getattr(self.view.stats, name) for name in _STAT_NAMES}


def _raw(message: Message, byte_from: int, byte_to: int, signed: bool = False) -> int:
    """A raw field of a message as the codec encodes it (the wire's grid, the codec's rounding)."""
    _, data = encode_payload(message)
    return int.from_bytes(data[byte_from:byte_to], "little", signed=signed)


_FORCE = dbc_message("COMMAND").get_signal_by_name("force").conversion
_LIMIT = dbc_message("LIMITS_CONFIG").get_signal_by_name("force_limit").conversion


class CFirmware:
    """:class:`hil.firmware.Firmware`'s face on the C core, for :class:`hil.rig.Rig`.

    ``counts()`` gives the rig's accumulated (cart, pendulum) counts now; ``power()``
    the POWER the rig's power stage reads now; the other arguments are Firmware's."""

    builds_sensor = True  # SENSOR at SYNC and the STATUS / POWER heartbeats are the core's

    def __init__(self, *, node_id: int, counts: Callable[[], tuple[int, int]],
                 cause_active: Callable[[FaultFlags], bool], zero_encoders: Callable[[], None],
                 power: Callable[[], Power], firmware_version: tuple[int, int, int], limits: LimitsConfig,
                 encoders: EncoderReport, lib: ctypes.CDLL | None = None) -> None:
        self.node_id = node_id
        self._counts, self._cause_active, self._zero, self._power = counts, cause_active, zero_encoders, power
        self.firmware_version = tuple(firmware_version)
        self.encoders = encoders
        major, minor, patch = firmware_version
        config = DriverConfig(node_id=node_id, fw_major=major, fw_minor=minor, fw_patch=patch,
                              cart_counts_per_m_centi=_raw(encoders, 0, 4),
                              pend_counts_per_rev=encoders.pend_counts_per_rev,
                              boot_force_limit_mn=_raw(LimitsConfig(limits.force_limit, 0, 1), 0, 2))
        self.driver = CDriver(config, lib)
        self.outbox: list[Message] = []
        self.transitions: list[Transition] = []
        self._base = dict.fromkeys(("fresh_commands", "stale_commands", "ignored_commands", "watchdog_trips",
                                    "sync", "estops", "rejected_set_watchdog", "rejected_set_limits"), 0)
        self._reboots = 0
        self._t = 0.0
        self._t_us = 0  # rig time of the last call, integer us, not wrapped
        self._latch_reason = ""
        # power-up as the rig is built: its announcements wait for boot(); the first power-up
        # does not zero the HIL's encoders (they report the plant's convention, docs/hil.md)
        self._set_inputs(0.0)
        self._pending_boot = self._messages(self.driver.init(0))
        self.driver.new_transitions()
        self._zeros_seen = self.driver.hal.zero_requests

    # -- the HAL's inputs from the rig, the core's outputs to it ------------------------
    def _set_inputs(self, now: float, counts: tuple[int, int] | None = None) -> int:
        """The HAL's inputs at ``now``; ``counts`` the encoders as latched, else read now."""
        self._t = now
        self._t_us = now_us = round(now * 1e6)
        hal = self.driver.hal
        hal.cart_counts, hal.pend_counts = counts if counts is not None else self._counts()
        hal.estop_input = bool(self._cause_active(FaultFlags.ESTOP_INPUT))
        causes = 0
        for flag in _LEVEL_CAUSES:
            if self._cause_active(flag):
                causes |= int(flag)
        hal.fault_causes = causes
        view = self.driver.view
        if (now_us - view.next_power_us) % _US_WRAP < (1 << 31) or not view.next_power_us:
            power = self._power()  # POWER is due: what the power stage reads now
            hal.bus_voltage_10mv = _raw(power, 0, 2)
            hal.motor_current_ma = _raw(power, 2, 4, signed=True)
        return now_us

    def _messages(self, frames: list[tuple[int, bytes]]) -> list[Message]:
        out = []
        for arb_id, data in frames:
            node, cmd = arb_id >> CMD_ID_BITS, arb_id & MAX_CMD_ID
            try:
                msg = decode_payload(cmd, data)
            except ProtocolError as exc:
                raise CFirmwareError(f"the C driver sent a frame the codec rejects: id {arb_id:#x} "
                                     f"data {data.hex()}: {exc}") from None
            if node != self.node_id:
                raise CFirmwareError(f"the C driver sent id {arb_id:#x}, not a frame of node {self.node_id}")
            out.append(msg)
        return out

    def _after(self, frames: list[tuple[int, bytes]], reason: str | None = None) -> list[Message]:
        messages = self._messages(frames)
        self.outbox += messages
        for entry in self.driver.new_transitions():
            if entry.why == WHY_POWER_UP:
                why = reason or "boot"
            elif entry.why == WHY_LATCHED:
                why = self._latch_reason
            else:
                why = _REASONS[entry.why](entry.detail)
            self.transitions.append(Transition(self._t, DriverState(entry.state), FaultFlags(entry.faults), why))
        if self.driver.hal.zero_requests != self._zeros_seen:
            self._zeros_seen = self.driver.hal.zero_requests
            self._zero()
        return messages

    # -- what the rig calls --------------------------------------------------------------
    def boot(self, now: float) -> None:
        """Power-up announcements (the core powered up when the rig was built)."""
        self.outbox += self._pending_boot
        self._pending_boot = []
        self.transitions.append(Transition(now, self.state, self.faults, "boot"))

    def reboot(self, now: float) -> None:
        """The board resets: queued frames are lost, the core powers up again and announces it."""
        self.outbox.clear()
        for key, name in (("fresh_commands", "fresh_commands"), ("stale_commands", "stale_commands"),
                          ("ignored_commands", "ignored_commands"), ("watchdog_trips", "watchdog_trips"),
                          ("sync", "syncs"), ("estops", "estops"), ("rejected_set_watchdog", "rejected_set_watchdog"),
                          ("rejected_set_limits", "rejected_set_limits")):
            self._base[key] += getattr(self.driver.view.stats, name)
        self._reboots += 1
        now_us = self._set_inputs(now)
        self._after(self.driver.init(now_us), reason="reboot")

    def on_message(self, msg: Message, now: float) -> None:
        """A host message at rig time ``now``, as its frame."""
        cmd, data = encode_payload(msg)
        now_us = self._set_inputs(now)
        self._after(self.driver.on_frame(self.node_id << CMD_ID_BITS | cmd, data, now_us))

    def sense(self, msg: Sync, now: float, latched_counts: tuple[int, int]) -> Sensor:
        """SYNC: the core latches ``latched_counts`` (the encoders as read, glitches included)
        and the clock, and answers SENSOR (in the outbox, and returned)."""
        cmd, data = encode_payload(msg)
        now_us = self._set_inputs(now, latched_counts)
        sent = self._after(self.driver.on_frame(self.node_id << CMD_ID_BITS | cmd, data, now_us))
        sensors = [m for m in sent if isinstance(m, Sensor)]
        if len(sensors) != 1:
            raise CFirmwareError(f"the C driver answered SYNC({msg.cycle}) with {sent}")
        return sensors[0]

    def on_time(self, now: float) -> None:
        """Deadlines and heartbeats due at ``now`` (driver_poll). Skipped before the core's next
        deadline: in the rig nothing else a poll checks changes unannounced (injected faults
        latch through :meth:`latch`, the window's exit through :meth:`cart_left_window`)."""
        deadline = self.next_deadline()
        if deadline is not None and round(now * 1e6) < round(deadline * 1e6):
            return
        self._poll(now)

    def _poll(self, now: float) -> None:
        now_us = self._set_inputs(now)
        self._after(self.driver.poll(now_us))

    def cart_left_window(self, now: float) -> None:
        """The cart count left the window: the core's poll sees it."""
        self._poll(now)

    def latch(self, flag: FaultFlags, now: float, reason: str) -> None:
        """A board fault input (the rig's injected faults)."""
        self._latch_reason = reason
        now_us = self._set_inputs(now)
        self._after(self.driver.latch(int(flag), now_us))

    def next_deadline(self) -> float | None:
        """Rig time of the core's next poll (a watchdog or arm deadline, or a heartbeat)."""
        view = self.driver.view
        ahead = (view.next_deadline_us - view.now_us) % _US_WRAP
        if ahead >= 1 << 31:
            ahead -= _US_WRAP
        return (self._t_us + ahead) * 1e-6

    # -- state, read from the core ---------------------------------------------------------
    @property
    def state(self) -> DriverState:
        return DriverState(self.driver.view.state)

    @property
    def faults(self) -> FaultFlags:
        return FaultFlags(self.driver.view.faults)

    @property
    def armed(self) -> bool:
        return bool(self.driver.view.armed)

    @property
    def handshake_ok(self) -> bool:
        return bool(self.driver.view.handshake_ok)

    @property
    def stale_commands(self) -> int:
        return self.driver.view.stale_commands

    @property
    def motor_mode(self) -> int:
        return _MODES[self.driver.view.motor_mode]

    @property
    def setpoint(self) -> float:
        """The clamped set-point in newtons, as the Python reference holds it (raw x 0.001)."""
        return float(_FORCE.raw_to_scaled(self.driver.view.force_mn, False)) if self.driver.view.force_mn else 0.0

    @property
    def applied_force(self) -> float:
        return self.setpoint if self.motor_mode == DRIVE else 0.0

    @property
    def window_checked(self) -> bool:
        return self.state is DriverState.ENABLED

    @property
    def limits(self) -> LimitsConfig:
        v = self.driver.view
        return LimitsConfig(float(_LIMIT.raw_to_scaled(v.force_limit_mn, False)), v.cart_min_counts, v.cart_max_counts)

    @property
    def watchdog(self) -> WatchdogConfig:
        v = self.driver.view
        return WatchdogConfig(v.watchdog_timeout_us, WatchdogAction(v.watchdog_action))

    @property
    def last_fresh_at(self) -> float:
        ahead = (self.driver.view.last_fresh_us - self.driver.view.now_us) % _US_WRAP
        return (self._t_us + ahead - (_US_WRAP if ahead >= 1 << 31 else 0)) * 1e-6

    @property
    def fresh_commands(self) -> int:
        """Fresh COMMANDs applied over the run, reboots included (the rig asks at every COMMAND)."""
        return self._base["fresh_commands"] + self.driver.view.stats.fresh_commands

    @property
    def counters(self) -> dict[str, int]:
        """The run's statistics (over reboots), named as the Python reference's."""
        s = self.driver.view.stats
        now = {"fresh_commands": s.fresh_commands, "stale_commands": s.stale_commands,
               "ignored_commands": s.ignored_commands, "watchdog_trips": s.watchdog_trips, "sync": s.syncs,
               "estops": s.estops, "rejected_set_watchdog": s.rejected_set_watchdog,
               "rejected_set_limits": s.rejected_set_limits}
        out = {key: self._base[key] + value for key, value in now.items()}
        out["reboots"] = self._reboots
        return out

    def status(self) -> Status:
        v = self.driver.view
        return Status(state=self.state, watchdog_armed=self.armed, watchdog_action=WatchdogAction(v.watchdog_action),
                      handshake_ok=self.handshake_ok, faults=self.faults, last_command_cycle=v.last_command_cycle,
                      applied_force=self.applied_force, stale_commands=v.stale_commands)
