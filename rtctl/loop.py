"""The fixed-step control loop: one cycle per absolute deadline ``t0 + k dt``.

Each cycle (DESIGN.md): SYNC(k) -> wait for SENSOR(k) (bounded) -> counts to
positions -> state estimate -> kernel -> clamp (in the kernel) -> COMMAND(k),
plus the supervisor's checks and one telemetry row. Everything the cycle
touches is preallocated: the kernel buffer, the estimator's arrays, the
telemetry row. What Python cannot avoid (python-can's frame objects, the
decoded message dataclasses) is freed within the cycle; ``tests/test_loop.py``
shows the memory does not grow over thousands of cycles.

Modes: IDLE (no traffic) -> ARMED (cycling, force 0: the estimator runs and the
driver's watchdog is fed) -> CATCHING (waiting for the pendulum to enter the
catch window) -> RUNNING (the law balances) -> STOPPED; any check that trips
-> FAULT (force 0, driver disabled, reason and cycle latched).
"""

from __future__ import annotations

import math
import queue
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

import firmware_protocol as fp
import plants
from firmware_protocol.unwrap import CART_COUNT_BITS, PEND_COUNT_BITS

from .config import RigConfig
from .cycle_decision import (CART_COUNTS, CAUGHT, DRIVER_STATE, DRIVER_TIME, FIELD_CYCLE, FORCE, HAVE_ESTIMATE,
                             KERNEL_STATUS, PEND_COUNTS, SEND, TRIP, TRIPPED, CycleDecision)
from .cycle_estimator import CycleEstimator
from .estimate import design_kalman
from .gains import load_controller
from .kernel import load_kernel
from .link import HANDLED, DriverLink, Handled, SensorValues
from .modes import Mode
from .realtime import monotonic_ns, sleep_until_ns, spin_until_ns
from .reference import Reference
from .supervisor import Fault, Supervisor
from .telemetry import TelemetryRing, columns_for


# The members the cycle compares against, as module globals: an enum member looked up on
# its class costs ~110 ns in Python 3.11 (a global, ~20), and the cycle made a dozen.
_CATCHING, _RUNNING, _FAULT = Mode.CATCHING, Mode.RUNNING, Mode.FAULT
_CYCLING = frozenset((Mode.ARMED, Mode.CATCHING, Mode.RUNNING))
_ENGAGED = frozenset((Mode.CATCHING, Mode.RUNNING))


class HandshakeError(RuntimeError):
    """The driver did not answer HELLO, or speaks another protocol major."""


@dataclass
class LoopCounters:
    cycles: int = 0
    sensors_missing: int = 0
    sensors_stale: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    status_messages: int = 0
    decided_on_read: int = 0  # SENSORs the compiled decision took straight from the link's read


@dataclass
class DriverView:
    """What the host last heard from the driver (STATUS, POWER, VERSION)."""

    state: str = "IDLE"
    faults: str = ""
    applied_force: float = 0.0
    version: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


class ControlLoop:
    """The rig's control loop over one :class:`DriverLink`."""

    def __init__(self, cfg: RigConfig, link: DriverLink) -> None:
        self.cfg = cfg
        self.link = link
        self.plant = plants.get(cfg.rig.plant)
        kind, gains = load_controller(cfg.controller.gains, self.plant)
        self.controller_kind = kind
        self.kernel = load_kernel(self.plant, kind=kind)
        L = self.kernel.layout
        self.layout = L
        self.buf = self.kernel.new_buffer(gains, input_limit=(cfg.controller.force_limit_n,))
        self.buf[L.offset("dt")] = cfg.dt  # the kernel advances chi, frozen while the force saturates
        self.o_x, self.o_chi, self.o_ref = L.offset("x"), L.offset("chi"), L.offset("ref")
        self.o_tau, self.o_raw = L.offset("tau"), L.offset("tau_raw")
        self.o_z1, self.o_z2, self.o_u = L.offset("z1"), L.offset("z2"), L.offset("u")
        self.ix = self.plant.q_names.index("x")
        self.ith = self.plant.q_names.index("theta")
        n = self.plant.n
        self.n = n
        enc = cfg.encoders
        metres_per_count = enc.cart_sign / enc.cart_counts_per_m
        rad_per_count = enc.pend_sign * 2.0 * math.pi / enc.pend_counts_per_rev
        resolution = np.zeros(n)
        resolution[self.ix] = 1.0 / enc.cart_counts_per_m
        resolution[self.ith] = 2.0 * math.pi / enc.pend_counts_per_rev
        kf = design_kalman(self.plant, cfg.dt, resolution, accel_noise=cfg.estimator.accel_noise)
        tau_f = cfg.estimator.difference_filter_ms * 1e-3
        self.estimator = CycleEstimator(kf, n, diff_alpha=1.0 if tau_f <= 0 else cfg.dt / (tau_f + cfg.dt),
                                        rate_hz=cfg.loop.rate_hz, use_kalman=cfg.estimator.kind == "kalman",
                                        delay_cycles=cfg.loop.sensor_delay_cycles,
                                        encoders=((self.ix, metres_per_count, 0, CART_COUNT_BITS),
                                                  (self.ith, rad_per_count, enc.pend_offset_counts,
                                                   PEND_COUNT_BITS)))
        est = self.estimator
        # views into the estimator's packed buffer
        self.xhat, self.xdiff, self.xctl = est.xhat, est.xdiff, est.xctl
        self.applied = est.applied                # force over the current period (sent this cycle)
        self.applied_before = est.applied_before  # force over the period before
        self.delay = cfg.loop.sensor_delay_cycles
        self.early_sensor: SensorValues | None = None
        self.supervisor = Supervisor(cfg)
        self.reference = Reference(cfg.reference, cfg.dt)
        # estimate, catch, law and checks: one compiled call per cycle (loaded now, not in a cycle)
        self.decision = CycleDecision(self.kernel, self.buf, est, node_id=cfg.rig.node_id, x_index=self.ix,
                                      theta_index=self.ith, delay_cycles=self.delay,
                                      catch_angle=cfg.safety.catch_angle_rad, catch_rate=cfg.safety.catch_rate_rad_s,
                                      cart_limit=self.supervisor.cart_limit,
                                      angle_window=self.supervisor.angle_window,
                                      driver_fault_state=int(fp.DriverState.FAULT),
                                      driver_enabled_state=int(fp.DriverState.ENABLED))
        self.ring = TelemetryRing(columns_for(self.plant.state_names, self.plant.n2), cfg.telemetry.ring_rows)
        self.col = self.ring.index
        # first column of each estimate block, looked up once (the names are built strings)
        self.col_est = self.col["est_" + self.plant.state_names[0]]
        self.col_diff = self.col["diff_" + self.plant.state_names[0]]
        self.mode = Mode.IDLE
        self.counters = LoopCounters()
        self.driver = DriverView()
        self.commands: queue.SimpleQueue = queue.SimpleQueue()
        self.k = 0
        self.slot = 0
        self.t0_ns = 0
        self.run_start_ns = 0
        self.have_estimate = False
        self.on_event: Callable[[str], None] = lambda text: None

    # -- driver set-up ------------------------------------------------------------------
    def handshake(self, timeout_s: float = 2.0) -> fp.VersionReport:
        """HELLO until VERSION_REPORT; then the watchdog and limits (IDLE only)."""
        end = time.monotonic() + timeout_s
        report = None
        while report is None and time.monotonic() < end:
            self.link.send(fp.host_hello())
            wait_end = time.monotonic() + 0.1
            while time.monotonic() < wait_end:
                msg = self.link.recv(wait_end - time.monotonic())
                if isinstance(msg, fp.VersionReport):
                    report = msg
                    break
                if msg is not None:
                    self._absorb(msg)
        if report is None:
            raise HandshakeError(f"no VERSION_REPORT from node {self.cfg.rig.node_id} within {timeout_s:g} s "
                                 f"(is the driver or the HIL rig running, on the configured transport?)")
        try:
            fp.check_driver_version(report)
        except fp.VersionMismatchError as exc:
            raise HandshakeError(str(exc)) from None
        self.driver.version = f"{report}"
        self.link.send(fp.SetWatchdog(timeout_us=int(self.cfg.daemon.driver_watchdog_ms * 1000),
                                      action=fp.WatchdogAction.BRAKE))
        limits = getattr(fp, "SetLimits", None)
        if limits is not None:
            window = int(self.cfg.safety.cart_soft_limit_m * self.cfg.encoders.cart_counts_per_m * 1.15)
            window = min(window, 32767)
            self.link.send(limits(force_limit=self.cfg.controller.force_limit_n,
                                  cart_min_counts=-window, cart_max_counts=window))
        return report

    def _absorb(self, msg: fp.Message) -> None:
        """Bookkeeping of driver messages other than the cycle's SENSOR."""
        if isinstance(msg, fp.Status):
            self.counters.status_messages += 1
            self.driver.state = msg.state.name
            self.driver.faults = str(msg.faults) if msg.faults else ""
            self.driver.applied_force = msg.applied_force
        elif isinstance(msg, fp.VersionReport) and self.mode not in (Mode.IDLE,):
            self._trip("driver sent VERSION_REPORT unasked: it rebooted")
        else:
            self.driver.extra[type(msg).__name__] = msg

    # -- modes ----------------------------------------------------------------------------
    def arm(self) -> None:
        """Enable the driver and start cycling with zero force."""
        if self.mode == Mode.FAULT:
            raise RuntimeError(f"reset the fault first ({self.supervisor.fault.reason})")
        self.link.send(fp.Control(request=fp.ControlRequest.ENABLE))
        self.mode = Mode.ARMED
        self.have_estimate = False
        self.on_event("armed")

    def start(self) -> None:
        """From ARMED: wait for the catch window, then balance."""
        if self.mode != Mode.ARMED:
            raise RuntimeError(f"start needs ARMED, the loop is {self.mode.name}")
        self.mode = Mode.CATCHING
        self.on_event("catching")

    def stop(self) -> None:
        """Force 0, driver disabled."""
        self.link.send(fp.Command(cycle=fp.wire_cycle(self.k), force=0.0))
        self.link.send(fp.Control(request=fp.ControlRequest.DISABLE))
        if self.mode != Mode.FAULT:
            self.mode = Mode.STOPPED
        self.on_event("stopped")

    def estop(self) -> None:
        self.link.send(fp.EStop(reason=fp.EstopReason.OPERATOR))
        self._trip("e-stop from the operator")

    def reset(self) -> None:
        self.link.send(fp.Control(request=fp.ControlRequest.RESET_FAULT))
        self.supervisor.reset()
        self.mode = Mode.IDLE
        self.on_event("reset")

    def _trip(self, reason: str) -> Fault:
        fault = self.supervisor.trip(reason, self.k)
        if self.mode != Mode.FAULT:
            self.mode = Mode.FAULT
            self.link.send(fp.Command(cycle=fp.wire_cycle(self.k), force=0.0))
            self.link.send(fp.Control(request=fp.ControlRequest.DISABLE))
            self.on_event(f"FAULT at cycle {fault.cycle}: {fault.reason}")
        return fault

    @property
    def cycling(self) -> bool:
        return self.mode in _CYCLING

    # -- one cycle --------------------------------------------------------------------------
    def _wait_sensor(self, k_wire: int, until_ns: int,
                     handler: CycleDecision | None) -> SensorValues | Handled | None:
        """This cycle's SENSOR: HANDLED when the link's read went straight to the compiled
        decision, its values when it came another way, None when it did not come in time."""
        early = self.early_sensor
        if early is not None:
            self.early_sensor = None
            if early[FIELD_CYCLE] == k_wire:
                return early
        while True:
            remaining = (until_ns - monotonic_ns()) * 1e-9
            if remaining <= 0:
                return None
            got = self.link.recv_cycle(remaining, handler)
            if got is None or got is HANDLED:
                return got
            if type(got) is tuple:  # a SENSOR's values
                if got[FIELD_CYCLE] == k_wire:
                    return got
                if fp.cycle_delta(got[FIELD_CYCLE], k_wire) > 0:
                    self.early_sensor = got  # already the next cycle's (delay mode): keep it
                else:
                    self.counters.sensors_stale += 1
            else:
                self._absorb(got)

    def cycle(self, deadline_ns: int, wake_ns: int, period_ns: int) -> tuple[bool, int]:
        """One control cycle (the loop has already waited for ``deadline_ns``).

        Returns (overran, deadlines to skip): it overran when it ended after the
        next deadline; with the ``skip`` policy the missed deadlines are skipped."""
        cfg = self.cfg
        k = self.k
        k_wire = fp.wire_cycle(k)
        self.link.send_sync(k_wire)
        sync_ns = monotonic_ns()
        # While the SENSOR is on its way: the decision's inputs, the reference included
        # (peeked; it moves only if the law runs).
        decision = self.decision
        io = decision.io
        mode = self.mode
        expect = fp.wire_cycle(k - self.delay)
        t_run = (deadline_ns - self.run_start_ns) * 1e-9
        decision.prepare(mode, expect, k_wire, self.have_estimate, mode in _ENGAGED and k > 50,
                         self.reference.peek(t_run) if mode == _RUNNING else 0.0,
                         self.reference.peek(0.0) if mode == _CATCHING else 0.0)
        # The decision may act on the SENSOR's bytes at once (and the link write its
        # COMMAND) only when no Python-side check can stop this cycle first.
        handler = decision if self.supervisor.fault is None and not self.ring.overflowed else None
        sensor = self._wait_sensor(expect, deadline_ns + int(cfg.loop.sensor_timeout_fraction * cfg.dt * 1e9),
                                   handler)
        got_ns = monotonic_ns()
        measured = sensor is not None
        if not measured:
            self.counters.sensors_missing += 1
        self.supervisor.sensor(measured, k)  # before the decision's checks: its reason comes first
        command_ns = math.nan
        if sensor is HANDLED:
            self.counters.decided_on_read += 1
            code = decision.code
            if decision.sent_frame:
                command_ns = got_ns  # written by the link before it returned
            got_ns = decision.read_ns
        else:
            code = decision.from_values(sensor)
        self.have_estimate = io[HAVE_ESTIMATE] != 0.0
        x = self.xctl
        buf = self.buf
        if io[CAUGHT] != 0.0:
            self.mode = _RUNNING
            self.run_start_ns = deadline_ns
            self.on_event(f"caught at cycle {k}: theta = {x[self.ith]:+.4f} rad")
        if self.mode == _RUNNING:
            self.reference.commit(buf[self.o_ref])  # the law ran with it
        status = int(io[KERNEL_STATUS])
        if code == TRIPPED:
            self.supervisor.decision_trip(int(io[TRIP]), k, x=x[self.ix], theta=x[self.ith], kernel_status=status,
                                          driver_state=int(io[DRIVER_STATE]), driver_faults=self.driver.faults)
        if self.ring.overflowed:
            self.supervisor.trip("telemetry writer a full ring behind: stopping rather than losing rows", k)
        force = io[FORCE]
        if self.supervisor.fault is not None and self.mode != _FAULT:
            self._trip(self.supervisor.fault.reason)
            force = 0.0
        if code == SEND and self.mode != _FAULT and math.isnan(command_ns):
            self.link.send_command(k_wire, force)
            command_ns = monotonic_ns()
        self.applied_before[0] = self.applied[0]
        self.applied[0] = force
        end_ns = monotonic_ns()
        next_deadline = deadline_ns + period_ns
        overran = end_ns > next_deadline
        skip = 0
        if overran and cfg.loop.overrun_policy == "skip":
            skip = int((end_ns - next_deadline) // period_ns) + 1
        row = self.ring.row()
        c = self.col
        row[c["cycle"]] = k
        row[c["deadline_ns"]] = deadline_ns - self.t0_ns
        row[c["wake_ns"]] = wake_ns - self.t0_ns
        row[c["lateness_us"]] = (wake_ns - deadline_ns) * 1e-3
        row[c["sensor_latency_us"]] = (got_ns - sync_ns) * 1e-3 if measured else math.nan
        row[c["sync_to_command_us"]] = (command_ns - sync_ns) * 1e-3
        row[c["cycle_us"]] = (end_ns - wake_ns) * 1e-3
        if measured:
            row[c["cart_counts"]] = io[CART_COUNTS]
            row[c["pend_counts"]] = io[PEND_COUNTS]
            row[c["driver_time_us"]] = io[DRIVER_TIME]
        else:
            row[c["cart_counts"]] = row[c["pend_counts"]] = row[c["driver_time_us"]] = math.nan
        row[self.col_est:self.col_est + 2 * self.n] = self.xhat
        row[self.col_diff:self.col_diff + 2 * self.n] = self.xdiff
        n2 = self.plant.n2
        row[c["z1_0"]:c["z1_0"] + n2] = buf[self.o_z1:self.o_z1 + n2]
        row[c["z2_0"]:c["z2_0"] + n2] = buf[self.o_z2:self.o_z2 + n2]
        row[c["chi_0"]:c["chi_0"] + n2] = buf[self.o_chi:self.o_chi + n2]
        row[c["u_0"]:c["u_0"] + n2] = buf[self.o_u:self.o_u + n2]
        row[c["force_raw"]] = buf[self.o_raw] if self.mode == _RUNNING else 0.0
        row[c["force_cmd"]] = force
        row[c["ref"]] = buf[self.o_ref]
        row[c["mode"]] = int(self.mode)
        row[c["kernel_status"]] = status
        row[c["sensor_ok"]] = 1.0 if measured else 0.0
        row[c["overrun"]] = 1.0 if overran else 0.0
        row[c["skipped"]] = skip
        self.ring.commit()
        self.counters.cycles += 1
        self.k += 1
        return overran, skip

    # -- the loop ------------------------------------------------------------------------------
    def run(self, *, duration_s: float | None = None, should_stop: Callable[[], bool] = lambda: False,
            handle_commands: Callable[[], None] | None = None) -> None:
        """Cycle at the configured rate until ``should_stop()``, the duration, or the loop leaves cycling."""
        cfg = self.cfg
        period_ns = int(round(1e9 / cfg.loop.rate_hz))
        spin_ns = int(cfg.loop.spin_us * 1000)
        rehearse = self.decision.rehearse if cfg.loop.rehearse else None
        wait = (lambda d: spin_until_ns(d, spin_ns, rehearse)) if cfg.loop.wake == "spin" else sleep_until_ns
        self.t0_ns = monotonic_ns() + period_ns
        self.run_start_ns = self.t0_ns
        self.slot = 0
        end_ns = None if duration_s is None else self.t0_ns + int(duration_s * 1e9)
        while self.cycling and not should_stop():
            deadline = self.t0_ns + self.slot * period_ns
            if end_ns is not None and deadline >= end_ns:
                break
            wait(deadline)
            wake = monotonic_ns()
            if handle_commands is not None:
                handle_commands()
                if not self.cycling:
                    break
            overran, skip = self.cycle(deadline, wake, period_ns)
            self.slot += 1 + skip
            self.counters.overruns += overran
            self.counters.skipped_deadlines += skip
            fault = self.supervisor.overrun(overran, self.k)
            if fault is not None and self.mode != Mode.FAULT:
                self._trip(fault.reason)
