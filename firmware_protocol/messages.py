"""One frozen dataclass per protocol message, plus the enums their fields use.

Field names are exactly the signal names in ``rig.dbc`` (checked at import by
:mod:`firmware_protocol.schema`), and values are *physical*: forces in newtons,
times in microseconds, counts in encoder counts. The codecs apply the DBC's
scales; nothing here knows a bit position or a frame id.

The enum values mirror the DBC value tables (``VAL_``) so the C firmware gets
the same names as ``#define``s; a test checks the two agree.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, fields
from typing import ClassVar, Union


class DriverState(enum.IntEnum):
    """Driver state machine (see docs/protocol.md)."""

    IDLE = 0  # motor bridge off, no fault latched
    ENABLED = 1  # motor follows COMMAND, watchdog supervises
    FAULT = 2  # motor stopped, at least one fault bit latched


class WatchdogAction(enum.IntEnum):
    """What the driver does to the motor on watchdog expiry, e-stop or disable."""

    COAST = 0  # bridge high-impedance: the cart rolls freely
    BRAKE = 1  # windings shorted: dynamic braking stops the cart quickly


class ControlRequest(enum.IntEnum):
    """State-machine requests carried by CONTROL."""

    ENABLE = 1
    DISABLE = 2
    RESET_FAULT = 3
    REQUEST_STATUS = 4
    ZERO_ENCODERS = 5


class EstopReason(enum.IntEnum):
    """Why the host sent ESTOP; logged by the driver, same effect for all."""

    OPERATOR = 0
    SAFETY_MONITOR = 1
    HOST_ERROR = 2


class FaultFlags(enum.IntFlag):
    """Latched fault bits in STATUS.faults."""

    NONE = 0
    WATCHDOG = 1 << 0  # no fresh COMMAND within the watchdog timeout
    ESTOP_COMMAND = 1 << 1  # ESTOP frame received
    ESTOP_INPUT = 1 << 2  # hardware e-stop input asserted
    OVERCURRENT = 1 << 3
    CART_LIMIT = 1 << 4  # end-of-travel switch, or the cart left the SET_LIMITS window while ENABLED
    ENCODER = 1 << 5  # illegal quadrature transition
    UNDERVOLTAGE = 1 << 6
    OVERTEMPERATURE = 1 << 7
    CAN_BUS = 1 << 8  # driver went error-passive or bus-off
    VERSION_MISMATCH = 1 << 9  # HELLO with a different protocol major


@dataclass(frozen=True, slots=True)
class EStop:
    """Host -> driver, event: stop now and latch ESTOP_COMMAND."""

    DBC_NAME: ClassVar[str] = "ESTOP"
    reason: EstopReason = EstopReason.OPERATOR


@dataclass(frozen=True, slots=True)
class Sync:
    """Host -> driver, every tick: latch the encoders for cycle ``cycle``."""

    DBC_NAME: ClassVar[str] = "SYNC"
    cycle: int  # host cycle counter k modulo 2**16


@dataclass(frozen=True, slots=True)
class Sensor:
    """Driver -> host, once per SYNC: the encoder sample latched at that SYNC."""

    DBC_NAME: ClassVar[str] = "SENSOR"
    cycle: int  # echo of the SYNC's cycle
    cart_counts: int  # low 16 bits of the accumulated cart count, signed
    pend_counts: int  # low 16 bits of the accumulated pendulum count, signed
    driver_time_us: int  # low 12 bits of the driver's microsecond clock
    state: DriverState
    command_missed: bool  # COMMAND for the previous cycle had not arrived
    watchdog_armed: bool


@dataclass(frozen=True, slots=True)
class Command:
    """Host -> driver, once per SENSOR: the force for cycle ``cycle``, in newtons."""

    DBC_NAME: ClassVar[str] = "COMMAND"
    cycle: int
    force: float  # newtons; integer millinewtons on the wire


@dataclass(frozen=True, slots=True)
class Status:
    """Driver -> host: state, latched faults and watchdog bookkeeping."""

    DBC_NAME: ClassVar[str] = "STATUS"
    state: DriverState
    watchdog_armed: bool
    watchdog_action: WatchdogAction
    handshake_ok: bool
    faults: FaultFlags
    last_command_cycle: int
    applied_force: float  # newtons, after the driver's clamp
    stale_commands: int  # ignored COMMANDs since ENABLE, saturating at 255


@dataclass(frozen=True, slots=True)
class Control:
    """Host -> driver, event: a state-machine request."""

    DBC_NAME: ClassVar[str] = "CONTROL"
    request: ControlRequest


@dataclass(frozen=True, slots=True)
class SetWatchdog:
    """Host -> driver, IDLE only: watchdog timeout and stop action."""

    DBC_NAME: ClassVar[str] = "SET_WATCHDOG"
    timeout_us: int
    action: WatchdogAction


@dataclass(frozen=True, slots=True)
class Hello:
    """Host -> driver, before ENABLE: the host's protocol version."""

    DBC_NAME: ClassVar[str] = "HELLO"
    protocol_major: int
    protocol_minor: int


@dataclass(frozen=True, slots=True)
class VersionReport:
    """Driver -> host, at boot and in answer to HELLO: protocol and firmware versions."""

    DBC_NAME: ClassVar[str] = "VERSION_REPORT"
    protocol_major: int
    protocol_minor: int
    firmware_major: int
    firmware_minor: int
    firmware_patch: int


@dataclass(frozen=True, slots=True)
class WatchdogConfig:
    """Driver -> host, in answer to SET_WATCHDOG and at boot: the effective config."""

    DBC_NAME: ClassVar[str] = "WATCHDOG_CONFIG"
    timeout_us: int
    action: WatchdogAction


@dataclass(frozen=True, slots=True)
class SetLimits:
    """Host -> driver, IDLE only: force limit (N) and cart travel window (raw cart counts)."""

    DBC_NAME: ClassVar[str] = "SET_LIMITS"
    force_limit: float  # newtons, >= 0; integer millinewtons on the wire
    cart_min_counts: int  # window is [cart_min_counts, cart_max_counts], min < max
    cart_max_counts: int


@dataclass(frozen=True, slots=True)
class LimitsConfig:
    """Driver -> host, at boot and in answer to SET_LIMITS: the limits in effect."""

    DBC_NAME: ClassVar[str] = "LIMITS_CONFIG"
    force_limit: float
    cart_min_counts: int
    cart_max_counts: int


@dataclass(frozen=True, slots=True)
class Power:
    """Driver -> host, every 100 ms: DC bus voltage and motor current."""

    DBC_NAME: ClassVar[str] = "POWER"
    bus_voltage: float  # volts; 10 mV steps on the wire
    motor_current: float  # amperes, signed like the force; mA on the wire


@dataclass(frozen=True, slots=True)
class EncoderReport:
    """Driver -> host, right after every VERSION_REPORT (protocol 1.2 on): what the driver counts.

    The host checks it against its rig config before ENABLE
    (:func:`firmware_protocol.handshake.check_encoder_report`)."""

    DBC_NAME: ClassVar[str] = "ENCODER_REPORT"
    cart_counts_per_m: float  # counts per metre of the linear channel; 0.01 counts/m steps on the wire
    pend_counts_per_rev: int  # counts per revolution of the angular channel


Message = Union[
    EStop, Sync, Sensor, Command, Status, Control, SetWatchdog, Hello, VersionReport, WatchdogConfig,
    SetLimits, LimitsConfig, Power, EncoderReport,
]
"""Any protocol message."""

ALL_MESSAGE_TYPES: tuple[type, ...] = (
    EStop, Sync, Sensor, Command, Status, Control, SetWatchdog, Hello, VersionReport, WatchdogConfig,
    SetLimits, LimitsConfig, Power, EncoderReport,
)


def field_names(cls: type) -> tuple[str, ...]:
    """The signal names of message type ``cls`` in field order, the order of its value
    tuples (``cls(*values)``); :mod:`schema` checks at import that they are rig.dbc's."""
    return tuple(f.name for f in fields(cls))
