"""The I/O figures: the peer in another process, the raw ping-pong of pre-encoded frames and
the real control loop, in alternating blocks over the same link."""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

import firmware_protocol as fp

from ..config import RigConfig
from ..runtime.realtime import GcGuard, monotonic_ns, sleep_until_ns, spin_until_ns


MULTICAST_GROUP, MULTICAST_PORT = "239.74.163.9", 43119  # not the HIL's: a profile never hears a rig
TARGETS = ("minimal", "hil")


class Peer:
    """The other end of the wire, in its own process: the minimal responder, or the HIL rig
    (``python -m hil``, the whole simulated rig), on a pty or on udp_multicast.

    ``link`` is the ``[transport]`` table the loop connects with."""

    def __init__(self, target: str, transport: str, plant: str, workdir: Path) -> None:
        if target not in TARGETS:
            raise ValueError(f"target {target!r} is not one of {', '.join(TARGETS)}")
        self.target, self.transport, self.plant, self.workdir = target, transport, plant, workdir
        self.link: dict[str, Any] = {}

    def __enter__(self) -> "Peer":
        udp = self.transport == "udp_multicast"
        if udp:
            self.link = {"kind": "can", "interface": "udp_multicast", "channel": MULTICAST_GROUP, "port": MULTICAST_PORT}
        if self.target == "minimal":
            args = ["--udp-multicast", MULTICAST_GROUP, str(MULTICAST_PORT)] if udp else []
            self.proc = subprocess.Popen([sys.executable, "-m", "rtctl.responder", *args], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, text=True)
            where = self.proc.stdout.readline().strip()
            if not udp:
                self.link = {"kind": "serial", "interface": "serial", "device": where}
            return self
        self.proc = self._start_hil(udp)
        return self

    def keep_off(self, cpus: tuple[int, ...]) -> None:
        """Keep the peer off the loop's CPUs, as a real driver is off the rig PC: otherwise its
        wake-ups queue behind the SCHED_FIFO loop on the same CPU (seen as +20 us per reply)."""
        others = set(range(os.cpu_count() or 1)) - set(cpus)
        if others:
            os.sched_setaffinity(self.proc.pid, others)

    def _start_hil(self, udp: bool) -> subprocess.Popen:
        # The rig at rest at its equilibrium: with force 0 (the loop stays ARMED) nothing moves.
        transport = (f'kind = "can"\ninterface = "udp_multicast"\nchannel = "{MULTICAST_GROUP}"\n'
                     f"port = {MULTICAST_PORT}\n") if udp else 'kind = "serial"\n'
        config = self.workdir / "hil-profile.toml"
        config.write_text(f'[rig]\nplant = "{self.plant}"\n\n[transport]\n{transport}')
        ready = self.workdir / "hil-profile-ready.json"
        proc = subprocess.Popen([sys.executable, "-m", "hil", "-c", str(config), "--ready-file", str(ready),
                                 "--quiet", "--idle-exit", "30"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True)
        end = time.monotonic() + 30.0
        while not ready.exists():
            if proc.poll() is not None:
                raise RuntimeError(f"the HIL rig exited with {proc.returncode}: {proc.stderr.read().strip()[-500:]}")
            if time.monotonic() > end:
                proc.kill()
                raise RuntimeError("the HIL rig did not come up within 30 s")
            time.sleep(0.02)
        import json

        info = json.loads(ready.read_text())
        if not udp:
            self.link = {"kind": "serial", "interface": "serial", "device": info["serial_path"]}
        return proc

    @property
    def description(self) -> str:
        wire = "python-can udp_multicast in a private network namespace" if self.transport == "udp_multicast" \
            else "serial over a pty"
        peer = "the HIL rig (python -m hil)" if self.target == "hil" else "the minimal responder"
        return f"{wire}, {peer} in another process"

    def __exit__(self, *exc: object) -> None:
        if self.target == "minimal":
            self.proc.stdin.close()
        else:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()


RAW_CYCLES = 256  # the raw ping-pong's SYNCs carry cycle k % RAW_CYCLES
WARMUP_CYCLES = 5  # left out at the start of every block, raw and loop alike (reported apart)


def _paced_round_trips(rate_hz: float, cycles: int, send: Callable[[int], None],
                       await_reply: Callable[[int, int], int | None],
                       wait: Callable[[int], None] = sleep_until_ns) -> np.ndarray:
    """Round trips (ns), one per period at absolute deadlines reached with ``wait`` (the
    loop's own wait, so both sides leave the CPU in the same state): ``send(k)``, then
    ``await_reply(k, end_ns)`` (the arrival time of the SENSOR for that SYNC, or None)
    until the next deadline. The clock starts when ``send`` returns, as the loop's does.
    A missing reply is -1: left out of the histogram and counted, as the loop leaves
    out a cycle whose SENSOR did not come."""
    out = np.zeros(cycles, dtype=np.int64)
    period = int(round(1e9 / rate_hz))
    t0 = monotonic_ns() + period
    for k in range(cycles):
        wait(t0 + k * period)
        send(k)
        sent = monotonic_ns()
        arrived = await_reply(k % RAW_CYCLES, sent + period)
        out[k] = -1 if arrived is None else arrived - sent
    return out


def _await_sensor(read: Callable[[float], Any],
                  sensor_for: Callable[[Any, int], bool]) -> Callable[[int, int], int | None]:
    """The raw ping-pong's wait for a reply: ``read(timeout_s)`` (a raw read of the wire, or
    None) until ``sensor_for(what_was_read, cycle)``; the time it was read, or None at the
    deadline. The clock stops when the read returns, before any decode."""
    def await_sensor(cycle: int, end: int) -> int | None:
        while (now := monotonic_ns()) < end:
            got = read((end - now) * 1e-9)
            if got is not None:
                arrived = monotonic_ns()
                if sensor_for(got, cycle):
                    return arrived
        return None

    return await_sensor


def raw_ping_pong_can(bus: Any, rate_hz: float, cycles: int,
                      wait: Callable[[int], None] = sleep_until_ns) -> np.ndarray:
    """Round trips (ns) of pre-built SYNC frames answered by SENSOR on the loop's own
    python-can bus: no codec, no loop. The SENSOR frame is decoded after the clock stops,
    to match its cycle (a late reply must not pass for the next)."""
    frames = [fp.encode_can(fp.Sync(cycle=k)) for k in range(RAW_CYCLES)]
    sensor_id = fp.encode_can(fp.Sensor(cycle=0, cart_counts=0, pend_counts=0, driver_time_us=0,
                                        state=fp.DriverState.IDLE, command_missed=False,
                                        watchdog_armed=False)).arbitration_id

    def sensor_for(frame: Any, cycle: int) -> bool:
        # our own SYNC comes back too, and a rig sends STATUS and POWER between
        if frame.arbitration_id != sensor_id:
            return False
        try:
            return fp.decode_can(frame)[1].cycle == cycle
        except fp.ProtocolError:
            return False

    return _paced_round_trips(rate_hz, cycles, lambda k: bus.send(frames[k % RAW_CYCLES]),
                              _await_sensor(lambda timeout_s: bus.recv(timeout=timeout_s), sensor_for), wait)


def raw_ping_pong_serial(fd: int, rate_hz: float, cycles: int,
                         wait: Callable[[int], None] = sleep_until_ns) -> np.ndarray:
    """Round trips (ns) of pre-encoded SYNC frames answered by SENSOR on the loop's own
    serial descriptor. The clock stops when the read that completed the SENSOR frame
    returns; the frames are decoded only after that (to match the cycle; a rig sends
    STATUS between)."""
    frames = [fp.encode_serial(fp.Sync(cycle=k)) for k in range(RAW_CYCLES)]
    decoder = fp.SerialStreamDecoder()

    def read(timeout_s: float) -> bytes | None:
        return os.read(fd, 256) if select.select([fd], [], [], timeout_s)[0] else None

    def sensor_for(data: bytes, cycle: int) -> bool:
        return any(isinstance(msg, fp.Sensor) and msg.cycle == cycle for _, msg in decoder.feed(data))

    return _paced_round_trips(rate_hz, cycles, lambda k: os.write(fd, frames[k % RAW_CYCLES]),
                              _await_sensor(read, sensor_for), wait)


def raw_ping_pong(link: Any, rate_hz: float, cycles: int,
                  wait: Callable[[int], None] = sleep_until_ns) -> np.ndarray:
    """The raw ping-pong on whichever wire ``link`` (a :class:`rtctl.runtime.link.DriverLink`) uses."""
    if hasattr(link, "bus"):
        return raw_ping_pong_can(link.bus, rate_hz, cycles, wait)
    return raw_ping_pong_serial(link.port.fileno(), rate_hz, cycles, wait)


def interleaved_io(cfg: RigConfig, duration_s: float, blocks: int = 4,
                   tick: Callable[[], None] | None = None) -> dict[str, Any]:
    """The raw ping-pong and the real control loop (started: the law runs once the
    pendulum is in the catch window, at once against a rig at rest upright), in
    alternating blocks over the same link, so both see the same background load. Both
    are paced by the loop's configured wait.

    The first ``WARMUP_CYCLES`` of every block, raw and loop alike, are returned apart
    (``*_warmup_ns``): they pay for the switch between the two (code and data gone cold,
    the driver enabling), which the daemon's steady state never does; at ~125 cycles a
    block they would be ~4% of the samples and set the p99.

    Between loop blocks the driver is disabled: a real driver's watchdog would trip
    while only SYNCs arrive. Against the HIL rig that lets the pendulum fall after the
    first loop block, so the law runs in that block only (``law_cycles`` says how many
    cycles ran it); the minimal responder holds the rig still and upright throughout."""
    from ..runtime.link import open_link
    from ..runtime.loop import ControlLoop, Mode

    rate = cfg.loop.rate_hz
    block_s = duration_s / (2 * blocks)
    spin_ns = int(cfg.loop.spin_us * 1000)
    wait = (lambda d: spin_until_ns(d, spin_ns)) if cfg.loop.wake == "spin" else sleep_until_ns
    loop = ControlLoop(cfg, open_link(cfg.transport, cfg.rig.node_id))
    raw: list[np.ndarray] = []
    loop_rows: list[tuple[int, int]] = []
    try:
        loop.handshake()
        for _ in range(blocks):
            raw.append(raw_ping_pong(loop.link, rate, max(50, int(block_s * rate)), wait))
            start = loop.ring.head
            loop.arm()
            loop.start()  # the law runs from the first cycle in the catch window (a rig at rest upright)
            with GcGuard(cfg.realtime.gc):
                loop.run(duration_s=block_s)
            loop.stop()
            loop_rows.append((start, loop.ring.head))
            if tick is not None:
                tick()
        c = loop.ring.index
        data = loop.ring.data

        def column(name: str, warmup: bool) -> np.ndarray:
            parts = [data[a:min(b, a + WARMUP_CYCLES)] if warmup else data[a + WARMUP_CYCLES:b] for a, b in loop_rows]
            return np.concatenate([p[:, c[name]] for p in parts]) * 1e3

        steady = [r[WARMUP_CYCLES:] for r in raw]
        return {"raw_ns": np.concatenate(steady),
                "raw_halves_ns": (np.concatenate(steady[0::2]), np.concatenate(steady[1::2] or [np.zeros(0)])),
                "raw_warmup_ns": np.concatenate([r[:WARMUP_CYCLES] for r in raw]),
                "sensor_ns": column("sensor_latency_us", False),
                "sync_to_command_ns": column("sync_to_command_us", False),
                "sync_to_command_warmup_ns": column("sync_to_command_us", True),
                "overruns": int(loop.counters.overruns), "missing": int(loop.counters.sensors_missing),
                "law_cycles": int(sum(np.count_nonzero(data[a + WARMUP_CYCLES:b, c["mode"]] == int(Mode.RUNNING))
                                      for a, b in loop_rows)),
                "decided_on_read": int(loop.counters.decided_on_read), "cycles": int(loop.counters.cycles)}
    finally:
        loop.link.close()
