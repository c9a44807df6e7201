"""A minimal driver responder: answers the host like the firmware would, with the
rig held still. For ``rtctl profile`` (I/O timing without a plant) and for tests
of the loop's own logic; the HIL rig (``hil/``) is the full simulated rig.

It answers HELLO with VERSION_REPORT, SYNC with SENSOR (the configured counts,
the driver clock, the state), follows CONTROL's enable/disable/reset and
ignores the rest. It never raises on a bad frame.
"""

from __future__ import annotations

import os
import select
import sys
import threading
import time
import tty

import firmware_protocol as fp
from firmware_protocol.dbc import PROTOCOL_VERSION


class MinimalResponder:
    """Driver side of a python-can bus (``bus``) or of a pty master (``fd``); ``serve()`` until ``stop()``."""

    def __init__(self, bus=None, node_id: int = 0, cart_counts: int = 0, pend_counts: int = 0,
                 fd: int | None = None, record_commands: bool = True) -> None:
        self.bus = bus
        self.fd = fd
        self.decoder = fp.SerialStreamDecoder()
        self.record_commands = record_commands
        self.node_id = node_id
        self.cart_counts = cart_counts
        self.pend_counts = pend_counts
        self.state = fp.DriverState.IDLE
        self.silent = False          # stop answering SYNC (to test the host's timeouts)
        self.syncs = 0
        self.commands: list[float] = []
        self._stop = threading.Event()
        self._t0 = time.monotonic_ns()

    def stop(self) -> None:
        self._stop.set()

    def _reply(self, msg: fp.Message) -> None:
        if self.fd is not None:
            os.write(self.fd, fp.encode_serial(msg, self.node_id))
        else:
            self.bus.send(fp.encode_can(msg, self.node_id))

    def handle(self, msg: fp.Message) -> None:
        if isinstance(msg, fp.Hello):
            self._reply(fp.VersionReport(protocol_major=PROTOCOL_VERSION[0], protocol_minor=PROTOCOL_VERSION[1],
                                         firmware_major=0, firmware_minor=0, firmware_patch=0))
        elif isinstance(msg, fp.Sync):
            self.syncs += 1
            if self.silent:
                return
            now_us = (time.monotonic_ns() - self._t0) // 1000
            self._reply(fp.Sensor(cycle=msg.cycle, cart_counts=self.cart_counts, pend_counts=self.pend_counts,
                                  driver_time_us=now_us % 4096, state=self.state, command_missed=False,
                                  watchdog_armed=self.state == fp.DriverState.ENABLED))
        elif isinstance(msg, fp.Control):
            if msg.request == fp.ControlRequest.ENABLE and self.state == fp.DriverState.IDLE:
                self.state = fp.DriverState.ENABLED
            elif msg.request == fp.ControlRequest.DISABLE and self.state == fp.DriverState.ENABLED:
                self.state = fp.DriverState.IDLE
            elif msg.request == fp.ControlRequest.RESET_FAULT:
                self.state = fp.DriverState.IDLE
        elif isinstance(msg, fp.EStop):
            self.state = fp.DriverState.FAULT
        elif isinstance(msg, fp.Command) and self.record_commands:
            self.commands.append(msg.force)

    def serve(self) -> None:
        if self.fd is not None:
            return self._serve_fd()
        while not self._stop.is_set():
            frame = self.bus.recv(timeout=0.05)
            if frame is None:
                continue
            try:
                node, msg = fp.decode_can(frame)
            except fp.ProtocolError:
                continue
            if node == self.node_id:
                self.handle(msg)

    def _serve_fd(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.fd], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self.fd, 4096)
            except OSError:  # the other side closed the pty
                return
            for node, msg in self.decoder.feed(data):
                if node == self.node_id:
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
