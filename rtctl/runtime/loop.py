"""The fixed-step control loop: one cycle per absolute deadline ``t0 + k dt``.

Each cycle (DESIGN.md): SYNC(k) -> wait for SENSOR(k) (bounded) -> counts to
positions -> state estimate -> kernel -> clamp (in the kernel) -> COMMAND(k),
plus the supervisor's checks and one telemetry row; from the SENSOR's bytes to the
COMMAND's it is one compiled call (:mod:`rtctl.runtime.cycle_decision`). Everything the
cycle touches is preallocated: the kernel buffer, the estimator's arrays, the
telemetry row. What Python cannot avoid (python-can's frame objects, a message
other than SENSOR decoded by the library) is freed within the cycle; ``tests/test_loop.py``
shows the memory does not grow over thousands of cycles.

Modes: IDLE (no traffic) -> ARMED (cycling, force 0: the estimator runs and the
driver's watchdog is fed) -> CATCHING (waiting for the pendulum to enter the
catch window) or SWINGING (the swing-up law, from hanging) -> RUNNING (the law
balances) -> STOPPED; any check that trips -> FAULT (force 0, driver disabled,
reason and cycle latched).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

import firmware_protocol as fp
import plants

from ..config import RigConfig, accel_noise_for
from ..controller.cycle_estimator import CycleEstimator, history_length
from ..controller.estimate import design_kalman
from ..controller.gains import load_controller
from ..controller.kernel import load_kernel
from .cycle_decision import OFFER_DECIDED, OFFER_DECLINED, CycleDecision
from .decision_io import (AGE, CAUGHT, DROPPED, FOLDED, FORCE, HAVE, KERNEL_STATUS, LAST_CART, LAST_PEND,
                          LAST_STATE, LAST_TIME, LATE, SEND, STALE, SWING_RATE, TRIP, TRIPPED, TURNS)
from .link import DriverLink, LinkLost
from .modes import CommandRefused, Mode, check_command
from .realtime import monotonic_ns, sleep_until_ns, spin_until_ns
from .reference import Reference
from .rig_model import rig_model
from .stalls import StallRecord
from .supervisor import Fault, Supervisor
from .swing import not_hanging, swing_plan
from .telemetry import TelemetryRing, columns_for


# The members the cycle compares against, as module globals: an enum member looked up on
# its class costs ~110 ns in Python 3.11 (a global, ~20), and the cycle made a dozen.
_CATCHING, _RUNNING, _FAULT, _CHECKING = Mode.CATCHING, Mode.RUNNING, Mode.FAULT, Mode.CHECKING
_SWINGING = Mode.SWINGING
_CYCLING = frozenset((Mode.ARMED, Mode.CATCHING, Mode.RUNNING, Mode.CHECKING, Mode.SWINGING))
_ENGAGED = frozenset((Mode.CATCHING, Mode.RUNNING, Mode.SWINGING))
_AWAITING_CATCH = frozenset((Mode.CATCHING, Mode.SWINGING))


HELLO_ANSWER_NS = 1_000_000_000  # a VERSION_REPORT this long after our last HELLO is a reboot's
ENCODER_REPORT_WAIT_S = 0.2      # how long after VERSION_REPORT the handshake waits for ENCODER_REPORT
ARM_CONFIRM_S = 0.5              # how long arm waits for the driver's STATUS saying ENABLED
ENABLE_RESEND_S = 0.05           # ENABLE again after this long without a STATUS (the frame or its answer lost)
REINTRODUCE_EVERY_S = 1.0        # a rebooted driver that did not answer HELLO is asked again this often
SWING_HOLD_S = 3.0               # a catch from the swing that held this long is a balancing run: a fall trips


class HandshakeError(RuntimeError):
    """The driver did not answer HELLO, speaks another protocol major, or counts its
    encoders otherwise than the rig config says."""


@dataclass
class LoopCounters:
    cycles: int = 0
    sensors_missing: int = 0   # cycles in which no new SENSOR was folded into the estimate
    sensors_late: int = 0      # SENSORs older than the loop waits for, folded in when they came
    sensors_stale: int = 0     # SENSORs not newer than one already folded (duplicated, overtaken): ignored
    overruns: int = 0
    skipped_deadlines: int = 0
    status_messages: int = 0
    decided_on_read: int = 0  # cycles whose COMMAND the link wrote in the very read that brought the SENSOR


@dataclass
class DriverView:
    """What the host last heard from the driver (STATUS, POWER, VERSION), and when."""

    state: str = "unknown"
    heard_ns: int = 0                  # monotonic time of the last STATUS (0: none yet)
    fault_names: list[str] = field(default_factory=list)   # the faults latched in the last STATUS
    fault_cycles: dict[str, int] = field(default_factory=dict)  # each fault's first report, by loop cycle
    applied_force: float = 0.0
    version: str = ""
    encoders: str = ""                 # what its ENCODER_REPORT said (or why there is none)
    # why the driver must be introduced again (HELLO, watchdog, limits) before anything is
    # enabled: it rebooted; "" when the handshake stands
    reintroduce: str = ""
    reintroduce_error: str = ""        # what the last attempt to introduce it again met
    extra: dict[str, Any] = field(default_factory=dict)
    sensor_state: int = -1     # the state field of the newest SENSOR folded, and when it came
    sensor_heard_ns: int = 0

    def latest_state(self) -> tuple[str, int]:
        """The driver's state as last reported (STATUS or SENSOR, the newer) and when."""
        if self.sensor_heard_ns > self.heard_ns and self.sensor_state >= 0:
            return fp.DriverState(self.sensor_state).name, self.sensor_heard_ns
        return self.state, self.heard_ns

    @property
    def faults(self) -> str:
        """The latched faults by name ("WATCHDOG, CART_LIMIT"), "" for none."""
        return ", ".join(self.fault_names)


def fault_names(flags: fp.FaultFlags) -> list[str]:
    """Every fault bit set, by its name (``str(flags)`` is "1" on Python 3.11)."""
    return [flag.name for flag in fp.FaultFlags if flag and flag in flags]


def read_until_decided(link: DriverLink, decision: CycleDecision, until_ns: int,
                       absorb: Callable[[fp.Message], None]) -> bool:
    """Read -> decide -> write: every SENSOR the link reads is offered to ``decision`` as
    its bytes until one decides the cycle (True; its COMMAND, when the decision built it on
    the read, written at once) or ``until_ns`` passes (False). What the decision declines
    the link decodes as any read; every other message goes to ``absorb``."""
    while True:
        remaining = (until_ns - monotonic_ns()) * 1e-9
        if remaining <= 0:
            return False
        got = link.read_cycle(remaining)
        if got is None:
            return False
        if type(got) is not bytes and type(got) is not bytearray:
            absorb(got)
            continue
        offered = decision.offer(got)
        if offered == OFFER_DECLINED:
            link.declined(got)
            continue
        link.taken()
        if offered == OFFER_DECIDED:
            reply = decision.reply
            if reply is not None:
                link.write_reply(reply)
            return True


class ControlLoop:
    """The rig's control loop over one :class:`DriverLink`."""

    def __init__(self, cfg: RigConfig, link: DriverLink | None) -> None:
        """``link`` may be given later (the daemon opens it once it owns the rig)."""
        self.cfg = cfg
        self.link = link
        self.plant = plants.get(cfg.rig.plant)
        # which coordinate each encoder reads, their scales, the limits: from the plant and the config
        self.rig = rig = rig_model(cfg)
        kind, gains = load_controller(cfg.controller.gains, self.plant)
        self.controller_kind = kind
        self.kernel = load_kernel(self.plant, kind=kind)
        L = self.kernel.layout
        self.layout = L
        self.buf = self.kernel.new_buffer(gains, input_limit=(rig.input_limit,))
        self.buf[L.offset("dt")] = cfg.dt  # the kernel advances chi, frozen while the force saturates
        self.o_x, self.o_chi, self.o_ref = L.offset("x"), L.offset("chi"), L.offset("ref")
        self.o_tau, self.o_raw = L.offset("tau"), L.offset("tau_raw")
        self.o_z1, self.o_z2, self.o_u = L.offset("z1"), L.offset("z2"), L.offset("u")
        self.ix, self.ith = rig.actuated.coordinate, rig.unactuated.coordinate
        n = self.plant.n
        self.n = n
        resolution = np.array(rig.resolution)
        self.accel_noise = accel_noise_for(cfg, getattr(gains, "accel_noise", None))
        kf = design_kalman(self.plant, cfg.dt, resolution, accel_noise=self.accel_noise)
        tau_f = cfg.estimator.difference_filter_ms * 1e-3
        self.delay = cfg.loop.sensor_delay_cycles
        # The oldest SENSOR worth acting on: the one the loop waits for, and the cycles the
        # supervisor lets pass without one before it trips.
        max_age = self.delay + cfg.loop.max_missed_sensors
        self.estimator = CycleEstimator(kf, n, diff_alpha=1.0 if tau_f <= 0 else cfg.dt / (tau_f + cfg.dt),
                                        rate_hz=cfg.loop.rate_hz, use_kalman=cfg.estimator.kind == "kalman",
                                        history=history_length(max_age + 1),
                                        encoders=(rig.actuated.estimator_channel,
                                                  rig.unactuated.estimator_channel))
        est = self.estimator
        # views into the estimator's packed buffer
        self.xhat, self.xdiff, self.xctl = est.xhat, est.xdiff, est.xctl
        self.supervisor = Supervisor(cfg, rig)
        self.reference = Reference(cfg.reference, cfg.dt)
        # estimate, catch, law and checks: one compiled call per cycle (loaded now, not in a cycle)
        self.decision = CycleDecision(self.kernel, self.buf, est, rig, node_id=cfg.rig.node_id,
                                      delay_cycles=self.delay, max_age_cycles=max_age,
                                      catch_angle=cfg.safety.catch_angle_rad, catch_rate=cfg.safety.catch_rate_rad_s,
                                      wire=cfg.transport.kind)
        # the swing-up, if the rig config names one: its constants in the decision once
        self.swing = swing_plan(cfg, self.plant, rig.input_limit, rig.travel_limit)
        if self.swing is not None:
            sp = self.swing
            self.decision.configure_swingup(sp.gains.vector()[:5], sp.params, force_limit=sp.force_limit,
                                            handover_rad=sp.handover_rad, rate_limit=sp.rate_limit,
                                            angle_limit=sp.angle_limit,
                                            plan=sp.track.rows if sp.track is not None else None,
                                            plan_handover_rad=sp.first_handover_rad,
                                            plan_alpha=sp.track.rate_alpha if sp.track is not None else 1.0,
                                            lead_s=sp.band.lead_s, band_rad=sp.band.band_rad)
        self.ring = TelemetryRing(columns_for(self.plant.state_names, self.plant.n2), cfg.telemetry.ring_rows)
        self.col = self.ring.index
        # first column of each estimate block, looked up once (the names are built strings)
        self.col_est = self.col["est_" + self.plant.state_names[0]]
        self.col_diff = self.col["diff_" + self.plant.state_names[0]]
        self.mode = Mode.IDLE
        self.counters = LoopCounters()
        self.stalls = StallRecord()
        self._last_sensor_ns = 0    # when the newest SENSOR was folded (0: none since arming)
        self.driver = DriverView()
        self.k = 0
        self.slot = 0
        self.deadlines = 0  # deadlines passed since the loop was made, skipped ones too: the plan's clock
        self.t0_ns = 0
        self.run_start_k = 0       # cycle of the catch: the reference's clock starts there
        # the start and swingup commands' cycle and deadline: the catch timeout and the swing's
        # budget count deadlines (wall time: a loaded loop that skips some still runs out)
        self.catching_since_k, self.catching_since_deadline = 0, 0
        self.catch_timeout_cycles = int(cfg.safety.catch_timeout_s * cfg.loop.rate_hz)
        self.swinging_since_k, self.swinging_since_deadline = 0, 0
        self.swing_budget_cycles = int(cfg.swingup.budget_s * cfg.loop.rate_hz)
        self.swing_hold_cycles = int(SWING_HOLD_S * cfg.loop.rate_hz)
        self._swing_holds_at: int | None = None  # the cycle a catch from the swing counts as held
        self.armed_k = 0
        self.hello_ns = 0
        self.hellos_unanswered = 0  # HELLOs sent that no VERSION_REPORT has answered yet
        self.introduced = False     # the first handshake completed
        self._next_reintroduce = 0.0
        self.link_dead = False
        self.lockstep = cfg.loop.pacing == "lockstep"
        self.sensor_timeout_ns = int(cfg.loop.sensor_timeout_fraction * cfg.dt * 1e9)
        self.lockstep_timeout_ns = int(cfg.loop.lockstep_timeout_s * 1e9)
        # how long after SYNC the loop waits for its SENSOR
        self._sensor_wait_ns = self.lockstep_timeout_ns if self.lockstep else self.sensor_timeout_ns
        # Set by the daemon when a helper the loop relies on fails (the telemetry writer: disk
        # full, I/O error; the control socket): a trip with this reason at the next cycle.
        self.helper_failure: str | None = None
        self.on_event: Callable[[str], None] = lambda text: None
        # a mode change (old, new, what happened); the daemon records it with its kind
        self.on_mode: Callable[[Mode, Mode, str], None] = lambda old, new, text: self.on_event(text)
        # a run's deadline clock starts: (cycle, wall-clock ns of its first deadline)
        self.on_clock_start: Callable[[int, int], None] = lambda k, unix_ns: None

    # -- driver set-up ------------------------------------------------------------------
    def handshake(self, timeout_s: float = 2.0,
                  should_stop: Callable[[], bool] = lambda: False) -> fp.VersionReport | None:
        """HELLO until VERSION_REPORT and (from protocol 1.2) the ENCODER_REPORT that follows
        it, checked against the rig config; then the watchdog and limits (IDLE only). None
        when ``should_stop()`` said so first (a signal during start-up); HandshakeError, one
        line, when the driver does not answer, speaks another major or counts otherwise."""
        end = time.monotonic() + timeout_s
        report: fp.VersionReport | None = None
        encoders: fp.EncoderReport | None = None
        while time.monotonic() < end:
            if should_stop():
                return None
            self.link.send(fp.host_hello())  # again if the answer, or its ENCODER_REPORT, was lost
            self.hello_ns = time.monotonic_ns()
            self.hellos_unanswered += 1
            wait_end = min(time.monotonic() + (ENCODER_REPORT_WAIT_S if report else 0.1), end)
            while time.monotonic() < wait_end:
                msg = self.link.recv(wait_end - time.monotonic())
                if isinstance(msg, fp.VersionReport):
                    report = msg
                    self.hellos_unanswered -= 1
                elif isinstance(msg, fp.EncoderReport):
                    if report is not None:  # one from before our answer is not its
                        encoders = msg
                elif msg is not None:
                    self._absorb(msg)
                if report is not None and (encoders is not None
                                           or report.protocol_minor < fp.ENCODER_REPORT_SINCE_MINOR):
                    break
            if report is not None and (encoders is not None or report.protocol_minor < fp.ENCODER_REPORT_SINCE_MINOR):
                break
        if report is None:
            raise HandshakeError(f"no VERSION_REPORT from node {self.cfg.rig.node_id} within {timeout_s:g} s "
                                 f"(is the driver or the HIL rig running, on the configured transport?)")
        enc = self.cfg.encoders
        try:
            fp.check_driver_version(report)
            warning = fp.check_encoder_report(encoders, protocol_minor=report.protocol_minor,
                                              cart_counts_per_m=enc.cart_counts_per_m,
                                              pend_counts_per_rev=enc.pend_counts_per_rev)
        except fp.VersionMismatchError as exc:  # EncoderMismatchError included
            raise HandshakeError(str(exc)) from None
        self.driver.version = f"{report}"
        self.driver.encoders = (warning or "") if encoders is None else \
            f"{encoders.cart_counts_per_m:g} counts/m, {encoders.pend_counts_per_rev} counts/rev"
        if warning:
            self.on_event(f"warning: {warning}")
        self.link.send(fp.SetWatchdog(timeout_us=int(self.cfg.daemon.driver_watchdog_ms * 1000),
                                      action=fp.WatchdogAction.BRAKE))
        window = self.rig.travel_window_counts()
        self.link.send(fp.SetLimits(force_limit=self.rig.input_limit, cart_min_counts=-window,
                                    cart_max_counts=window))
        self.introduced = True
        return report

    def _driver_rebooted(self, why: str) -> None:
        """The driver rebooted: it must be introduced again before anything is enabled, and
        its encoders restarted their counts. Cycling, that is a trip."""
        if not self.driver.reintroduce:
            self.driver.reintroduce = why
            self.driver.reintroduce_error = ""
            self._next_reintroduce = 0.0
            self.on_event(f"the driver rebooted ({why}): it is introduced again (HELLO, watchdog, limits) "
                          f"before anything is enabled")
        if self.mode in _CYCLING:
            self._trip(f"driver rebooted ({why})")

    def _reintroduce(self) -> None:
        """A rebooted driver, while the loop does not cycle: the handshake again (a short
        one, retried every REINTRODUCE_EVERY_S), and the encoders' next counts a first sample."""
        now = time.monotonic()
        if now < self._next_reintroduce:
            return
        self._next_reintroduce = now + REINTRODUCE_EVERY_S
        why = self.driver.reintroduce
        try:
            report = self.handshake(timeout_s=0.3)
        except HandshakeError as exc:
            if str(exc) != self.driver.reintroduce_error:
                self.on_event(f"the rebooted driver is not introduced yet: {exc}")
            self.driver.reintroduce_error = str(exc)
            return
        self.estimator.forget_counts()
        self.driver.reintroduce = self.driver.reintroduce_error = ""
        self.on_event(f"the driver, rebooted ({why}), introduced again: {report}")

    def listen(self, timeout_s: float) -> None:
        """Between runs: take what the driver sends (STATUS heartbeats, a reboot's
        VERSION_REPORT) so the status stays true while the loop is not cycling."""
        if self.link_dead:
            time.sleep(timeout_s)
            return
        end = time.monotonic() + timeout_s
        try:
            if self.driver.reintroduce and not self.cycling:
                self._reintroduce()
            while True:
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return
                msg = self.link.recv(remaining)
                if msg is None:
                    return
                if not isinstance(msg, fp.Sensor):
                    self._absorb(msg)
        except LinkLost as exc:
            self.link_lost(exc)

    def all_counters(self) -> dict[str, int]:
        """The loop's counters, the wire's, the pushes the estimator found (a push restarts
        its gain schedule: a disturbance the model did not predict) and the readings its
        glitch gate held off (no motion of the rig gives them)."""
        return {**self.counters.__dict__, **self.link_counters(), "estimator_pushes": self.estimator.pushes,
                "estimator_outliers": self.estimator.outliers}

    def link_counters(self) -> dict[str, int]:
        """The wire's error counters: CRC errors, malformed and foreign frames."""
        stats = self.link.stats if self.link is not None else None
        out = {"malformed_frames": 0, "foreign_frames": 0, "crc_errors": 0, "raced_reads": 0}
        if stats is not None:
            out["malformed_frames"] = stats.malformed
            out["foreign_frames"] = stats.foreign
            out["raced_reads"] = stats.raced_reads
            out["crc_errors"] = getattr(self.link, "crc_errors", 0)
        return out

    def _unasked(self) -> bool:
        """Whether a VERSION_REPORT (or a STATUS of a driver nobody introduced) heard now
        answers none of our HELLOs: none is waiting for its answer, or the last one was sent
        too long ago. Not before the first handshake (what came before it is not news)."""
        if not self.introduced:
            return False
        if self.hellos_unanswered > 0 and time.monotonic_ns() - self.hello_ns <= HELLO_ANSWER_NS:
            return False
        self.hellos_unanswered = 0
        return True

    def _absorb(self, msg: fp.Message) -> None:
        """Bookkeeping of driver messages other than the cycle's SENSOR; a reboot's
        announcement (VERSION_REPORT unasked, or a STATUS of a driver nobody introduced)
        means the handshake again before anything is enabled."""
        if isinstance(msg, fp.Status):
            self.counters.status_messages += 1
            if not msg.handshake_ok and self._unasked():
                self._driver_rebooted("its STATUS says no HELLO since it started")
            driver = self.driver
            driver.state = msg.state.name
            driver.heard_ns = time.monotonic_ns()
            driver.fault_names = fault_names(msg.faults)
            for name in driver.fault_names:
                driver.fault_cycles.setdefault(name, self.k)
            driver.applied_force = msg.applied_force
        elif isinstance(msg, fp.VersionReport):
            # A late answer to one of our HELLOs is not a reboot; any other VERSION_REPORT
            # is the driver's boot announcement.
            if self._unasked():
                self._driver_rebooted("it sent VERSION_REPORT unasked")
            else:
                self.hellos_unanswered -= 1
        else:
            self.driver.extra[type(msg).__name__] = msg

    # -- modes ----------------------------------------------------------------------------
    def command(self, name: str, arg: Any = None) -> None:
        """Carry out an operator command if the mode table allows it in this mode
        (:data:`rtctl.runtime.modes.COMMANDS`), else raise :class:`CommandRefused` naming the mode.
        Run by the loop's own thread, between cycles."""
        check_command(name, self.mode, self.supervisor.fault.reason if self.supervisor.fault else None)
        try:
            self._carry_out(name, arg)
        except LinkLost as exc:
            self.link_lost(exc)
            raise CommandRefused(f"{name} failed: {exc}") from None

    def _carry_out(self, name: str, arg: Any) -> None:
        if name == "arm":
            self.arm()
        elif name == "start":
            self.start()
        elif name == "swingup":
            self.swingup()
        elif name == "stop":
            self.stop()
        elif name == "estop":
            self.estop()
        elif name == "reset":
            self.reset()
        elif name == "encoders":
            self.check_encoders()
        elif name == "setpoint":
            self.reference.set_point(arg)
        elif name == "trajectory":
            self.reference = arg
        else:  # pragma: no cover - check_command knows every command
            raise CommandRefused(f"unknown command {name!r}")

    def arm(self) -> None:
        """Enable the driver and start cycling with zero force (IDLE or STOPPED only), once
        the driver's STATUS says ENABLED; refused with the driver's reason otherwise."""
        check_command("arm", self.mode, self.supervisor.fault.reason if self.supervisor.fault else None)
        driver = self.driver
        if driver.reintroduce:
            raise CommandRefused(f"arm refused: the driver rebooted ({driver.reintroduce}) and is not introduced "
                                 f"again yet" + (f": {driver.reintroduce_error}" if driver.reintroduce_error else ""))
        refusal = self._enable()
        if refusal is not None:
            self.link.send(fp.Control(request=fp.ControlRequest.DISABLE))  # whatever it did, it stays off
            raise CommandRefused(f"arm refused: {refusal}")
        self._begin_cycling(Mode.ARMED, "armed")

    def _begin_cycling(self, mode: Mode, text: str) -> None:
        """A run begins: its stalls and SENSOR gaps measured afresh, the estimate restarted
        (the next SENSOR starts it), then ``mode``."""
        self._last_sensor_ns = 0
        self.stalls.clear()
        self.estimator.restart()
        self.armed_k = self.k
        self._enter(mode, text)

    def _enter(self, mode: Mode, text: str) -> None:
        """The one place the mode changes (after construction): set it, then say so."""
        old, self.mode = self.mode, mode
        self.on_mode(old, mode, text)

    def check_encoders(self) -> None:
        """Cycle with the driver left IDLE (bridge off): SYNC, SENSOR, the estimate and the
        checks, never a COMMAND or an ENABLE, so x and theta can be checked by hand."""
        check_command("encoders", self.mode, None)
        if self.driver.reintroduce:
            raise CommandRefused(f"encoders refused: the driver rebooted ({self.driver.reintroduce}) and is not "
                                 f"introduced again yet")
        self._begin_cycling(Mode.CHECKING, "encoder check: cycling with the driver IDLE, no COMMAND is sent")

    def _enable(self) -> str | None:
        """ENABLE, and the driver's answer (every CONTROL is answered with STATUS): None when
        a STATUS says ENABLED within ARM_CONFIRM_S, else why not, in the driver's words (its
        last STATUS of the wait).
        ENABLE is sent again every ENABLE_RESEND_S until one does (the frame or its answer
        lost); an enabled driver ignores it, a refusing one refuses again."""
        end = time.monotonic() + ARM_CONFIRM_S
        last: fp.Status | None = None
        resend = 0.0
        while True:
            now = time.monotonic()
            remaining = end - now
            if remaining <= 0:
                break
            if now >= resend:
                self.link.send(fp.Control(request=fp.ControlRequest.ENABLE))
                resend = now + ENABLE_RESEND_S
            msg = self.link.recv(min(remaining, max(resend - now, 0.0)))
            if msg is None:
                continue
            self._absorb(msg)
            if isinstance(msg, fp.Status):
                last = msg
                if msg.state == fp.DriverState.ENABLED:
                    return None
                # FAULT is not taken as the answer at once: a STATUS sent before the driver
                # saw our ENABLE (its answer to the reset just before, a heartbeat) can
                # arrive after it on a loaded machine; a refusing driver refuses every resend
            if self.driver.reintroduce:
                return f"the driver rebooted ({self.driver.reintroduce}); it is introduced again before arming"
        if last is None:
            return f"the driver did not answer ENABLE within {ARM_CONFIRM_S:g} s"
        why = f"the driver reports {last.state.name}, not ENABLED"
        names = fault_names(last.faults)
        if names:
            why += f" with {', '.join(names)} latched"
        if not last.handshake_ok:
            why += " and says it has had no HELLO since it started (rebooted?)"
            self._driver_rebooted("it ignored ENABLE: no HELLO since it started")
        return why

    def start(self) -> None:
        """From ARMED: wait for the catch window, then balance."""
        check_command("start", self.mode, None)
        self.catching_since_k = self.k
        self.catching_since_deadline = self.deadlines
        self.decision.swing_retries = 0  # a fall from this catch trips
        self._enter(Mode.CATCHING, "catching")

    def swingup(self) -> None:
        """From ARMED with the pendulum hanging nearly still: the swing-up law swings it up
        and the law catches it (SWINGING, then RUNNING), within ``swingup.budget_s``."""
        check_command("swingup", self.mode, None)
        sp = self.swing
        if sp is None:
            raise CommandRefused("swingup refused: this rig config names no swing-up (set [swingup] gains = "
                                 "\"tuned\" or a file from rtctl tune --swingup)")
        if not self.estimator.have:
            raise CommandRefused("swingup refused: no estimate yet (no SENSOR since arming); try again in a moment")
        why = not_hanging(float(self.xctl[self.ith]), float(self.xctl[self.n + self.ith]), self.cfg)
        if why is not None:
            raise CommandRefused(f"swingup refused: {why}")
        self.swinging_since_k = self.k
        self.swinging_since_deadline = self.deadlines
        self.decision.swing_retries = sp.retries
        theta, rate = float(self.xctl[self.ith]), float(self.xctl[self.n + self.ith])
        channel = self.rig.actuated
        actuated = float(self.xctl[channel.coordinate])
        outside = (sp.track.outside_start(theta, rate, actuated, channel.name, self.rig.travel_limit)
                   if sp.track is not None else None)
        why_not = sp.no_track or outside or ""
        law = (f"tracking the {sp.track.horizon_s:.2f} s plan"
               if self.decision.start_swing(self.deadlines, theta, track=outside is None, actuated=actuated)
               else "on the energy law" + (f" ({why_not})" if why_not else ""))
        band = (f", the angle {sp.band.lead_s:.2f} s ahead within {sp.band.band_rad:.2f} rad"
                if math.isfinite(sp.band.band_rad) else "")
        self._enter(Mode.SWINGING, f"swinging up {law} (|F| <= {sp.force_limit:g} {self.rig.input_unit}, "
                                   f"caught within {sp.first_handover_rad:.2f} rad of upright{band}, "
                                   f"{sp.budget_s:g} s budget)")

    @property
    def swing_elapsed_s(self) -> float:
        """Seconds of deadlines since the swingup command (skipped ones too)."""
        return (self.deadlines - self.swinging_since_deadline) * self.cfg.dt

    def stop(self) -> None:
        """Force 0, driver disabled: allowed in every mode (it only ever makes the rig safer)."""
        if not self.link_dead:
            self._safe_stop()
        if self.mode != Mode.FAULT:
            self._enter(Mode.STOPPED, "stopped")
        else:
            self.on_event("stopped: force 0 and the driver disabled; the FAULT stays latched (reset clears it)")

    def estop(self) -> None:
        self.link.send(fp.EStop(reason=fp.EstopReason.OPERATOR))
        self._trip("e-stop from the operator")

    def reset(self) -> None:
        """Clear a latched fault (the driver's too, if its cause is gone): FAULT only."""
        check_command("reset", self.mode, None)
        self.link.send(fp.Control(request=fp.ControlRequest.RESET_FAULT))
        self.supervisor.reset()
        self.driver.fault_cycles.clear()
        self._enter(Mode.IDLE, "reset")

    def trip_now(self, reason: str) -> Fault:
        """Trip from outside a cycle (a helper of the daemon failed while the loop idled)."""
        return self._trip(reason)

    def _safe_stop(self) -> None:
        """A zero COMMAND, then the driver disabled."""
        self.link.send(fp.Command(cycle=fp.wire_cycle(self.k), force=0.0))
        self.link.send(fp.Control(request=fp.ControlRequest.DISABLE))

    def _trip(self, reason: str) -> Fault:
        fault = self.supervisor.trip(reason, self.k)
        if self.mode != Mode.FAULT:
            old, self.mode = self.mode, Mode.FAULT  # at once: nothing below may drive the motor
            try:
                self._safe_stop()
            except LinkLost:
                pass  # nothing reaches the driver any more: its watchdog stops the motor
            self.on_mode(old, Mode.FAULT, f"FAULT at cycle {fault.cycle}: {fault.reason}")
        return fault

    def link_lost(self, exc: LinkLost) -> None:
        """The driver's link failed: a trip with its reason (the driver's watchdog stops the
        motor, since no COMMAND reaches it any more)."""
        self.link_dead = True
        self._trip(f"driver link lost: {exc}")

    @property
    def cycling(self) -> bool:
        return self.mode in _CYCLING

    # -- one cycle --------------------------------------------------------------------------
    def cycle(self, deadline_ns: int, wake_ns: int, period_ns: int) -> tuple[bool, int]:
        """One control cycle (the loop has already waited for ``deadline_ns``): SYNC, read ->
        decide -> write, the checks, one telemetry row.

        Returns (overran, deadlines to skip): it overran when it ended after the
        next deadline; with the ``skip`` policy the missed deadlines are skipped."""
        k, k_wire = self.k, fp.wire_cycle(self.k)
        self.link.send_sync(k_wire)
        sync_ns = monotonic_ns()
        self._prepare_decision(k, k_wire)  # while the SENSOR is on its way
        code, got_ns, command_ns = self._read_decide_write(sync_ns + self._sensor_wait_ns)
        measured = self._account_sensors(k, got_ns)
        self._after_decision(k, code)
        force, command_ns = self._write_held_back(k, k_wire, code, command_ns)
        end_ns = monotonic_ns()
        next_deadline = deadline_ns + period_ns
        overran = end_ns > next_deadline and not self.lockstep
        skip = 0
        if overran and self.cfg.loop.overrun_policy == "skip":
            skip = int((end_ns - next_deadline) // period_ns) + 1
        self._record(k, (deadline_ns, wake_ns, sync_ns, got_ns, command_ns, end_ns), measured, force, overran, skip)
        self.counters.cycles += 1
        self.k += 1
        self.deadlines += 1 + skip
        return overran, skip

    def _read_decide_write(self, until_ns: int) -> tuple[int, int, float]:
        """Read -> decide -> write until a SENSOR decides the cycle or ``until_ns``, then on
        what there is (:func:`read_until_decided`). Returns the decision's code, when the
        deciding SENSOR was read (or now) and when its COMMAND was written (NaN: not yet)."""
        decision = self.decision
        # a SENSOR as fresh as the loop waits for folded in an earlier cycle: decide now
        if not decision.fresh() and read_until_decided(self.link, decision, until_ns, self._absorb):
            if decision.sent_frame:
                self.counters.decided_on_read += 1
                return decision.code, decision.read_ns, monotonic_ns()
            return decision.code, monotonic_ns(), math.nan
        return decision.decide_now(), monotonic_ns(), math.nan

    def _write_held_back(self, k: int, k_wire: int, code: int, command_ns: float) -> tuple[float, float]:
        """The COMMAND not written on the read: zero after a trip (the safe stop has sent
        it), else the decision's force, sent now if the decision said SEND. Returns the
        force recorded and when the COMMAND went out."""
        force = self.decision.io[FORCE]
        if self.supervisor.fault is not None and self.mode != _FAULT:
            self._trip(self.supervisor.fault.reason)
            self.estimator.record_force(k, 0.0)
            return 0.0, command_ns
        if code == SEND and self.mode != _FAULT and self.mode != _CHECKING and math.isnan(command_ns):
            self.link.send_command(k_wire, force)
            command_ns = monotonic_ns()
        return force, command_ns

    def _prepare_decision(self, k: int, k_wire: int) -> None:
        """The decision's inputs for cycle ``k``, the reference included (peeked; it moves
        only if the law runs). The reference's clock is the cycle count since the catch
        (k dt): the same on a lockstep bench as on the rig. The decision builds its
        COMMAND on the read (for the loop to write at once) only when no Python-side
        check can stop this cycle first (a latched fault, a full telemetry ring)."""
        mode = self.mode
        t_run = (k - self.run_start_k) * self.cfg.dt
        self.decision.prepare(mode, k, k_wire, mode in _ENGAGED and k - self.armed_k > 50,
                              self.reference.peek(t_run) if mode == _RUNNING else 0.0,
                              self.reference.peek(0.0) if mode in _AWAITING_CATCH else 0.0,
                              self.supervisor.fault is None and not self.ring.overflowed and mode != _CHECKING,
                              self.deadlines)

    def _account_sensors(self, k: int, got_ns: int) -> bool:
        """This cycle's SENSORs in the counters, the driver view and the supervisor's
        missing-SENSOR count; whether one was folded in."""
        io = self.decision.io
        measured = io[FOLDED] > 0.0
        # the longest time without a SENSOR, the one still open included (a run the
        # missing SENSORs tripped never hears the one that would close it)
        if self._last_sensor_ns and got_ns - self._last_sensor_ns > self.stalls.sensor_gap_ns and not self.lockstep:
            self.stalls.sensor_gap_ns, self.stalls.sensor_gap_cycle = got_ns - self._last_sensor_ns, k
        if measured:
            self.driver.sensor_state = int(io[LAST_STATE])
            self.driver.sensor_heard_ns = got_ns
            self._last_sensor_ns = got_ns
        else:
            self.counters.sensors_missing += 1
        self.counters.sensors_late += int(io[LATE])
        self.counters.sensors_stale += int(io[STALE])
        self.supervisor.sensor(measured, k)  # before the decision's checks: its reason comes first
        return measured

    def _after_decision(self, k: int, code: int) -> None:
        """What the decision reported, in Python: the catch, the reference's commit, the
        catch timeout, the decision's trip worded, and the telemetry checks."""
        io, x = self.decision.io, self.xctl
        if io[CAUGHT] != 0.0:
            self.run_start_k = k
            swung = self.mode == _SWINGING
            text = f"caught at cycle {k}: {self.rig.unactuated.name} = {x[self.ith]:+.4f} rad"
            if swung:
                turns = int(io[TURNS])
                text += (f" from the swing, {self.swing_elapsed_s:.2f} s after swingup"
                         + (f" (the angle counted from upright again: {turns:+d} turn{'s' if abs(turns) != 1 else ''})"
                            if turns else ""))
            self._swing_holds_at = k + self.swing_hold_cycles if swung else None
            self._enter(_RUNNING, text)
        elif io[DROPPED] != 0.0:
            self._swing_holds_at = None
            self._enter(_SWINGING, f"the catch failed at cycle {k} ({self.rig.unactuated.name} = "
                                   f"{x[self.ith]:+.3f} rad): swinging again, {self.decision.swing_retries} "
                                   f"more failure{'s' if self.decision.swing_retries != 1 else ''} allowed")
        if self.mode == _RUNNING:
            self.reference.commit(self.buf[self.o_ref])  # the law ran with it
            if self._swing_holds_at is not None and k >= self._swing_holds_at:
                self._swing_holds_at = None
                self.decision.swing_retries = 0
                self.on_event(f"the catch from the swing held {SWING_HOLD_S:g} s: balancing (a fall now trips)")
        elif self.mode == _CATCHING and self.deadlines - self.catching_since_deadline > self.catch_timeout_cycles:
            self.supervisor.trip(f"not caught within {self.cfg.safety.catch_timeout_s:g} s of start", k)
        elif self.mode == _SWINGING and self.deadlines - self.swinging_since_deadline > self.swing_budget_cycles:
            self.supervisor.trip(f"not swung up and caught within {self.cfg.swingup.budget_s:g} s of swingup "
                                 f"(swingup.budget_s)", k)
        if code == TRIPPED:
            self.supervisor.decision_trip(int(io[TRIP]), k, x=x[self.ix], theta=x[self.ith],
                                          kernel_status=int(io[KERNEL_STATUS]), driver_state=int(io[LAST_STATE]),
                                          driver_faults=self.driver.faults, theta_rate=float(io[SWING_RATE]),
                                          swing_bounds=(self.swing.rate_limit, self.swing.angle_limit)
                                          if self.swing is not None else (math.nan, math.nan))
        if self.ring.overflowed:
            self.supervisor.trip("telemetry writer a full ring behind: stopping rather than losing rows", k)
        if self.helper_failure is not None:
            self.supervisor.trip(self.helper_failure, k)

    def _record(self, k: int, times_ns: tuple, measured: bool, force: float, overran: bool, skip: int) -> None:
        """Cycle ``k``'s telemetry row: its times (deadline, wake, SYNC, SENSOR, COMMAND,
        end), the SENSOR's counts, what the law saw and did, and the cycle's flags."""
        deadline_ns, wake_ns, sync_ns, got_ns, command_ns, end_ns = times_ns
        io, buf, x = self.decision.io, self.buf, self.xctl
        row = self.ring.row()
        c = self.col
        row[c["cycle"]] = k
        row[c["deadline_ns"]] = deadline_ns - self.t0_ns
        row[c["wake_ns"]] = wake_ns - self.t0_ns
        row[c["lateness_us"]] = (wake_ns - deadline_ns) * 1e-3 if not self.lockstep else math.nan
        row[c["sensor_latency_us"]] = (got_ns - sync_ns) * 1e-3 if measured else math.nan
        row[c["sync_to_command_us"]] = (command_ns - sync_ns) * 1e-3
        row[c["cycle_us"]] = (end_ns - wake_ns) * 1e-3
        if measured:
            row[c["cart_counts"]] = io[LAST_CART]
            row[c["pend_counts"]] = io[LAST_PEND]
            row[c["driver_time_us"]] = io[LAST_TIME]
        else:
            row[c["cart_counts"]] = row[c["pend_counts"]] = row[c["driver_time_us"]] = math.nan
        valid = io[HAVE] != 0.0 and self.mode != _FAULT
        # what the law saw (NaN when there is no valid estimate: never an extrapolation past a trip)
        row[self.col_est:self.col_est + 2 * self.n] = x if valid else math.nan
        row[self.col_diff:self.col_diff + 2 * self.n] = self.xdiff if valid else math.nan
        n2 = self.plant.n2
        row[c["z1_0"]:c["z1_0"] + n2] = buf[self.o_z1:self.o_z1 + n2]
        row[c["z2_0"]:c["z2_0"] + n2] = buf[self.o_z2:self.o_z2 + n2]
        row[c["chi_0"]:c["chi_0"] + n2] = buf[self.o_chi:self.o_chi + n2]
        row[c["u_0"]:c["u_0"] + n2] = buf[self.o_u:self.o_u + n2]
        row[c["force_raw"]] = buf[self.o_raw] if self.mode == _RUNNING else 0.0
        row[c["force_cmd"]] = force
        row[c["ref"]] = buf[self.o_ref]
        row[c["mode"]] = int(self.mode)
        row[c["kernel_status"]] = int(io[KERNEL_STATUS])
        row[c["sensor_ok"]] = 1.0 if measured else 0.0
        row[c["sensor_age"]] = io[AGE] if valid else math.nan
        row[c["sensors_late"]] = io[LATE]
        row[c["sensors_stale"]] = io[STALE]
        row[c["malformed_frames"]] = self.link.stats.malformed
        row[c["overrun"]] = 1.0 if overran else 0.0
        row[c["skipped"]] = skip
        self.ring.commit()

    # -- the loop ------------------------------------------------------------------------------
    def run(self, *, duration_s: float | None = None, should_stop: Callable[[], bool] = lambda: False,
            handle_commands: Callable[[], None] | None = None,
            after_cycle: Callable[[], None] | None = None) -> None:
        """Cycle until ``should_stop()``, the duration (of wall time; of cycles x dt in
        lockstep pacing), or the loop leaves cycling. ``after_cycle`` runs after each
        cycle's telemetry row, outside the SYNC -> COMMAND window."""
        cfg = self.cfg
        period_ns = int(round(1e9 / cfg.loop.rate_hz))
        spin_ns = int(cfg.loop.spin_us * 1000)
        rehearse = self.decision.rehearse if cfg.loop.rehearse else None
        if self.lockstep:
            wait = None  # a lockstep bench: the rig's time is the cycle count, the next cycle starts at once
        elif cfg.loop.wake == "spin":
            wait = lambda d: spin_until_ns(d, spin_ns, rehearse)  # noqa: E731
        else:
            wait = sleep_until_ns
        self.t0_ns = monotonic_ns() + period_ns
        self.on_clock_start(self.k, time.time_ns() + period_ns)
        self.slot = 0
        cycles = None if duration_s is None else int(round(duration_s * cfg.loop.rate_hz))
        end_ns = None if duration_s is None else self.t0_ns + int(duration_s * 1e9)
        first_k = self.k
        stalls = self.stalls
        last_wake = 0  # the previous cycle's wake-up: the loop's stall is the longest gap beyond a period
        while self.cycling and not should_stop():
            deadline = self.t0_ns + self.slot * period_ns
            if self.lockstep:
                if cycles is not None and self.k - first_k >= cycles:
                    break
            elif end_ns is not None and deadline >= end_ns:
                break
            if wait is not None:
                wait(deadline)
            wake = monotonic_ns()
            if wait is not None and last_wake and wake - last_wake - period_ns > stalls.loop_ns:
                stalls.loop_ns, stalls.loop_cycle = wake - last_wake - period_ns, self.k
            last_wake = wake
            if handle_commands is not None:
                handle_commands()
                if not self.cycling:
                    break
            try:
                overran, skip = self.cycle(deadline, wake, period_ns)
            except LinkLost as exc:
                self.link_lost(exc)
                return
            self.slot += 1 + skip
            self.counters.overruns += overran
            self.counters.skipped_deadlines += skip
            fault = self.supervisor.overrun(overran, self.k)
            if fault is not None and self.mode != Mode.FAULT:
                self._trip(fault.reason)
            if after_cycle is not None:
                after_cycle()
