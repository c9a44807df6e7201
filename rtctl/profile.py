"""``rtctl profile``: does this PC hold the loop rate? Kernel, wake-up and I/O figures,
each beside the baseline measured in the same run, and the context that explains them.

1. kernel: ns per cycle of the configured controller from the loop's own call
   site (the one compiled cycle decision: SENSOR frame -> estimate -> law ->
   checks -> COMMAND frame), and of the law alone from inside Numba (the floor);
2. loop: wake-up lateness at the rate without RT settings, and with the daemon's
   RT settings for both waits (``sleep``: clock_nanosleep; ``spin``: sleep until
   ``loop.spin_us`` before the deadline, then spin), with the CPU each costs;
3. I/O: SYNC sent -> SENSOR received -> COMMAND sent of the real control loop
   against a peer in another process (the minimal responder, or the HIL rig with
   ``target = "hil"``) over a pty or udp_multicast, and the raw ping-pong of
   pre-encoded frames over the same link, with the ratio (the first
   ``WARMUP_CYCLES`` of every block, raw and loop, are reported apart), and
   each baseline's noise floor: its even blocks against its odd ones;
4. cyclictest (Debian ``rt-tests``) at the same interval and scheduling class
   when it is on PATH, with the ratio of p99s;
5. context: page faults and context switches (getrusage), CPU steal time
   (/proc/stat: this VM stalls ~100 ms several times a minute, so a maximum
   without the steal beside it misleads), kernel version and preemption model,
   which RT settings were granted.

Each baseline runs in blocks alternating with what it is the baseline of
(cyclictest with the loop's wake-ups, the raw ping-pong with the loop), so a
burst of background load lands on both: on a shared 2-core VM, baselines
measured a few seconds apart gave ratios from 0.6x to 1.6x for the same code.

Histograms are HdrHistogram (``hdrhistogram``), exported as ``.hgrm``; the PNG is
an OSADL-style latency plot with a log count axis. Figures are printed, never
asserted.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import re
import resource
import select
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from hdrh.histogram import HdrHistogram

import firmware_protocol as fp

from .config import RigConfig, config_from_mapping
from .runtime.realtime import GcGuard, apply_realtime, monotonic_ns, restore_scheduler, sleep_until_ns, spin_until_ns

PERCENTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p99.9", 99.9))
MAX_NS = 10_000_000_000


def new_histogram() -> HdrHistogram:
    """Nanosecond values from 1 ns to 10 s, 3 significant digits."""
    return HdrHistogram(1, MAX_NS, 3)


def summarize(h: HdrHistogram, unit_ns: float = 1000.0) -> dict[str, float]:
    """p50/p90/p99/p99.9/max and count of a histogram of ns values, in ``unit_ns`` units (us)."""
    if h.get_total_count() == 0:
        return {"count": 0}
    out = {name: h.get_value_at_percentile(p) / unit_ns for name, p in PERCENTILES}
    out["max"] = h.get_max_value() / unit_ns
    out["count"] = h.get_total_count()
    return out


def ratio(measured: dict[str, float], baseline: dict[str, float], key: str = "p99") -> float | None:
    """measured[key] / baseline[key], or None when either is missing or the baseline is 0."""
    a, b = measured.get(key), baseline.get(key)
    if a is None or b is None or b <= 0:
        return None
    return a / b


def _finite(values: np.ndarray) -> np.ndarray:
    return values[np.isfinite(values)]


def spread(a: dict[str, float], b: dict[str, float], key: str = "p99") -> float | None:
    """How far apart two measurements of the same thing are: the larger ``key`` over the
    smaller (>= 1; None if either is missing or zero). For a baseline's own two halves
    (even and odd blocks) it is the noise floor of a ratio taken in the same run."""
    hi, lo = ratio(a, b, key), ratio(b, a, key)
    return None if hi is None or lo is None else max(hi, lo)


def histogram_of(values_ns: np.ndarray) -> HdrHistogram:
    h = new_histogram()
    for v in np.clip(np.asarray(values_ns, dtype=np.int64), 1, MAX_NS):
        h.record_value(int(v))
    return h


# -- 1. kernel ---------------------------------------------------------------------------------
def kernel_cost(cfg: RigConfig, calls: int = 50_000, repeats: int = 5) -> dict[str, float | str]:
    """ns per cycle of the loop's one compiled call (its cycle decision on one SENSOR frame
    while the law runs: decode, estimate, law, checks, COMMAND frame) from Python, as the
    loop calls it; and the kernel alone called from compiled code (the floor)."""
    from numba import njit

    from .runtime.decision_io import SEND
    from .controller.cycle_estimator import LAST_CYCLE
    from .runtime.link import OFFER_DECIDED
    from .runtime.loop import ControlLoop, Mode

    loop = ControlLoop(cfg, link=None)  # the loop's own decision and kernel; no cycle runs
    decision = loop.decision
    sensor = fp.encode_serial(fp.Sensor(cycle=7, cart_counts=0, pend_counts=6, driver_time_us=0,
                                        state=fp.DriverState.ENABLED, command_missed=False, watchdog_armed=True),
                              cfg.rig.node_id)
    decision.prepare(int(Mode.RUNNING), 7, 7, True, 0.0, 0.0)
    est = loop.estimator.state
    if not (decision.handle(sensor) == OFFER_DECIDED and decision.code == SEND):
        raise RuntimeError("the cycle decision did not take a plain SENSOR frame: the profile cannot time it")
    buf = loop.buf.copy()
    step = loop.kernel.module.step

    @njit(nogil=True)
    def floor_loop(b, n):  # the kernel called from compiled code: no Python call overhead
        s = 0
        for _ in range(n):
            s += step(b)
        return s

    floor_loop(buf, 10)
    handle = decision.handle
    py, jit = [], []
    for _ in range(repeats):
        t = time.perf_counter_ns()
        for _ in range(calls):
            est[LAST_CYCLE] = 6.0  # SENSOR(7) is new again: each call folds it and decides (~60 ns of this)
            handle(sensor)
        py.append((time.perf_counter_ns() - t) / calls)
        t = time.perf_counter_ns()
        floor_loop(buf, calls)
        jit.append((time.perf_counter_ns() - t) / calls)
    return {"loop_call_ns": float(np.median(py)), "njit_floor_ns": float(np.median(jit)),
            "plant": loop.plant.name, "controller": loop.controller_kind}


# -- 2. wake-up lateness -------------------------------------------------------------------------
def wakeup_lateness(rate_hz: float, duration_s: float,
                    spin_us: float | None = None) -> np.ndarray:
    """Lateness (ns) of each of ``duration_s x rate_hz`` wake-ups at absolute deadlines
    t0 + k dt: clock_nanosleep, or with ``spin_us`` the loop's sleep-then-spin
    (``loop.wake = "spin"``).

    A deadline already past at a wake-up is skipped, as cyclictest does (and the loop's
    ``overrun_policy = "skip"``): one stall is one late wake-up. Waking at every missed
    deadline instead would count a 10 ms host stall ten times at 1 kHz, against once in
    cyclictest's histogram, and that alone set the p99 of a ~1,300-sample block."""
    period = int(round(1e9 / rate_hz))
    n = max(1, int(duration_s * rate_hz))
    out = np.zeros(n, dtype=np.int64)
    deadline = monotonic_ns() + period
    spin_ns = None if spin_us is None else int(spin_us * 1000)
    for k in range(n):
        if spin_ns is None:
            sleep_until_ns(deadline)
        else:
            spin_until_ns(deadline, spin_ns)
        now = monotonic_ns()
        out[k] = now - deadline
        deadline += period
        while now > deadline:  # cyclictest: while (tsgreater(&now, &next)) next += interval
            deadline += period
    return out


# -- 3. I/O ---------------------------------------------------------------------------------------
MULTICAST_GROUP, MULTICAST_PORT = "239.74.163.9", 43119  # not the HIL's: a profile never hears a rig
TARGETS = ("minimal", "hil")


class _Peer:
    """The other end of the wire, in its own process: the minimal responder, or the HIL rig
    (``python -m hil``, the whole simulated rig), on a pty or on udp_multicast.

    ``link`` is the ``[transport]`` table the loop connects with."""

    def __init__(self, target: str, transport: str, plant: str, workdir: Path) -> None:
        if target not in TARGETS:
            raise ValueError(f"target {target!r} is not one of {', '.join(TARGETS)}")
        self.target, self.transport, self.plant, self.workdir = target, transport, plant, workdir
        self.link: dict[str, Any] = {}

    def __enter__(self) -> "_Peer":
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


def raw_ping_pong_can(bus: Any, rate_hz: float, cycles: int,
                      wait: Callable[[int], None] = sleep_until_ns) -> np.ndarray:
    """Round trips (ns) of pre-built SYNC frames answered by SENSOR on the loop's own
    python-can bus: no codec, no loop. The clock stops when the SENSOR frame is in hand;
    it is decoded after that, to match its cycle (a late reply must not pass for the next)."""
    frames = [fp.encode_can(fp.Sync(cycle=k)) for k in range(RAW_CYCLES)]
    sensor_id = fp.encode_can(fp.Sensor(cycle=0, cart_counts=0, pend_counts=0, driver_time_us=0,
                                        state=fp.DriverState.IDLE, command_missed=False,
                                        watchdog_armed=False)).arbitration_id

    def await_sensor(cycle: int, end: int) -> int | None:
        while monotonic_ns() < end:
            frame = bus.recv(timeout=max(end - monotonic_ns(), 0) * 1e-9)
            # our own SYNC comes back too, and a rig sends STATUS and POWER between
            if frame is not None and frame.arbitration_id == sensor_id:
                arrived = monotonic_ns()
                try:
                    if fp.decode_can(frame)[1].cycle == cycle:
                        return arrived
                except fp.ProtocolError:
                    pass
        return None

    return _paced_round_trips(rate_hz, cycles, lambda k: bus.send(frames[k % RAW_CYCLES]), await_sensor, wait)


def raw_ping_pong_serial(fd: int, rate_hz: float, cycles: int,
                         wait: Callable[[int], None] = sleep_until_ns) -> np.ndarray:
    """Round trips (ns) of pre-encoded SYNC frames answered by SENSOR on the loop's own
    serial descriptor. The clock stops when the read that completed the SENSOR frame
    returns; the frames are decoded only after that (to match the cycle; a rig sends
    STATUS between)."""
    frames = [fp.encode_serial(fp.Sync(cycle=k)) for k in range(RAW_CYCLES)]
    decoder = fp.SerialStreamDecoder()

    def await_sensor(cycle: int, end: int) -> int | None:
        while monotonic_ns() < end:
            r, _, _ = select.select([fd], [], [], max(end - monotonic_ns(), 0) * 1e-9)
            if r:
                data = os.read(fd, 256)
                arrived = monotonic_ns()
                if any(isinstance(msg, fp.Sensor) and msg.cycle == cycle for _, msg in decoder.feed(data)):
                    return arrived
        return None

    return _paced_round_trips(rate_hz, cycles, lambda k: os.write(fd, frames[k % RAW_CYCLES]), await_sensor, wait)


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
    from .runtime.link import open_link
    from .runtime.loop import ControlLoop, Mode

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


def enter_private_netns() -> None:
    """Move this process into a fresh network namespace with multicast on lo (root needed).

    The same recipe as ``hil.netns`` (MEASURED.md); rtctl may not import hil."""
    import ctypes

    if ctypes.CDLL(None, use_errno=True).unshare(0x40000000) != 0:  # CLONE_NEWNET
        raise PermissionError(f"unshare(CLONE_NEWNET): {os.strerror(ctypes.get_errno())} (root needed)")
    for cmd in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
        subprocess.run(cmd, check=True, capture_output=True)


# -- 4. cyclictest ---------------------------------------------------------------------------------
CYCLICTEST_MISSING = "apt-get install rt-tests (Debian/Ubuntu) puts cyclictest on PATH"


def run_cyclictest(rate_hz: float, duration_s: float, rt_priority: int) -> tuple[dict[str, Any], HdrHistogram | None]:
    """One cyclictest run at the same interval (and SCHED_FIFO priority, 0 = none): its
    description and its latency histogram (None when cyclictest is missing or failed)."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"available": False, "how": CYCLICTEST_MISSING}, None
    interval_us = int(round(1e6 / rate_hz))
    loops = max(1, int(duration_s * rate_hz))
    cmd = [exe, "-m", "-q", "-i", str(interval_us), "-l", str(loops), "-h", "20000", "-t", "1"]
    if rt_priority:
        cmd += ["-p", str(rt_priority)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 30).stdout
    except (subprocess.TimeoutExpired, OSError) as exc:
        return {"available": True, "error": str(exc)}, None
    h = new_histogram()
    for line in out.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)\s*$", line)
        if m:
            value_us, count = int(m.group(1)), int(m.group(2))
            if count:
                h.record_value(max(1, value_us * 1000), count)
    return {"available": True, "command": " ".join(cmd)}, h


# -- 5. context -----------------------------------------------------------------------------------------
def steal_ticks() -> int:
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) if len(fields) > 8 else 0
    except OSError:
        return 0


def preemption_model() -> str:
    version = platform.version()
    for model in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT"):
        if model in version:
            return model
    return "none (voluntary)"


# -- the whole profile ---------------------------------------------------------------------------------
# Rounds of alternating measurements: a baseline shares the background load of its subject.
BLOCKS = 8        # wake-up vs cyclictest (each cyclictest block is a process start)
IO_BLOCKS = 40    # raw ping-pong vs the loop: ~60 ms each at the default 10 s


class _Budget:
    """Wall time and CPU time spent in one kind of measurement, summed over its blocks."""

    def __init__(self) -> None:
        self.wall = self.cpu = 0.0

    def __enter__(self) -> "_Budget":
        self._w, self._c = time.monotonic(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall += time.monotonic() - self._w
        self.cpu += time.process_time() - self._c

    @property
    def cpu_percent(self) -> float | None:
        return None if self.wall <= 0 else 100.0 * self.cpu / self.wall


def _rt_settings(cfg: RigConfig) -> Any:
    """The daemon's RT settings, with the usual values where the config leaves one off."""
    return dataclasses.replace(cfg.realtime, sched_fifo_priority=cfg.realtime.sched_fifo_priority or 80,
                               timer_slack_ns=cfg.realtime.timer_slack_ns or 1,
                               mlockall=True, cpu_affinity=cfg.realtime.cpu_affinity or (os.cpu_count() - 1,),
                               cpu_dma_latency_us=max(cfg.realtime.cpu_dma_latency_us, 0))


def profile(cfg: RigConfig, *, rate_hz: float, duration_s: float, rt: bool, transport: str = "serial",
            target: str = "minimal", progress: Callable[[str, float], None] | None = None) -> dict[str, Any]:
    """Every figure of ``rtctl profile`` (see the module docstring); ``progress(what, fraction done)``.

    Time split: 10% wake-up without RT settings; 40% the loop's wake-up with RT settings
    (sleep, sleep-then-spin) alternating with cyclictest; 50% I/O, the raw ping-pong
    alternating with the control loop."""
    say = progress or (lambda what, done: None)
    tick_hz = os.sysconf("SC_CLK_TCK")
    ru0, steal0, t_start = resource.getrusage(resource.RUSAGE_SELF), steal_ticks(), time.monotonic()
    rt_cfg = _rt_settings(cfg)
    spin_us = cfg.loop.spin_us
    result: dict[str, Any] = {"rate_hz": rate_hz, "duration_s": duration_s, "wake": cfg.loop.wake,
                              "spin_us": spin_us, "rehearse": cfg.loop.rehearse}
    say("kernel", 0.0)
    result["kernel"] = kernel_cost(cfg)

    say("wake-up lateness without RT settings", 0.05)
    budgets = {name: _Budget() for name in ("plain", "sleep", "spin")}
    period_ns = 1e9 / rate_hz
    overruns = {name: 0 for name in budgets}

    def late(values_ns: np.ndarray, name: str) -> HdrHistogram:
        # a wake-up more than a period late is a deadline the loop would have missed
        overruns[name] += int(np.count_nonzero(values_ns > period_ns))
        return histogram_of(values_ns)

    with budgets["plain"]:
        plain = late(wakeup_lateness(rate_hz, 0.1 * duration_s), "plain")
    granted: dict[str, Any] = {}
    h_sleep, h_spin, h_cyc = new_histogram(), new_histogram(), new_histogram()
    h_cyc_halves = (new_histogram(), new_histogram())  # even and odd blocks: the baseline against itself
    cyclictest: dict[str, Any] = {}
    block_s = 0.4 * duration_s / (3 * BLOCKS) if rt else 0.4 * duration_s / (2 * BLOCKS)
    if rt:
        report = apply_realtime(rt_cfg)
        granted = {"granted": report.granted, "refused": report.refused}
    try:
        for b in range(BLOCKS):
            say("wake-up lateness with RT settings, and cyclictest" if rt else "cyclictest", 0.15 + 0.35 * b / BLOCKS)
            if rt:
                with GcGuard(rt_cfg.gc):
                    with budgets["sleep"]:
                        h_sleep.add(late(wakeup_lateness(rate_hz, block_s), "sleep"))
                    with budgets["spin"]:
                        h_spin.add(late(wakeup_lateness(rate_hz, block_s, spin_us=spin_us), "spin"))
            else:
                with budgets["plain"]:
                    plain.add(late(wakeup_lateness(rate_hz, block_s), "plain"))
            cyclictest, h = run_cyclictest(rate_hz, block_s, rt_cfg.sched_fifo_priority if rt else 0)
            if h is None:
                h_cyc = None
            elif h_cyc is not None:
                h_cyc.add(h)
                h_cyc_halves[b % 2].add(h)

        say("I/O: raw ping-pong and the control loop, alternating", 0.5)
        if transport == "udp_multicast":
            enter_private_netns()  # before any socket: the peer inherits the namespace
        with tempfile.TemporaryDirectory(prefix="rtctl-profile-") as tmp, \
                _Peer(target, transport, cfg.rig.plant, Path(tmp)) as peer:
            io_cfg = config_from_mapping({
                "rig": {"plant": cfg.rig.plant}, "controller": {"gains": cfg.controller.gains},
                "transport": peer.link,
                "loop": {"rate_hz": rate_hz, "max_missed_sensors": 1000, "overrun_bucket_capacity": 1e6,
                         "wake": cfg.loop.wake, "spin_us": spin_us, "rehearse": cfg.loop.rehearse},
                "realtime": {"gc": rt_cfg.gc},
                "telemetry": {"path": str(Path(tmp) / "telemetry"), "ring_rows": int(0.5 * duration_s * rate_hz) + 1024},
            })
            peer.keep_off(rt_cfg.cpu_affinity if rt else ())
            done = iter(range(1, IO_BLOCKS + 1))
            io = interleaved_io(io_cfg, 0.5 * duration_s, IO_BLOCKS,
                                tick=lambda: say("I/O", 0.5 + 0.5 * next(done) / IO_BLOCKS))
            io_description = peer.description
    finally:
        if rt:
            restore_scheduler()
    result["wakeup_lateness_us"] = {"without_rt": summarize(plain),
                                    "with_rt_sleep": summarize(h_sleep) if rt else None,
                                    "with_rt_spin": summarize(h_spin) if rt else None}
    result["wakeup_cpu_percent"] = {name: b.cpu_percent for name, b in budgets.items() if b.wall > 0}
    result["wakeup_overruns"] = {name: overruns[name] for name, b in budgets.items() if b.wall > 0}
    result["cyclictest"] = {**cyclictest, "lateness_us": summarize(h_cyc)} if h_cyc is not None else cyclictest
    raw_ns = io["raw_ns"]
    h_raw = histogram_of(raw_ns[raw_ns >= 0])
    h_loop = histogram_of(_finite(io["sync_to_command_ns"]))
    h_sensor = histogram_of(_finite(io["sensor_ns"]))
    result["io_us"] = {"transport": io_description, "target": target, "blocks": IO_BLOCKS,
                       "sync_to_command": summarize(h_loop), "sync_to_sensor": summarize(h_sensor),
                       "raw_ping_pong": summarize(h_raw), "raw_missing": int(np.count_nonzero(raw_ns < 0)),
                       "overruns": io["overruns"], "sensor_missing": io["missing"],
                       "law_cycles": io["law_cycles"], "decided_on_read": io["decided_on_read"],
                       "loop_cycles": io["cycles"],
                       "warmup_cycles_per_block": WARMUP_CYCLES,
                       "warmup": {"sync_to_command": summarize(histogram_of(_finite(io["sync_to_command_warmup_ns"]))),
                                  "raw_ping_pong": summarize(histogram_of(io["raw_warmup_ns"][io["raw_warmup_ns"] >= 0]))}}
    ru1, steal1 = resource.getrusage(resource.RUSAGE_SELF), steal_ticks()
    result["context"] = {
        "kernel": platform.release(), "preemption": preemption_model(), "python": platform.python_version(),
        "cpus": os.cpu_count(), "wall_s": time.monotonic() - t_start,
        "minor_page_faults": ru1.ru_minflt - ru0.ru_minflt, "major_page_faults": ru1.ru_majflt - ru0.ru_majflt,
        "voluntary_context_switches": ru1.ru_nvcsw - ru0.ru_nvcsw,
        "involuntary_context_switches": ru1.ru_nivcsw - ru0.ru_nivcsw,
        "steal_s": (steal1 - steal0) / tick_hz, "realtime": granted,
    }
    cyc = result["cyclictest"].get("lateness_us") or {}
    lateness = result["wakeup_lateness_us"]
    configured = lateness[f"with_rt_{cfg.loop.wake}"] if rt else lateness["without_rt"]
    result["ratios"] = {
        # the figure that counts: the wait the loop is configured with
        "wakeup_p99_vs_cyclictest": ratio(configured, cyc),
        "wakeup_p99_vs_cyclictest_sleep": ratio(lateness["with_rt_sleep"], cyc) if rt else None,
        "wakeup_p99_vs_cyclictest_spin": ratio(lateness["with_rt_spin"], cyc) if rt else None,
        "sync_to_command_p99_vs_raw_ping_pong": ratio(result["io_us"]["sync_to_command"], result["io_us"]["raw_ping_pong"]),
        "targets": {"wakeup_p99_vs_cyclictest": 1.2, "sync_to_command_p99_vs_raw_ping_pong": 1.3},
        # each baseline's even blocks against its odd ones, same run: how much of a ratio is noise
        "noise_floor": {
            "cyclictest_halves_p99_spread": spread(*(summarize(h) for h in h_cyc_halves)) if h_cyc is not None else None,
            "raw_ping_pong_halves_p99_spread": spread(*(summarize(histogram_of(r[r >= 0])) for r in io["raw_halves_ns"])),
        },
    }
    histograms = {f"wakeup rt {cfg.loop.wake}": h_spin if cfg.loop.wake == "spin" else h_sleep} if rt else {}
    if rt:
        histograms[f"wakeup rt {'sleep' if cfg.loop.wake == 'spin' else 'spin'}"] = \
            h_sleep if cfg.loop.wake == "spin" else h_spin
    histograms["wakeup no rt"] = plain
    if h_cyc is not None:
        histograms["cyclictest"] = h_cyc
    histograms.update({"sync_to_command": h_loop, "raw_ping_pong": h_raw})
    result["_histograms"] = histograms
    return result


def write_hgrm(h: HdrHistogram, path: str) -> None:
    """HdrHistogram percentile distribution, values in microseconds."""
    with open(path, "wb") as fh:  # hdrh writes bytes
        h.output_percentile_distribution(fh, 1000.0)


def plot_histograms(result: dict[str, Any], path: str) -> None:
    """OSADL-style: latency on x, sample count on a log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    edges = np.geomspace(0.1, 1e5, 121)  # microseconds, 20 bins a decade (a spinning wake-up is < 1 us)
    for name, h in result["_histograms"].items():
        values, counts = [], []
        for item in h.get_recorded_iterator():
            values.append(item.value_iterated_to / 1000.0)
            counts.append(item.count_added_in_this_iter_step)
        if values:
            binned, _ = np.histogram(values, bins=edges, weights=counts)
            shown = np.where(binned > 0, binned, np.nan)
            ax.step(np.sqrt(edges[:-1] * edges[1:]), shown, where="mid", label=name.replace("_", " "), lw=1.2)
    ax.set_yscale("log")
    ax.set_xscale("log")
    ax.set_xlabel("latency [us]")
    ax.set_ylabel("samples")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ctx = result["context"]
    ax.set_title(f"rtctl profile at {result['rate_hz']:g} Hz: {ctx['kernel']} {ctx['preemption']}, "
                 f"steal {ctx['steal_s']:.2f} s", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def format_profile(r: dict[str, Any]) -> str:
    """The human-readable table of :func:`profile`'s result."""
    def row(name: str, s: dict[str, float] | None, note: str = "") -> str:
        if not s or not s.get("count"):
            return f"{name:<30} {'-':>8}"
        return (f"{name:<30} " + " ".join(f"{s[k]:>8.1f}" for k in ("p50", "p90", "p99", "p99.9", "max"))
                + f" {int(s['count']):>8}" + (f"  {note}" if note else ""))

    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}x"

    k, late, cpu = r["kernel"], r["wakeup_lateness_us"], r.get("wakeup_cpu_percent", {})

    missed = r.get("wakeup_overruns", {})

    def cpu_of(name: str) -> str:
        text = f"{cpu[name]:.0f}% CPU" if cpu.get(name) is not None else ""
        return text + (f", {missed[name]} more than a period late" if missed.get(name) else "")

    lines = [
        f"kernel ({k['plant']}, {k['controller']}): {k['loop_call_ns']:.0f} ns per cycle from the loop's call site "
        f"(the cycle decision: SENSOR frame -> COMMAND frame, the law included), {k['njit_floor_ns']:.0f} ns "
        f"inside Numba",
        f"{'microseconds':<30} {'p50':>8} {'p90':>8} {'p99':>8} {'p99.9':>8} {'max':>8} {'count':>8}",
        row("wake-up, no RT, sleep", late["without_rt"], cpu_of("plain")),
        row("wake-up, RT, sleep", late.get("with_rt_sleep"), cpu_of("sleep")),
        row(f"wake-up, RT, spin {r['spin_us']:g} us", late.get("with_rt_spin"), cpu_of("spin")),
        row("cyclictest", r["cyclictest"].get("lateness_us") if r["cyclictest"].get("available") else None),
        row("SYNC -> SENSOR", r["io_us"]["sync_to_sensor"]),
        row("SYNC -> SENSOR -> COMMAND", r["io_us"]["sync_to_command"]),
        row("raw ping-pong (same link)", r["io_us"]["raw_ping_pong"]),
        row("  block warm-ups, loop", r["io_us"]["warmup"]["sync_to_command"]),
        row("  block warm-ups, raw", r["io_us"]["warmup"]["raw_ping_pong"]),
    ]
    ratios = r["ratios"]
    if late.get("with_rt_sleep") is None:
        lines.append(f"wake-up p99 / cyclictest p99 = {fmt(ratios['wakeup_p99_vs_cyclictest'])} without RT settings "
                     f"(both; the 1.2x target is for the RT settings: drop --no-rt)")
    else:
        lines.append(f"wake-up p99 / cyclictest p99 = {fmt(ratios['wakeup_p99_vs_cyclictest'])} with the configured "
                     f"loop.wake = {r['wake']!r} (target <= 1.2x); sleep {fmt(ratios.get('wakeup_p99_vs_cyclictest_sleep'))}, "
                     f"spin {fmt(ratios.get('wakeup_p99_vs_cyclictest_spin'))}")
    lines.append(f"SYNC->COMMAND p99 / raw ping-pong p99 = {fmt(ratios['sync_to_command_p99_vs_raw_ping_pong'])} "
                 f"(target <= 1.3x)")
    floor = ratios.get("noise_floor") or {}
    lines.append(f"noise floor (p99 of each baseline's even blocks against its odd ones, larger / smaller): "
                 f"cyclictest {fmt(floor.get('cyclictest_halves_p99_spread'))}, raw ping-pong "
                 f"{fmt(floor.get('raw_ping_pong_halves_p99_spread'))}; one run's ratio is good to about that "
                 "factor (a longer --duration narrows it)")
    if not r["cyclictest"].get("available"):
        lines.append(f"cyclictest not found: {r['cyclictest']['how']}")
    c = r["context"]
    lines.append(f"context: {c['kernel']} ({c['preemption']}), {c['cpus']} CPUs, steal {c['steal_s']:.2f} s in "
                 f"{c['wall_s']:.1f} s, page faults {c['minor_page_faults']} minor / {c['major_page_faults']} major, "
                 f"context switches {c['voluntary_context_switches']} voluntary / {c['involuntary_context_switches']} involuntary")
    rt = c.get("realtime") or {}
    if rt:
        lines.append(f"RT granted: {rt.get('granted')}; refused: {rt.get('refused') or 'nothing'}")
    io = r["io_us"]
    lines.append(f"I/O over {io['transport']}, {io['blocks']} alternating blocks: loop {io['overruns']} overruns, "
                 f"{io['sensor_missing']} SENSOR missing; raw ping-pong {io.get('raw_missing', 0)} replies missing "
                 f"(both left out of their histograms); the first {io['warmup_cycles_per_block']} cycles of every "
                 "block are the warm-up rows, apart")
    rehearsed = "; the cycle rehearsed while spinning" if r.get("rehearse") and r["wake"] == "spin" else ""
    lines.append(f"loop cycles: {io['loop_cycles']}, the law ran in {io['law_cycles']} (after the warm-up rows), "
                 f"{io['decided_on_read']} decided on the SENSOR's bytes as read{rehearsed}")
    return "\n".join(lines)
