"""A minimal host on the rig's wire: python-can or pyserial plus firmware_protocol, nothing else.

Not the controller (that is ``rtctl``): a small client for tests, the bench's
SYNC generator and poking at a running rig by hand. It connects from the
rig's ready info (the ``--ready-file`` JSON): the pty slave path with pyserial
exactly as a controller opens /dev/ttyUSB0, or the python-can bus, joining
the rig's private network namespace first when it has one.

``python -m hil.probe --ready-file R --rate 1000 --seconds 10`` sends SYNC at
a fixed rate (absolute deadlines) and prints, as JSON, how many SENSORs came
back and the SYNC -> SENSOR latency.
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
import sys
import time
from pathlib import Path
from subprocess import Popen

import firmware_protocol as fp
from firmware_protocol.bus import MulticastOutsideNamespace, open_bus
from firmware_protocol.endpoint import BusEndpoint, Endpoint, FdEndpoint

from .strict_json import strict_dumps


class ProbeError(RuntimeError):
    """The rig did not answer as the protocol says it must."""


def wait_ready(path: str | Path, timeout_s: float = 60.0, process: Popen | None = None) -> dict:
    """Wait for a rig's ready file; raise if it does not appear or the process dies first."""
    path = Path(path)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            return json.loads(path.read_text())
        if process is not None and process.poll() is not None:
            err = process.stderr.read() if process.stderr else ""
            raise ProbeError(f"rig exited with {process.returncode} before it was ready: {err}")
        time.sleep(0.02)
    raise ProbeError(f"rig not ready within {timeout_s} s ({path} missing)")


class Probe:
    """Host side of one rig: send messages, receive the driver's, run SYNC/COMMAND cycles."""

    def __init__(self, info: dict, baudrate: int = 1_000_000) -> None:
        self.info = info
        self.node_id = int(info["node_id"])
        self.seen: collections.deque[fp.Message] = collections.deque(maxlen=100_000)
        if info["transport"] == "serial":
            import serial

            self.port = serial.Serial(info["serial_path"], baudrate=baudrate, timeout=0)  # O_NONBLOCK
            self.port.reset_input_buffer()  # heartbeats queued before we opened the port
            self.bus = None
            serial_end = FdEndpoint(self.port.fileno(), self.node_id, fp.DRIVER_MESSAGES)
            self.decoder = serial_end.decoder  # what the stream decoder counted (CRC errors, rejects)
            self.endpoint: Endpoint = serial_end
        else:
            self.port = None
            self.bus = self._open_bus(info)
            self.endpoint = BusEndpoint(self.bus, self.node_id, fp.DRIVER_MESSAGES)

    @staticmethod
    def _open_bus(info: dict):
        from firmware_protocol.netns import joined

        def open_here():
            # The guard runs in whatever namespace we joined: never multicast on one with a
            # real interface (the lab network).
            try:
                return open_bus(info["interface"], info["channel"], port=info.get("port"),
                                hint=f"this one has other interfaces (netns_pid {info.get('netns_pid')})")
            except MulticastOutsideNamespace as exc:
                raise ProbeError(str(exc)) from None

        if info.get("netns_pid"):
            with joined(int(info["netns_pid"])):
                return open_here()
        return open_here()

    # -- wire ---------------------------------------------------------------------------
    def send(self, msg: fp.Message) -> None:
        self.endpoint.send(msg)

    def recv(self, timeout_s: float, kind: type | tuple[type, ...] | None = None) -> fp.Message | None:
        """The next driver message (of ``kind``, if given) within ``timeout_s``; others go to :attr:`seen`."""
        deadline = time.monotonic() + timeout_s
        while (msg := self.endpoint.recv(max(deadline - time.monotonic(), 0.0))) is not None:
            self.seen.append(msg)
            if kind is None or isinstance(msg, kind):
                return msg
        return None

    def expect(self, kind: type, timeout_s: float = 2.0, where=lambda msg: True) -> fp.Message:
        """The next message of ``kind`` satisfying ``where``; ProbeError if none comes in time."""
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.recv(max(deadline - time.monotonic(), 0.0), kind)
            if msg is None:
                raise ProbeError(f"no {kind.__name__} within {timeout_s} s")
            if where(msg):
                return msg

    # -- protocol steps -----------------------------------------------------------------
    def handshake(self, timeout_s: float = 2.0) -> fp.VersionReport:
        self.send(fp.host_hello())
        return self.expect(fp.VersionReport, timeout_s)

    def control(self, request: fp.ControlRequest, timeout_s: float = 2.0) -> fp.Status:
        """Send CONTROL and return the STATUS that answers it.

        A periodic STATUS sent just before the request was handled can arrive first,
        so the newest STATUS of a short quiet window after the first one is returned
        (the answer to a state change follows at once; heartbeats are 100 ms apart)."""
        self.send(fp.Control(request))
        status = self.expect(fp.Status, timeout_s)
        while (later := self.recv(0.03, fp.Status)) is not None:
            status = later
        return status

    def enable(self, timeout_s: float = 2.0) -> fp.Status:
        """HELLO, then ENABLE; returns the ENABLED STATUS (ProbeError otherwise)."""
        self.handshake(timeout_s)
        status = self.control(fp.ControlRequest.ENABLE, timeout_s)
        if status.state is not fp.DriverState.ENABLED:
            raise ProbeError(f"ENABLE refused: {status}")
        return status

    def cycle(self, k: int, force: float | None = None, timeout_s: float = 0.5) -> tuple[fp.Sensor | None, int]:
        """SYNC(k) -> SENSOR(k) [-> COMMAND(k, force)]; returns (sensor or None, latency ns)."""
        cycle = fp.wire_cycle(k)
        start = time.perf_counter_ns()
        self.send(fp.Sync(cycle))
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.recv(max(deadline - time.monotonic(), 0.0), fp.Sensor)
            if msg is None:
                return None, 0
            if msg.cycle == cycle:
                latency = time.perf_counter_ns() - start
                if force is not None:
                    self.send(fp.Command(cycle, force))
                return msg, latency

    def close(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
        else:
            self.port.close()

    def __enter__(self) -> "Probe":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_sync_generator(info: dict, rate_hz: float, seconds: float, force: float | None = None,
                       reply_timeout_s: float | None = None) -> dict:
    """Send SYNC (and COMMAND if ``force`` is given, after ENABLE) at ``rate_hz``; latency figures."""
    period_ns = int(1e9 / rate_hz)
    timeout = reply_timeout_s if reply_timeout_s is not None else 0.8 * period_ns / 1e9
    latencies: list[int] = []
    with Probe(info) as probe:
        if force is not None:
            probe.enable()
        cycles = int(seconds * rate_hz)
        start = time.monotonic_ns()
        lost = 0
        for k in range(cycles):
            deadline = start + k * period_ns
            delay = deadline - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / 1e9)
            sensor, latency = probe.cycle(k, force, timeout)
            if sensor is None:
                lost += 1
            else:
                latencies.append(latency)
        wall = (time.monotonic_ns() - start) / 1e9
    result = {"cycles": cycles, "received": len(latencies), "lost": lost, "wall_s": wall, "rate_hz": rate_hz}
    if len(latencies) >= 100:
        ordered = sorted(latencies)
        result["latency_median_us"] = statistics.median(ordered) / 1e3
        result["latency_p99_us"] = ordered[int(0.99 * (len(ordered) - 1))] / 1e3
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.probe",
                                     description="Send SYNC to a running rig at a fixed rate; print JSON figures.")
    parser.add_argument("--ready-file", required=True, help="the rig's --ready-file")
    parser.add_argument("--rate", type=float, default=1000.0, help="SYNC rate, Hz")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--force", type=float, help="also ENABLE and answer every SENSOR with COMMAND(force)")
    parser.add_argument("--out", help="write the JSON here instead of stdout")
    args = parser.parse_args(argv)
    result = run_sync_generator(wait_ready(args.ready_file), args.rate, args.seconds, args.force)
    text = strict_dumps(result, indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
