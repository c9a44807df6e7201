"""The simulated rig on a simulated clock: plant + motor driver + encoders + firmware.

:class:`Rig` knows nothing about buses or wall-clock time. Its clock is the
internal step counter (``t = step / internal_hz``); :meth:`Rig.advance_to`
integrates up to a step, stopping on the way exactly at every scheduled
event (scenario disturbances, injected driver faults and reboots, the watchdog's expiry,
STATUS and POWER heartbeats); :meth:`Rig.handle` applies one host message at
the present step; replies accumulate in :meth:`Rig.drain`. ``hil.server``
puts it on a wire and paces it to wall-clock time; tests drive it directly.
"""

from __future__ import annotations

import math

import numpy as np

import plants
from firmware_protocol import (
    Command,
    DriverState,
    FaultFlags,
    LimitsConfig,
    Message,
    Power,
    Sensor,
    Sync,
)
from firmware_protocol.driver_rules import BOOT_LIMITS_CONFIG, POWER_PERIOD_MS, STATUS_PERIOD_MS
from firmware_protocol.handshake import encoder_report

from . import stepper as st
from .config import HilConfig, initial_state
from .encoders import Encoders, wire_counts
from .faults import FaultInjector
from .firmware import Firmware
from .timeline import Timeline
from .truth import TruthRecorder

_CLOCK_BITS_MASK = 0xFFF  # SENSOR.driver_time_us carries the low 12 bits
UPRIGHT_RAD = 0.4  # scenario_clock = upright: the clock starts with the angle this close to upright


def _wrap(angle: float) -> float:
    """``angle`` modulo a turn, in [-pi, pi), zero upright."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
_POWER_LIMITS = (0.0, 655.35, -32.768, 32.767)  # DBC ranges of POWER's two signals


class Rig:
    """One simulated rig; see the module docstring."""

    def __init__(self, config: HilConfig, record_truth: bool = True) -> None:
        """``record_truth=False`` keeps no ground truth in memory (a long run without a truth file)."""
        self.config = config
        self.plant = plants.get(config.rig.plant)
        self.h = 1.0 / config.rig.internal_hz
        x0 = np.array(initial_state(config.rig, self.plant), dtype=np.float64)
        params = np.array(self.plant.param_vector(config.rig.params), dtype=np.float64)
        self.stepper = st.PlantStepper(self.plant, params, x0, config.rig.internal_hz)
        self._configure_power_stage()
        self.encoders = Encoders(self.plant, config.encoders)
        self.injector = FaultInjector(config.faults, serial=config.transport.kind == "serial")
        self._cause_until: dict[FaultFlags, float] = {}
        self.step = 0
        boot_limits = LimitsConfig(config.driver.force_limit_n, BOOT_LIMITS_CONFIG.cart_min_counts,
                                   BOOT_LIMITS_CONFIG.cart_max_counts)
        reported = encoder_report(config.encoders.cart_counts_per_m, config.encoders.pend_counts_per_rev)
        if config.rig.driver == "c":
            from .c_firmware import CFirmware  # builds the C firmware at first use

            self.firmware = CFirmware(
                node_id=config.rig.node_id,
                counts=lambda: self.encoders.read(self.stepper.x),
                cause_active=self._cause_active,
                zero_encoders=lambda: self.encoders.zero_here(self.stepper.x),
                power=self.power,
                firmware_version=config.driver.firmware_version,
                limits=boot_limits,
                encoders=reported,
            )
        else:
            self.firmware = Firmware(
                cart_counts=lambda: self.encoders.read(self.stepper.x)[0],
                cause_active=self._cause_active,
                zero_encoders=lambda: self.encoders.zero_here(self.stepper.x),
                firmware_version=config.driver.firmware_version,
                limits=boot_limits,
                encoders=reported,
            )
        # The C core builds SENSOR and sends its heartbeats itself; for the Python reference the rig does.
        self._rig_builds_sensor = not getattr(self.firmware, "builds_sensor", False)
        self._heartbeat_epoch = 0
        self.truth = TruthRecorder(self.plant.state_names, record_truth, config.output.record_steps,
                                   self.stepper.log_columns)
        self.timeline = Timeline()
        self._pushes = 0.0
        if self._rig_builds_sensor:
            self._schedule_heartbeats(0)
        # A person holds the pendulum at the initial state until the controller takes over
        # (rig.hold); the scenario's clock may start at that release.
        self.holding = config.rig.hold != "none"
        self.released_at: float | None = None if self.holding else 0.0
        if config.rig.scenario_clock == "rig":
            self._schedule_scenario(0.0)
        self._await_upright = config.rig.scenario_clock == "upright"
        self._unactuated = self.plant.q_names.index(self.plant.unactuated[0])
        self._schedule_driver_faults()
        self.sensors_sent = 0

    # -- set-up -------------------------------------------------------------------------
    def _configure_power_stage(self) -> None:
        drive, d = self.stepper.drive, self.config.driver
        drive[st.HARD] = d.hard_limit_n
        drive[st.DEADBAND] = d.deadband_n
        drive[st.BRAKE_C] = d.brake_damping_n_s_per_m
        self.stepper.set_lag(d.lag_ms * 1e-3)

    def _steps(self, t: float) -> int:
        """First internal step at or after rig time ``t``."""
        return max(0, math.ceil(t / self.h - 1e-9))

    def _schedule_heartbeats(self, origin_step: int) -> None:
        """STATUS and POWER every period from ``origin_step`` (power-up); a reboot starts them
        again from its own step, as a driver's timers restart at power-up."""
        status_steps = self._steps(STATUS_PERIOD_MS * 1e-3)
        power_steps = self._steps(POWER_PERIOD_MS * 1e-3)
        epoch = self._heartbeat_epoch

        def status() -> None:
            if epoch != self._heartbeat_epoch:
                return  # the driver rebooted since: its new timers run
            self.firmware.outbox.append(self.firmware.status())
            self.timeline.add(self.step + status_steps, status, "status")

        def power() -> None:
            if epoch != self._heartbeat_epoch:
                return
            self.firmware.outbox.append(self.power())
            self.timeline.add(self.step + power_steps, power, "power")

        self.timeline.add(origin_step + status_steps, status, "status")
        self.timeline.add(origin_step + power_steps, power, "power")

    def _reboot_driver(self) -> None:
        self.firmware.reboot(self.t)
        if self._rig_builds_sensor:
            self._heartbeat_epoch += 1
            self._schedule_heartbeats(self.step)

    def _schedule_scenario(self, origin_s: float) -> None:
        """The scenario's events, their times counted from ``origin_s`` of rig time."""
        q_names, param_names = self.plant.q_names, list(self.plant.params)
        for event in self.config.scenario:
            step = self._steps(origin_s + event.at_s)
            if event.kind == "impulse":
                rate = self.plant.n + q_names.index(event.coordinate or self.plant.unactuated[0])
                self.timeline.add(step, lambda i=rate, dv=event.delta_rate: self._kick(i, dv), "impulse")
            elif event.kind == "param":
                index = param_names.index(event.name)
                self.timeline.add(step, lambda i=index, v=event.value: self._set_param(i, v), "param")
            elif event.kind == "push":
                end = self._steps(origin_s + event.at_s + event.duration_s)
                self.timeline.add(step, lambda f=event.force_n: self._push(f), "push start")
                self.timeline.add(end, lambda f=event.force_n: self._push(-f), "push end")

    def _kick(self, rate_index: int, delta_rate: float) -> None:
        # An idealised hit: only the struck coordinate's rate changes, instantly.
        self.stepper.x[rate_index] += delta_rate

    def _set_param(self, index: int, value: float) -> None:
        self.stepper.P[index] = value  # the compiled RHS reads P every step

    def _push(self, force: float) -> None:
        self._pushes += force

    def _schedule_driver_faults(self) -> None:
        for event in self.config.faults.driver_fault:
            def fire(flag=event.flag, until=event.at_s + event.duration_s) -> None:
                self._cause_until[flag] = max(self._cause_until.get(flag, 0.0), until)
                self.firmware.latch(flag, self.t, f"injected {flag.name}")
            self.timeline.add(self._steps(event.at_s), fire, f"fault {event.fault}")
        for at_s in self.config.faults.driver_reboot_at_s:
            self.timeline.add(self._steps(at_s), self._reboot_driver, "driver reboot")

    def _cause_active(self, flag: FaultFlags) -> bool:
        return self.t < self._cause_until.get(flag, -1.0)

    # -- clock --------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Rig time, seconds."""
        return self.step * self.h

    def boot(self) -> None:
        """Power-up: the firmware's announcements go to the outbox."""
        self.firmware.boot(self.t)

    def next_event_step(self) -> int | None:
        """Earliest step at which the rig must stop to act, or None."""
        candidates = [self.timeline.next_step()]
        deadline = self.firmware.next_deadline()
        if deadline is not None:
            candidates.append(self._steps(deadline))
        candidates = [c for c in candidates if c is not None]
        return min(candidates) if candidates else None

    def _sync_power_stage(self) -> None:
        """Hand the firmware's decisions to the compiled loop."""
        fw, drive = self.firmware, self.stepper.drive
        drive[st.MODE] = fw.motor_mode
        drive[st.SETPOINT] = fw.setpoint
        drive[st.PUSH] = self._pushes
        drive[st.WINDOW_ON] = 1.0 if fw.window_checked else 0.0
        drive[st.WIN_LO] = fw.limits.cart_min_counts
        drive[st.WIN_HI] = fw.limits.cart_max_counts
        drive[st.COUNT_SCALE] = self.encoders.cart.counts_per_unit
        drive[st.COUNT_SHIFT] = self.encoders.cart_shift

    def _due(self) -> None:
        for item in self.timeline.pop_due(self.step):
            item.action()
        self.firmware.on_time(self.t)

    def advance_to(self, target_step: int) -> None:
        """Integrate to ``target_step``, acting at every scheduled step on the way."""
        self._due()
        while self.step < target_step:
            stop = self.next_event_step()
            end = target_step if stop is None else min(target_step, max(stop, self.step + 1))
            self._sync_power_stage()
            ran = self._run(end - self.step)
            self.step += ran
            if self.step < end:  # the compiled loop stopped early: the cart left its window
                self.firmware.cart_left_window(self.t)
            self._due()

    def release(self, why: str = "released") -> None:
        """The hand lets go of the plant (the controller drives, or an explicit release)."""
        if not self.holding:
            return
        self.holding = False
        self.released_at = self.t
        self.release_reason = why
        if self.config.rig.scenario_clock == "release":
            self._schedule_scenario(self.t)

    def _run(self, steps: int) -> int:
        if self.holding and self.config.rig.hold == "until_enabled" and self.firmware.state is DriverState.ENABLED:
            self.release("enabled")
        log = self.truth.steps
        if self.holding:
            # time passes, the held plant does not move (and the step log says so, row for row)
            if log is not None:
                self.truth.held(self.stepper.x, steps, int(self.stepper.drive[st.MODE]))
            return steps
        if log is None:
            return self.stepper.advance(steps)
        done = 0
        while done < steps:
            block, row, rows = log.reserve(steps - done)
            ran = self.stepper.advance(rows, block, row)
            log.commit(ran)
            done += ran
            if ran < rows:
                break
        return done

    # -- messages -----------------------------------------------------------------------
    def handle(self, msg: Message) -> None:
        """Apply one host message at the present step."""
        fw = self.firmware
        if isinstance(msg, Sync):
            self._latch(msg)
        elif isinstance(msg, Command):
            fresh_before = fw.fresh_commands
            fw.on_message(msg, self.t)
            fresh = fw.fresh_commands > fresh_before
            self.truth.command(self.t, msg.cycle, msg.force, fresh)
            if fresh and self.holding and self.config.rig.hold == "until_driven" and fw.setpoint != 0.0:
                self.release("driven")
        else:
            fw.on_message(msg, self.t)
        self._due()  # e.g. ENABLE outside the window, or a deadline that is now past

    def _latch(self, msg: Sync) -> None:
        fw, x = self.firmware, self.stepper.x
        if self._await_upright and abs(_wrap(x[self._unactuated])) < UPRIGHT_RAD:
            self._await_upright = False
            self._schedule_scenario(self.t)
        counts = self.encoders.read(x)
        glitch = self.injector.glitch()
        if self._rig_builds_sensor:
            missed = fw.sync(msg, self.t)
            wire = (wire_counts(counts[0] + glitch[0]), wire_counts(counts[1] + glitch[1]))
            fw.outbox.append(Sensor(
                cycle=msg.cycle, cart_counts=wire[0], pend_counts=wire[1],
                driver_time_us=round(self.t * 1e6) & _CLOCK_BITS_MASK, state=fw.state,
                command_missed=missed, watchdog_armed=fw.armed,
            ))
        else:  # the C core latches the encoders as read (glitches included) and answers SENSOR
            sensor = fw.sense(msg, self.t, (counts[0] + glitch[0], counts[1] + glitch[1]))
            missed, wire = sensor.command_missed, (sensor.cart_counts, sensor.pend_counts)
        self.sensors_sent += 1
        self.truth.sync(self.t, msg.cycle, x.tolist(), self.stepper.drive[st.MOTOR], fw.applied_force, counts, wire,
                        int(fw.state), missed)

    def drain(self) -> list[Message]:
        """Messages the rig has to send, oldest first (and forget them)."""
        out = self.firmware.outbox
        self.firmware.outbox = []
        return out

    # -- power stage readings ------------------------------------------------------------
    def power(self) -> Power:
        """POWER now: bus voltage sagging with the motor current, or the under-voltage level."""
        d = self.config.driver
        current = self.stepper.drive[st.MOTOR] / d.force_constant_n_per_a
        volts = d.supply_voltage_v - d.supply_resistance_ohm * abs(current)
        if self._cause_active(FaultFlags.UNDERVOLTAGE):
            volts = d.undervoltage_v
        lo_v, hi_v, lo_a, hi_a = _POWER_LIMITS
        # Round to the wire grid here so the value is representable (10 mV, 1 mA).
        return Power(bus_voltage=round(min(max(volts, lo_v), hi_v), 2),
                     motor_current=round(min(max(current, lo_a), hi_a), 3))

    # -- results ------------------------------------------------------------------------
    def summary(self) -> dict:
        """The run's figures, JSON-ready."""
        fw = self.firmware
        return {
            "plant": self.plant.name,
            "internal_hz": self.config.rig.internal_hz,
            "steps": self.step,
            "rig_time_s": self.t,
            "final_state": fw.state.name,
            "final_faults": [flag.name for flag in FaultFlags if flag and flag in fw.faults],
            "firmware": dict(fw.counters),
            "transitions": [{"t": tr.t, "state": tr.state.name, "faults": int(tr.faults), "reason": tr.reason}
                            for tr in fw.transitions],
            "faults_injected": self.injector.summary(),
            "final_x": dict(zip(self.plant.state_names, map(float, self.stepper.x))),
            "released_at_s": self.released_at,
        }

    def truth_arrays(self) -> dict[str, np.ndarray]:
        arrays = self.truth.arrays(self.firmware.transitions, self.h)
        arrays["param_names"] = np.array(list(self.plant.params))
        arrays["param_values"] = np.array(self.plant.param_vector(self.config.rig.params))
        arrays["internal_hz"] = np.array(self.config.rig.internal_hz)
        arrays["plant"] = np.array(self.plant.name)
        arrays["release_t"] = np.array(np.nan if self.released_at is None else self.released_at)
        return arrays


