"""The driver firmware's state machine, exactly as docs/protocol.md specifies it.

Pure logic on a simulated clock (seconds of rig time): no plant, no wire.
The rig feeds it the messages from the host and the time; it keeps the
state (IDLE / ENABLED / FAULT), the latched faults, the watchdog, the limits
and the counters, tells the power stage what to do (:attr:`motor_mode`,
:attr:`setpoint`), and queues its replies in :attr:`outbox`. It can also
reboot (:meth:`Firmware.reboot`): everything as at power-up, announced again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from firmware_protocol import (
    Command,
    Control,
    ControlRequest,
    DriverState,
    EncoderReport,
    EStop,
    FaultFlags,
    Hello,
    LimitsConfig,
    Message,
    SetLimits,
    SetWatchdog,
    Status,
    Sync,
    VersionReport,
    WatchdogAction,
    WatchdogConfig,
)
from firmware_protocol.dbc import PROTOCOL_VERSION
from firmware_protocol.driver_rules import (
    ARM_TIMEOUT_US,
    BOOT_LIMITS_CONFIG,
    BOOT_WATCHDOG_CONFIG,
    STALE_COMMANDS_MAX,
    cart_in_window,
    clamp_force,
    limits_acceptable,
)
from firmware_protocol.encoder_scales import DEFAULT_CART_COUNTS_PER_METRE, DEFAULT_PEND_COUNTS_PER_REV
from firmware_protocol.handshake import encoder_report, is_compatible

from .stepper import BRAKE, COAST, DRIVE

# Power-stage faults always coast: braking needs a healthy power stage.
_ALWAYS_COAST = FaultFlags.OVERCURRENT | FaultFlags.UNDERVOLTAGE | FaultFlags.OVERTEMPERATURE
# Event faults: their cause is gone as soon as they are latched.
_EVENT_FAULTS = FaultFlags.WATCHDOG | FaultFlags.ESTOP_COMMAND | FaultFlags.OVERCURRENT | FaultFlags.ENCODER
# Level faults whose cause a driver sees again at once when it boots while the cause lasts.
_SEEN_AT_BOOT = FaultFlags.ESTOP_INPUT | FaultFlags.UNDERVOLTAGE | FaultFlags.OVERTEMPERATURE | FaultFlags.CAN_BUS
_TIME_EPS = 1e-9  # float slack when comparing rig times against deadlines


@dataclass(frozen=True)
class Transition:
    """One state or fault-bit change, for the ground-truth log."""

    t: float
    state: DriverState
    faults: FaultFlags
    reason: str


class Firmware:
    """IDLE / ENABLED / FAULT with a latching watchdog, e-stop and limits.

    ``cart_counts`` returns the driver's accumulated cart count now (for the
    travel window); ``cause_active(flag)`` says whether the cause of an
    injected fault (ESTOP_INPUT, CAN_BUS, UNDERVOLTAGE, ...) persists;
    ``zero_encoders`` zeroes both accumulators (ZERO_ENCODERS, and a reboot).
    ``encoders`` is what ENCODER_REPORT says the driver counts. SYNC is not
    a message here: the rig latches the encoders and calls :meth:`sync`.
    """

    def __init__(self, cart_counts: Callable[[], int], cause_active: Callable[[FaultFlags], bool],
                 zero_encoders: Callable[[], None],
                 firmware_version: tuple[int, int, int] = (1, 0, 0),
                 watchdog: WatchdogConfig = BOOT_WATCHDOG_CONFIG,
                 limits: LimitsConfig = BOOT_LIMITS_CONFIG,
                 encoders: EncoderReport = encoder_report(DEFAULT_CART_COUNTS_PER_METRE,
                                                          DEFAULT_PEND_COUNTS_PER_REV)) -> None:
        self._cart_counts = cart_counts
        self._cause_active = cause_active
        self._zero_encoders = zero_encoders
        self.firmware_version = firmware_version
        self.encoders = encoders
        self._boot_watchdog = watchdog
        self._boot_limits = limits
        self.outbox: list[Message] = []
        self.transitions: list[Transition] = []
        # The rig's statistics over the whole run (the summary's), not the driver's wire
        # counters: a reboot does not reset them.
        self.counters = {"fresh_commands": 0, "stale_commands": 0, "ignored_commands": 0, "watchdog_trips": 0,
                         "sync": 0, "estops": 0, "rejected_set_watchdog": 0, "rejected_set_limits": 0,
                         "reboots": 0}
        self._power_up()

    def _power_up(self) -> None:
        """The state after power-up: IDLE, no fault, no handshake, boot watchdog config and
        limits, bridge off, the wire's counters at zero."""
        self.watchdog = self._boot_watchdog
        self.limits = self._boot_limits
        self.state = DriverState.IDLE
        self.faults = FaultFlags.NONE
        self.handshake_ok = False
        self.armed = False
        self.motor_mode = COAST  # bridge off at power-up
        self.setpoint = 0.0
        self.stale_commands = 0
        self.last_command_cycle = 0
        self.last_sync_cycle: int | None = None
        self.command_for_last_sync = False
        self.enabled_at = 0.0
        self.last_fresh_at = 0.0

    # -- outputs ------------------------------------------------------------------------
    def status(self) -> Status:
        return Status(
            state=self.state, watchdog_armed=self.armed, watchdog_action=self.watchdog.action,
            handshake_ok=self.handshake_ok, faults=self.faults, last_command_cycle=self.last_command_cycle,
            applied_force=self.applied_force, stale_commands=self.stale_commands,
        )

    @property
    def fresh_commands(self) -> int:
        """Fresh COMMANDs applied over the run (the rig asks at every COMMAND)."""
        return self.counters["fresh_commands"]

    @property
    def applied_force(self) -> float:
        """The clamped set-point the power stage follows (0 unless ENABLED)."""
        return self.setpoint if self.motor_mode == DRIVE else 0.0

    def version_report(self) -> VersionReport:
        major, minor, patch = self.firmware_version
        return VersionReport(PROTOCOL_VERSION[0], PROTOCOL_VERSION[1], major, minor, patch)

    def boot(self, now: float) -> None:
        """Power-up announcements: VERSION_REPORT, ENCODER_REPORT, WATCHDOG_CONFIG, LIMITS_CONFIG, STATUS."""
        self.outbox += self._boot_announcements()
        self.transitions.append(Transition(now, self.state, self.faults, "boot"))

    def _boot_announcements(self) -> list[Message]:
        return [self.version_report(), self.encoders, self.watchdog, self.limits, self.status()]

    def reboot(self, now: float) -> None:
        """The driver resets (brown-out, reset line, its own watchdog) and boots again.

        Frames queued and not yet sent are lost; the state is as at power-up (IDLE, faults
        cleared, handshake lost: ENABLE is ignored until a HELLO, boot watchdog config and
        limits, motor coasting, counters at zero); both encoder accumulators restart at 0 at
        the present pose, as an incremental encoder's counter does; a level fault whose
        cause lasts (e-stop input, under-voltage, over-temperature, a bad bus) is seen
        again at once (FAULT). Then the boot announcements, as at power-up."""
        self.outbox.clear()
        self._power_up()
        self._zero_encoders()
        self.counters["reboots"] += 1
        still = FaultFlags.NONE
        for flag in FaultFlags:
            if flag and flag & _SEEN_AT_BOOT and self._cause_active(flag):
                still |= flag
        if still:
            self.faults, self.state = still, DriverState.FAULT
        self.outbox += self._boot_announcements()
        self.transitions.append(Transition(now, self.state, self.faults, "reboot"))

    def next_deadline(self) -> float | None:
        """Rig time at which the watchdog (or the arm timeout) expires, if it is running."""
        if self.state is not DriverState.ENABLED:
            return None
        if self.armed:
            return self.last_fresh_at + self.watchdog.timeout_us * 1e-6
        return self.enabled_at + ARM_TIMEOUT_US * 1e-6

    @property
    def window_checked(self) -> bool:
        """The travel window is supervised only while the motor is powered."""
        return self.state is DriverState.ENABLED

    # -- time ---------------------------------------------------------------------------
    def on_time(self, now: float) -> None:
        """Expire the watchdog or the arm timeout if their deadline has passed."""
        deadline = self.next_deadline()
        if deadline is not None and now >= deadline - _TIME_EPS:
            self.counters["watchdog_trips"] += 1
            self.latch(FaultFlags.WATCHDOG, now, "watchdog expired" if self.armed else "never armed")

    def cart_left_window(self, now: float) -> None:
        """The power stage saw the cart count leave the travel window while ENABLED."""
        if self.window_checked and not cart_in_window(self._cart_counts(), self.limits):
            self.latch(FaultFlags.CART_LIMIT, now, "cart left the travel window")

    # -- faults -------------------------------------------------------------------------
    def latch(self, flag: FaultFlags, now: float, reason: str) -> None:
        """Latch a fault bit, apply the stop action, go to FAULT, announce it."""
        before = (self.state, self.faults)
        self.faults |= flag
        if flag == FaultFlags.VERSION_MISMATCH:
            self.handshake_ok = False
        # any latched power-stage fault coasts, not only the one latching now (docs/protocol.md)
        coast = bool(self.faults & _ALWAYS_COAST) or self.watchdog.action is WatchdogAction.COAST
        self._stop(COAST if coast else BRAKE)
        self.state = DriverState.FAULT
        if (self.state, self.faults) != before:
            self._changed(now, reason)

    def _cause_gone(self, flag: FaultFlags) -> bool:
        if flag & _EVENT_FAULTS:
            return True
        if flag == FaultFlags.VERSION_MISMATCH:
            return self.handshake_ok
        if flag == FaultFlags.CART_LIMIT:
            return cart_in_window(self._cart_counts(), self.limits) and not self._cause_active(flag)
        return not self._cause_active(flag)

    def _stop(self, mode: int) -> None:
        self.motor_mode = mode
        self.setpoint = 0.0
        self.armed = False

    def _changed(self, now: float, reason: str) -> None:
        self.transitions.append(Transition(now, self.state, self.faults, reason))
        self.outbox.append(self.status())

    # -- messages -----------------------------------------------------------------------
    def on_message(self, msg: Message, now: float) -> None:
        """Handle one message from the host at rig time ``now``."""
        handler = self._HANDLERS.get(type(msg))
        if handler is not None:
            handler(self, msg, now)

    def sync(self, msg: Sync, now: float) -> bool:
        """SYNC bookkeeping; returns ``command_missed`` for the SENSOR the rig builds."""
        self.counters["sync"] += 1
        missed = (self.state is DriverState.ENABLED and self.armed and self.last_sync_cycle is not None
                  and not self.command_for_last_sync)
        self.last_sync_cycle = msg.cycle
        self.command_for_last_sync = False
        return missed

    def _on_command(self, msg: Command, now: float) -> None:
        if self.state is not DriverState.ENABLED:
            self.counters["ignored_commands"] += 1
            return
        if msg.cycle == self.last_sync_cycle and not self.command_for_last_sync:
            self.command_for_last_sync = True
            self.setpoint = clamp_force(msg.force, self.limits)
            self.armed = True
            self.last_fresh_at = now
            self.last_command_cycle = msg.cycle
            self.counters["fresh_commands"] += 1
        else:
            self.stale_commands = min(self.stale_commands + 1, STALE_COMMANDS_MAX)
            self.counters["stale_commands"] += 1

    def _on_control(self, msg: Control, now: float) -> None:
        request = msg.request
        before = (self.state, self.faults)
        reason = request.name.lower()
        if request is ControlRequest.ENABLE:
            if self.state is DriverState.IDLE and self.handshake_ok:
                self.state = DriverState.ENABLED
                self.motor_mode, self.setpoint, self.armed = DRIVE, 0.0, False
                self.enabled_at = now
                self.stale_commands = 0
                self.last_sync_cycle, self.command_for_last_sync = None, False
                if not cart_in_window(self._cart_counts(), self.limits):
                    # latch() reports the change; that STATUS is also the answer to this CONTROL
                    self.latch(FaultFlags.CART_LIMIT, now, "enabled outside the travel window")
                    return
        elif request is ControlRequest.DISABLE:
            if self.state is DriverState.ENABLED:
                self.state = DriverState.IDLE
                self._stop(COAST if self.watchdog.action is WatchdogAction.COAST else BRAKE)
        elif request is ControlRequest.RESET_FAULT:
            if self.state is DriverState.FAULT:
                for flag in FaultFlags:
                    if flag and flag in self.faults and self._cause_gone(flag):
                        self.faults &= ~flag
                if not self.faults:
                    self.state = DriverState.IDLE
        elif request is ControlRequest.ZERO_ENCODERS:
            if self.state is DriverState.IDLE:
                self._zero_encoders()
        if (self.state, self.faults) != before:
            self.transitions.append(Transition(now, self.state, self.faults, reason))
        self.outbox.append(self.status())  # every CONTROL is answered with STATUS, once

    def _on_estop(self, msg: EStop, now: float) -> None:
        self.counters["estops"] += 1
        self.latch(FaultFlags.ESTOP_COMMAND, now, f"estop {msg.reason.name.lower()}")

    def _on_hello(self, msg: Hello, now: float) -> None:
        if is_compatible(msg.protocol_major):
            self.handshake_ok = True
        else:
            self.latch(FaultFlags.VERSION_MISMATCH, now, f"hello with protocol {msg.protocol_major}")
        self.outbox += [self.version_report(), self.encoders]  # ENCODER_REPORT follows every VERSION_REPORT

    def _on_set_watchdog(self, msg: SetWatchdog, now: float) -> None:
        if self.state is DriverState.IDLE:
            self.watchdog = WatchdogConfig(msg.timeout_us, msg.action)
        else:
            self.counters["rejected_set_watchdog"] += 1
        self.outbox.append(self.watchdog)

    def _on_set_limits(self, msg: SetLimits, now: float) -> None:
        if self.state is DriverState.IDLE and limits_acceptable(msg):
            self.limits = LimitsConfig(msg.force_limit, msg.cart_min_counts, msg.cart_max_counts)
        else:
            self.counters["rejected_set_limits"] += 1
        self.outbox.append(self.limits)

    _HANDLERS: dict[type, Callable] = {
        Command: _on_command, Control: _on_control, EStop: _on_estop, Hello: _on_hello,
        SetWatchdog: _on_set_watchdog, SetLimits: _on_set_limits,
    }
