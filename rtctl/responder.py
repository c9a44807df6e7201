"""A minimal driver responder: answers the host like the firmware would, with the
rig held still. For ``rtctl profile`` (I/O timing without a plant) and for tests
of the loop's own logic; the HIL rig (``hil/``) is the full simulated rig.

It answers HELLO with VERSION_REPORT and ENCODER_REPORT (the resolution given to it),
SYNC with SENSOR (the configured counts, the driver clock, the state), SET_WATCHDOG and
SET_LIMITS with the config in effect, CONTROL and ESTOP with STATUS; it follows
enable (only after a good HELLO, as the firmware), disable, reset and e-stop, and
ignores the rest. :meth:`MinimalResponder.reboot` does what the HIL's reboot does.
It never raises on a bad frame.
"""

from __future__ import annotations

import os
import sys
import threading
import time
import tty

import firmware_protocol as fp
from firmware_protocol.dbc import PROTOCOL_VERSION
from firmware_protocol.driver_rules import BOOT_LIMITS_CONFIG, BOOT_WATCHDOG_CONFIG, limits_acceptable
from firmware_protocol.encoder_scales import DEFAULT_CART_COUNTS_PER_METRE, DEFAULT_PEND_COUNTS_PER_REV
from firmware_protocol.endpoint import BusEndpoint, FdEndpoint


class MinimalResponder:
    """Driver side of a python-can bus (``bus``) or of a pty master (``fd``); ``serve()`` until ``stop()``.

    ``cart_counts_per_m`` / ``pend_counts_per_rev`` are what its ENCODER_REPORT says it
    counts (the rig config's defaults unless given)."""

    def __init__(self, bus=None, node_id: int = 0, cart_counts: int = 0, pend_counts: int = 0,
                 fd: int | None = None, record_commands: bool = True,
                 cart_counts_per_m: float = DEFAULT_CART_COUNTS_PER_METRE,
                 pend_counts_per_rev: int = DEFAULT_PEND_COUNTS_PER_REV) -> None:
        self.bus = bus
        self.fd = fd
        # the driver's end of the wire: the host's messages to this node
        self.endpoint = (FdEndpoint(fd, node_id, fp.HOST_MESSAGES) if fd is not None
                         else BusEndpoint(bus, node_id, fp.HOST_MESSAGES))
        self.record_commands = record_commands
        self.node_id = node_id
        self.cart_counts = cart_counts
        self.pend_counts = pend_counts
        self.encoders = fp.encoder_report(cart_counts_per_m, pend_counts_per_rev)
        self.silent = False          # stop answering SYNC (to test the host's timeouts)
        self.silent_hello = False    # stop answering HELLO (a driver still booting)
        self.syncs = 0
        self.reboots = 0
        self.commands: list[float] = []
        self._power_up()
        self._lock = threading.Lock()  # handle() runs in the serving thread, reboot() in the caller's
        self._stop = threading.Event()
        self._t0 = time.monotonic_ns()

    def _power_up(self) -> None:
        self.state = fp.DriverState.IDLE
        self.faults = fp.FaultFlags.NONE
        self.handshake_ok = False
        self.watchdog = BOOT_WATCHDOG_CONFIG
        self.limits = BOOT_LIMITS_CONFIG
        self.last_command_cycle = 0

    def stop(self) -> None:
        self._stop.set()

    def _reply(self, msg: fp.Message) -> None:
        self.endpoint.send(msg)

    def status(self) -> fp.Status:
        """The STATUS this driver sends now."""
        return fp.Status(state=self.state, watchdog_armed=self.state == fp.DriverState.ENABLED,
                         watchdog_action=self.watchdog.action, handshake_ok=self.handshake_ok, faults=self.faults,
                         last_command_cycle=self.last_command_cycle, applied_force=0.0, stale_commands=0)

    def _version_report(self) -> fp.VersionReport:
        return fp.VersionReport(protocol_major=PROTOCOL_VERSION[0], protocol_minor=PROTOCOL_VERSION[1],
                                firmware_major=0, firmware_minor=0, firmware_patch=0)

    def reboot(self, announce: bool = True) -> None:
        """The driver resets, as the HIL's ``faults.driver_reboot_at_s`` does: IDLE, faults
        cleared, handshake lost (ENABLE is ignored until a HELLO), boot watchdog config and
        limits, both counts 0 (an incremental encoder restarts where it is); then the boot
        announcements (VERSION_REPORT, ENCODER_REPORT, WATCHDOG_CONFIG, LIMITS_CONFIG,
        STATUS) unless ``announce`` is False (frames lost on the bus)."""
        with self._lock:
            self._power_up()
            self.cart_counts = self.pend_counts = 0
            self.reboots += 1
            if announce:
                for msg in (self._version_report(), self.encoders, self.watchdog, self.limits, self.status()):
                    self._reply(msg)

    def handle(self, msg: fp.Message) -> None:
        with self._lock:
            self._handle(msg)

    def _handle(self, msg: fp.Message) -> None:
        if isinstance(msg, fp.Sync):
            self.syncs += 1
            if self.silent:
                return
            now_us = (time.monotonic_ns() - self._t0) // 1000
            self._reply(fp.Sensor(cycle=msg.cycle, cart_counts=self.cart_counts, pend_counts=self.pend_counts,
                                  driver_time_us=now_us % 4096, state=self.state, command_missed=False,
                                  watchdog_armed=self.state == fp.DriverState.ENABLED))
        elif isinstance(msg, fp.Command):
            if self.state == fp.DriverState.ENABLED:
                self.last_command_cycle = msg.cycle
            if self.record_commands:
                self.commands.append(msg.force)
        elif isinstance(msg, fp.Hello):
            if self.silent_hello:
                return
            self.handshake_ok = fp.is_compatible(msg.protocol_major)
            self._reply(self._version_report())
            self._reply(self.encoders)  # ENCODER_REPORT follows every VERSION_REPORT
        elif isinstance(msg, fp.Control):
            if msg.request == fp.ControlRequest.ENABLE:
                if self.state == fp.DriverState.IDLE and self.handshake_ok:
                    self.state = fp.DriverState.ENABLED
            elif msg.request == fp.ControlRequest.DISABLE and self.state == fp.DriverState.ENABLED:
                self.state = fp.DriverState.IDLE
            elif msg.request == fp.ControlRequest.RESET_FAULT and self.state == fp.DriverState.FAULT:
                self.state, self.faults = fp.DriverState.IDLE, fp.FaultFlags.NONE  # every cause here is an event
            self._reply(self.status())
        elif isinstance(msg, fp.EStop):
            self.state, self.faults = fp.DriverState.FAULT, self.faults | fp.FaultFlags.ESTOP_COMMAND
            self._reply(self.status())
        elif isinstance(msg, fp.SetWatchdog):
            if self.state == fp.DriverState.IDLE:
                self.watchdog = fp.WatchdogConfig(msg.timeout_us, msg.action)
            self._reply(self.watchdog)
        elif isinstance(msg, fp.SetLimits):
            if self.state == fp.DriverState.IDLE and limits_acceptable(msg):
                self.limits = fp.LimitsConfig(msg.force_limit, msg.cart_min_counts, msg.cart_max_counts)
            self._reply(self.limits)

    def serve(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.endpoint.recv(0.05)
            except OSError:  # the other side closed the pty
                return
            if msg is not None:
                self.handle(msg)

    def start_thread(self) -> threading.Thread:
        thread = threading.Thread(target=self.serve, name="minimal-responder", daemon=True)
        thread.start()
        return thread


def main() -> None:
    """``python -m rtctl.responder [--udp-multicast GROUP PORT]``: serve on a new pty (prints
    its path) or on a udp_multicast bus (prints "ready"); runs until stdin closes."""
    if sys.argv[1:2] == ["--udp-multicast"]:
        from firmware_protocol.bus import MulticastOutsideNamespace, open_bus

        group, port = sys.argv[2], int(sys.argv[3])
        try:
            bus = open_bus("udp_multicast", group, port=port)
        except MulticastOutsideNamespace as exc:
            sys.exit(f"rtctl.responder: {exc}")
        responder = MinimalResponder(bus=bus, record_commands=False)
        print("ready", flush=True)
    else:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        print(os.ttyname(slave), flush=True)
        responder = MinimalResponder(fd=master, record_commands=False)
    responder.start_thread()
    sys.stdin.read()  # the parent closes our stdin to stop us
    responder.stop()


if __name__ == "__main__":
    main()
