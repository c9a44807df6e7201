"""The C driver firmware against the Python reference, frame for frame.

The reference is :class:`hil.firmware.Firmware` with the driver's jobs that
``hil/rig.py`` does for it (SENSOR at SYNC, the STATUS and POWER heartbeats, the
e-stop input), in :class:`PythonDriver`, driven in float seconds (us / 1e6) and
compared at integer microseconds. Both get the same random sequences of host
frames (every message, valid and not: wrong lengths, values out of range, other
nodes, unknown ids, driver-side ids, wrong cycles, duplicates), time advances
(through the watchdog and arm-timeout edges, across the 32-bit clock wrap: the C
clock is the Python one modulo 2^32) and HAL inputs (e-stop input, fault causes,
encoder counts, board fault inputs, reboots). After every step: the frames sent,
byte for byte; the power stage (mode and force); state, fault bits, transitions.

One generator (:func:`random_case`) serves the default run (hypothesis picks the
seeds, a few hundred), the slow run (10^5 seeds) and the sanitizer corpus.
"""

from __future__ import annotations

import random
import shutil
import struct
import time
from dataclasses import dataclass, field

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import DriverState, EncoderReport, FaultFlags, LimitsConfig, Message, Power, Sensor, Sync
from firmware_protocol.driver_rules import POWER_PERIOD_MS, STATUS_PERIOD_MS
from firmware_protocol.errors import ProtocolError
from firmware_protocol.cantools_codec import decode_payload, encode_payload
from firmware_protocol.handshake import encoder_report
from hil import stepper
from hil.firmware import Firmware

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc) to build the C driver")

US_WRAP = 1 << 32
STATUS_US, POWER_US = STATUS_PERIOD_MS * 1000, POWER_PERIOD_MS * 1000
HOST_CMDS = (0, 1, 3, 5, 6, 7, 10)
DRIVER_CMDS = (2, 4, 8, 9, 11, 12, 13)
LEVEL_CAUSES = (FaultFlags.UNDERVOLTAGE, FaultFlags.OVERTEMPERATURE, FaultFlags.CAN_BUS, FaultFlags.CART_LIMIT)
BOARD_FAULTS = (FaultFlags.OVERCURRENT, FaultFlags.ENCODER, FaultFlags.UNDERVOLTAGE, FaultFlags.OVERTEMPERATURE,
                FaultFlags.CAN_BUS, FaultFlags.ESTOP_INPUT)
_POWER = {s.name: s.conversion for s in __import__("firmware_protocol.dbc", fromlist=["x"]).dbc_message("POWER").signals}
_LIMIT = __import__("firmware_protocol.dbc", fromlist=["x"]).dbc_message("LIMITS_CONFIG").get_signal_by_name(
    "force_limit").conversion


# -- the board's inputs, shared by both drivers --------------------------------------------

@dataclass
class Inputs:
    cart: int = 0
    pend: int = 0
    estop: bool = False
    causes: int = 0
    volts_10mv: int = 2400
    current_ma: int = 0
    zeroed: int = 0  # ZERO requests the board carried out

    def active(self, flag: FaultFlags) -> bool:
        return bool(self.causes & int(flag)) if flag is not FaultFlags.ESTOP_INPUT else self.estop


def _frames(messages: list[Message], node_id: int) -> list[tuple[int, bytes]]:
    out = []
    for msg in messages:
        cmd, data = encode_payload(msg)
        out.append((node_id << 5 | cmd, data))
    return out


class PythonDriver:
    """The reference: Firmware plus the driver's jobs ``hil/rig.py`` does, in the C core's order
    (the e-stop input, the window, the heartbeats due, the watchdog; then the frame)."""

    def __init__(self, node_id: int, inputs: Inputs, version: tuple[int, int, int], encoders: EncoderReport,
                 boot_limit_n: float) -> None:
        self.node_id, self.inputs = node_id, inputs
        self.fw = Firmware(cart_counts=lambda: inputs.cart, cause_active=inputs.active, zero_encoders=self._zero,
                           firmware_version=version, limits=LimitsConfig(boot_limit_n, -32768, 32767),
                           encoders=encoders)
        self.zero_requests = 0

    def _zero(self) -> None:
        self.zero_requests += 1

    def _drain(self) -> list[tuple[int, bytes]]:
        out, self.fw.outbox = self.fw.outbox, []
        return _frames(out, self.node_id)

    def init(self, now_us: int) -> list[tuple[int, bytes]]:
        self.fw.boot(now_us / 1e6)
        self.next_status, self.next_power = now_us + STATUS_US, now_us + POWER_US
        return self._drain()

    def reboot(self, now_us: int) -> list[tuple[int, bytes]]:
        self.fw.reboot(now_us / 1e6)
        self.next_status, self.next_power = now_us + STATUS_US, now_us + POWER_US
        return self._drain()

    def next_deadline(self) -> int:
        candidates = [self.next_status, self.next_power]
        deadline = self.fw.next_deadline()
        if deadline is not None:
            candidates.append(round(deadline * 1e6))
        return min(candidates)

    def _checks(self, now_us: int) -> None:
        t, fw = now_us / 1e6, self.fw
        if self.inputs.estop and FaultFlags.ESTOP_INPUT not in fw.faults:
            fw.latch(FaultFlags.ESTOP_INPUT, t, "e-stop input open")
        fw.cart_left_window(t)
        if now_us >= self.next_status:
            fw.outbox.append(fw.status())
            self.next_status = now_us + STATUS_US
        if now_us >= self.next_power:
            fw.outbox.append(Power(bus_voltage=float(_POWER["bus_voltage"].raw_to_scaled(self.inputs.volts_10mv, False)),
                                   motor_current=float(_POWER["motor_current"].raw_to_scaled(self.inputs.current_ma,
                                                                                             False))))
            self.next_power = now_us + POWER_US
        fw.on_time(t)

    def poll(self, now_us: int) -> list[tuple[int, bytes]]:
        self._checks(now_us)
        return self._drain()

    def latch(self, flag: FaultFlags, now_us: int) -> list[tuple[int, bytes]]:
        self.fw.latch(flag, now_us / 1e6, f"injected {flag.name}")
        return self._drain()

    def decoded(self, arb_id: int, data: bytes) -> Message | None:
        """The host message the rig's endpoint would hand the firmware, or None."""
        node, cmd = arb_id >> 5, arb_id & 31
        if arb_id > 0x7FF or node != self.node_id or cmd not in HOST_CMDS:
            return None
        try:
            return decode_payload(cmd, data)
        except ProtocolError:
            return None

    def on_frame(self, arb_id: int, data: bytes, now_us: int) -> list[tuple[int, bytes]]:
        self._checks(now_us)
        msg = self.decoded(arb_id, data)
        if isinstance(msg, Sync):
            fw, inputs = self.fw, self.inputs
            missed = fw.sync(msg, now_us / 1e6)
            wire = [(c + (1 << 15)) % (1 << 16) - (1 << 15) for c in (inputs.cart, inputs.pend)]
            fw.outbox.append(Sensor(cycle=msg.cycle, cart_counts=wire[0], pend_counts=wire[1],
                                    driver_time_us=now_us & 0xFFF, state=fw.state, command_missed=missed,
                                    watchdog_armed=fw.armed))
        elif msg is not None:
            self.fw.on_message(msg, now_us / 1e6)
        return self._drain()

    # what the power stage is told, in the HAL's terms (0 COAST, 1 BRAKE, 2 DRIVE) and mN
    def power_stage(self) -> tuple[int, int]:
        mode = {stepper.COAST: 0, stepper.BRAKE: 1, stepper.DRIVE: 2}[self.fw.motor_mode]
        return mode, round(self.fw.setpoint * 1000) if mode == 2 else 0


# -- the C core with the same interface ---------------------------------------------------------

class CDriverUnderTest:
    def __init__(self, node_id: int, inputs: Inputs, version: tuple[int, int, int], encoders: EncoderReport,
                 boot_limit_n: float) -> None:
        from hil.c_firmware import CDriver, DriverConfig

        _, enc = encode_payload(encoders)
        _, lim = encode_payload(LimitsConfig(boot_limit_n, 0, 1))
        config = DriverConfig(node_id=node_id, fw_major=version[0], fw_minor=version[1], fw_patch=version[2],
                              cart_counts_per_m_centi=int.from_bytes(enc[0:4], "little"),
                              pend_counts_per_rev=encoders.pend_counts_per_rev,
                              boot_force_limit_mn=int.from_bytes(lim[0:2], "little"))
        self.c = CDriver(config)
        self.inputs = inputs

    def _in(self) -> None:
        hal, inputs = self.c.hal, self.inputs
        hal.cart_counts, hal.pend_counts = inputs.cart, inputs.pend
        hal.estop_input, hal.fault_causes = inputs.estop, inputs.causes
        hal.bus_voltage_10mv, hal.motor_current_ma = inputs.volts_10mv, inputs.current_ma

    def _out(self, frames):
        return frames

    def init(self, now_us):
        self._in()
        return self._out(self.c.init(now_us))

    def poll(self, now_us):
        self._in()
        return self._out(self.c.poll(now_us))

    def latch(self, flag, now_us):
        self._in()
        return self._out(self.c.latch(int(flag), now_us))

    def on_frame(self, arb_id, data, now_us):
        self._in()
        return self._out(self.c.on_frame(arb_id, data, now_us))

    def next_deadline(self, now_total: int) -> int:
        ahead = (self.c.view.next_deadline_us - now_total) % US_WRAP
        return now_total + (ahead - US_WRAP if ahead >= 1 << 31 else ahead)

    def power_stage(self) -> tuple[int, int]:
        return self.c.view.motor_mode, self.c.view.force_mn


# -- the generator ---------------------------------------------------------------------------

@dataclass
class Case:
    """One random sequence: the board, where the clock starts, and the steps."""

    node_id: int
    version: tuple[int, int, int]
    cart_centi: int
    pend_per_rev: int
    boot_limit_mn: int
    start_us: int
    steps: list[tuple] = field(default_factory=list)


_EDGE_DT = (1, 2, 99, 100, 999, 1000, 1001, 19_999, 20_000, 20_001, 99_999, 100_000, 999_999, 1_000_000,
            1_000_001, 60_000)


def _payload(rng: random.Random, cmd: int, cycle: int, cart: int) -> bytes:
    valid = rng.random() < 0.85
    if cmd == 0:
        return struct.pack("<B", rng.randrange(3) if valid else rng.randrange(3, 256))
    if cmd == 1:
        return struct.pack("<H", cycle)
    if cmd == 3:
        force = rng.choice((rng.randint(-16500, 16500), 0, 16500, -16500, rng.randint(-7000, 7000)))
        if not valid:
            force = rng.choice((16501, -16501, 32767, -32768))
        return struct.pack("<Hh", cycle if rng.random() < 0.8 else rng.randrange(65536), force)
    if cmd == 5:
        return struct.pack("<B", rng.randint(1, 5) if valid else rng.choice((0, 6, 255)))
    if cmd == 6:
        timeout = rng.choice((200, 60000, 3000, 20000, rng.randint(200, 60000))) if valid else rng.choice((0, 199,
                                                                                                          60001, 65535))
        return struct.pack("<HB", timeout, rng.randrange(2) if valid or rng.random() < 0.5 else rng.randrange(2, 256))
    if cmd == 7:
        return struct.pack("<BB", 1 if rng.random() < 0.85 else rng.randrange(256), rng.randrange(256))
    lo = max(-32768, min(32767, cart + rng.randint(-3000, 100)))
    hi = max(-32768, min(32767, cart + rng.randint(-100, 3000)))
    if rng.random() < 0.2:
        lo, hi = rng.randint(-32768, 32767), rng.randint(-32768, 32767)
    limit = rng.choice((rng.randint(0, 16500), 6000, 16500, 0)) if valid else rng.choice((16501, 65535))
    return struct.pack("<Hhh", limit, lo, hi)


def random_case(seed: int, max_steps: int = 60) -> Case:
    """A reproducible random sequence for ``seed``."""
    rng = random.Random(f"c-driver/{seed}")
    node = rng.choice((0, 0, 1, 3, 63, rng.randrange(64)))
    start = rng.choice((0, US_WRAP - rng.randint(1, 3_000_000), rng.randrange(US_WRAP)))
    case = Case(node, (rng.randrange(256), rng.randrange(256), rng.randrange(256)), rng.randint(0, 2**32 - 1),
                rng.randint(0, 2**24 - 1), rng.choice((16500, 6000, rng.randint(0, 16500))), start)
    cycle, cart = rng.randrange(65536), 0
    steps = case.steps
    # most sequences start with the handshake and ENABLE so that the ENABLED state is reached
    if rng.random() < 0.8:
        steps += [("frame", node << 5 | 7, bytes([1, 2])), ("frame", node << 5 | 5, bytes([1]))]
    for _ in range(rng.randint(1, max_steps)):
        r = rng.random()
        if r < 0.12:  # control cycles as a host runs them: SYNC, COMMAND (mostly), 1 ms
            period = rng.choice((1000, 1000, 500, 3000))
            for _ in range(rng.randint(1, 30)):
                cycle = (cycle + 1) % 65536
                steps.append(("frame", node << 5 | 1, struct.pack("<H", cycle)))
                if rng.random() < 0.9:
                    steps.append(("frame", node << 5 | 3, struct.pack("<Hh", cycle, rng.randint(-9000, 9000))))
                steps.append(("advance", period))
            continue
        if r < 0.16:  # back to ENABLED: reset, handshake, enable
            steps += [("frame", node << 5 | 5, bytes([3])), ("frame", node << 5 | 7, bytes([1, 2])),
                      ("frame", node << 5 | 5, bytes([1]))]
            continue
        if r < 0.55:
            kind = rng.random()
            cmd = rng.choice((1, 3, 1, 3, 1, 3, 0, 5, 5, 6, 7, 10))
            if kind < 0.05:
                cmd = rng.choice(DRIVER_CMDS + tuple(range(14, 32)))
            if cmd == 1 and rng.random() < 0.9:
                cycle = (cycle + rng.choice((1, 1, 1, 0, 2, 65535))) % 65536
            data = _payload(rng, cmd, cycle, cart) if cmd in HOST_CMDS else bytes(rng.randrange(256) for _ in range(8))
            if rng.random() < 0.06:
                data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 8)))  # a wrong length
            target = node if rng.random() < 0.93 else rng.choice(((node + 1) % 64, rng.randrange(64)))
            arb_id = target << 5 | cmd
            if rng.random() < 0.01:
                arb_id = rng.randint(0x800, 0xFFFF)
            steps.append(("frame", arb_id, data))
            if cmd == 3 and rng.random() < 0.05:
                steps.append(("frame", arb_id, data))  # a duplicate
        elif r < 0.80:
            steps.append(("advance", rng.choice(_EDGE_DT + (rng.randint(1, 2_000_000), rng.randint(1, 3000)))))
        elif r < 0.87:
            cart = rng.choice((cart + rng.randint(-50, 50), 0, rng.randint(-40000, 40000), rng.randint(-2**31, 2**31 - 1),
                               32767, 32768, -32768, -32769))
            steps.append(("counts", cart, rng.choice((rng.randint(-2**31, 2**31 - 1), rng.randint(-5000, 5000)))))
        elif r < 0.91:
            steps.append(("estop", rng.random() < 0.5))
        elif r < 0.95:
            steps.append(("cause", int(rng.choice(LEVEL_CAUSES)), rng.random() < 0.5))
        elif r < 0.98:
            steps.append(("latch", int(rng.choice(BOARD_FAULTS))))
        elif r < 0.99:
            steps.append(("power", rng.randrange(65536), rng.randint(-32768, 32767)))
        else:
            steps.append(("reboot",))
    return case


# -- running both ----------------------------------------------------------------------------------

def _pair(case: Case):
    inputs_py, inputs_c = Inputs(), Inputs()
    cart = case.cart_centi / 100
    report = encoder_report(cart, case.pend_per_rev)
    limit_n = float(_LIMIT.raw_to_scaled(case.boot_limit_mn, False))
    return (PythonDriver(case.node_id, inputs_py, case.version, report, limit_n),
            CDriverUnderTest(case.node_id, inputs_c, case.version, report, limit_n), inputs_py, inputs_c)


def _compare(py: PythonDriver, c: CDriverUnderTest, got_py, got_c, where: str) -> None:
    from hil.c_firmware import _REASONS

    assert got_c == got_py, f"{where}: frames differ\n python {[(hex(i), d.hex()) for i, d in got_py]}\n" \
                            f" c      {[(hex(i), d.hex()) for i, d in got_c]}"
    assert c.power_stage() == py.power_stage(), f"{where}: power stage c {c.power_stage()} python {py.power_stage()}"
    assert (c.c.hal.power_mode, c.c.hal.power_force_mn) == c.power_stage(), f"{where}: the HAL was told otherwise"
    view = c.c.view
    assert (DriverState(view.state), FaultFlags(view.faults)) == (py.fw.state, py.fw.faults), where
    assert c.c.hal.zero_requests == py.zero_requests + 1, f"{where}: ZERO_ENCODERS"  # C zeroes at power-up too
    new_py = py.fw.transitions[py.transitions_seen:]
    py.transitions_seen = len(py.fw.transitions)
    new_c = c.c.new_transitions()
    assert [(int(tr.state), int(tr.faults)) for tr in new_py] == [(e.state, e.faults) for e in new_c], \
        f"{where}: transitions python {new_py} c {[(e.state, e.faults, e.why) for e in new_c]}"
    for tr, entry in zip(new_py, new_c):
        if entry.why in _REASONS:
            assert _REASONS[entry.why](entry.detail) == tr.reason, where


def run_case(case: Case) -> int:
    """Run one case on both drivers, comparing after every step; the number of C calls."""
    py, c, in_py, in_c = _pair(case)
    now = case.start_us
    calls = 1
    first = py.init(now), c.init(now)
    assert first[1] == first[0], "boot announcements differ"
    py.transitions_seen = len(py.fw.transitions)
    c.c.new_transitions()  # the power-up's
    zeros = py.zero_requests

    def set_both(**values):
        for inputs in (in_py, in_c):
            for key, value in values.items():
                setattr(inputs, key, value)

    for index, step in enumerate(case.steps):
        where = f"seed case step {index} {step} at {now} us"
        kind = step[0]
        if kind == "frame":
            _, arb_id, data = step
            valid_c = c.c.frame_valid(arb_id, data)
            assert valid_c == (py.decoded(arb_id, data) is not None), f"{where}: validity of {arb_id:#x} {data.hex()}"
            got = py.on_frame(arb_id, data, now), c.on_frame(arb_id, data, now % US_WRAP)
            calls += 1
        elif kind == "advance":
            target = now + step[1]
            got_py, got_c = [], []
            while True:  # through every deadline on the way, as a board polls
                deadline_py, deadline_c = py.next_deadline(), c.next_deadline(now)
                assert deadline_c == deadline_py, f"{where}: next deadline c {deadline_c} python {deadline_py}"
                now = min(target, max(deadline_py, now + 1))
                got_py += py.poll(now)
                got_c += c.poll(now % US_WRAP)
                calls += 1
                if now >= target:
                    break
            got = got_py, got_c
        elif kind == "reboot":
            got = py.reboot(now), c.init(now % US_WRAP)
            calls += 1
        elif kind == "latch":
            got = py.latch(FaultFlags(step[1]), now), c.latch(step[1], now % US_WRAP)
            calls += 1
        else:
            if kind == "counts":
                set_both(cart=step[1], pend=step[2])
            elif kind == "estop":
                set_both(estop=step[1])
            elif kind == "cause":
                set_both(causes=(in_py.causes | step[1]) if step[2] else (in_py.causes & ~step[1]))
            elif kind == "power":
                set_both(volts_10mv=step[1], current_ma=step[2])
            got = [], []
        _compare(py, c, got[0], got[1], where)
        if py.zero_requests != zeros:  # what the board does on a ZERO: both accumulators read 0 now
            zeros = py.zero_requests
            set_both(cart=0, pend=0)
    return calls


# -- the tests ------------------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=0, max_value=2**40))
def test_the_c_core_answers_every_sequence_as_the_python_reference(seed):
    run_case(random_case(seed))


def test_the_generator_reaches_every_state_and_every_kind_of_frame():
    """Else the comparison would say little: ENABLED with fresh and stale COMMANDs, every
    fault bit, the watchdog's expiry and the arm timeout, resets, the clock's wrap."""
    reasons, faults, stale, fresh, wrapped = set(), 0, 0, 0, 0
    for seed in range(300):
        case = random_case(seed)
        trace = _trace(case)
        reasons |= {tr.reason for tr in trace.fw.transitions}
        for tr in trace.fw.transitions:
            faults |= int(tr.faults)
        stale += trace.fw.counters["stale_commands"]
        fresh += trace.fw.counters["fresh_commands"]
        wrapped += trace.wrapped
    for reason in ("enable", "disable", "reset_fault", "watchdog expired", "never armed", "cart left the travel window",
                   "e-stop input open", "estop operator", "reboot"):
        assert reason in reasons, (reason, sorted(reasons))
    assert faults == 0x3FF, hex(faults)
    assert stale > 30 and fresh > 1000 and wrapped > 20, (stale, fresh, wrapped)


def _trace(case: Case) -> PythonDriver:
    """Run a case on the Python reference only (the generator's coverage)."""
    inputs = Inputs()
    py = PythonDriver(case.node_id, inputs, case.version, encoder_report(case.cart_centi / 100, case.pend_per_rev),
                      float(_LIMIT.raw_to_scaled(case.boot_limit_mn, False)))
    now = case.start_us
    py.init(now)
    for step in case.steps:
        kind = step[0]
        if kind == "frame":
            py.on_frame(step[1], step[2], now)
        elif kind == "advance":
            target = now + step[1]
            while now < target:
                now = min(target, max(py.next_deadline(), now + 1))
                py.poll(now)
        elif kind == "reboot":
            py.reboot(now)
        elif kind == "latch":
            py.latch(FaultFlags(step[1]), now)
        elif kind == "counts":
            inputs.cart, inputs.pend = step[1], step[2]
        elif kind == "estop":
            inputs.estop = step[1]
        elif kind == "cause":
            inputs.causes = (inputs.causes | step[1]) if step[2] else (inputs.causes & ~step[1])
        if py.zero_requests != inputs.zeroed:
            inputs.zeroed = py.zero_requests
            inputs.cart = inputs.pend = 0
    py.wrapped = case.start_us < US_WRAP <= now
    return py


CAMPAIGN_CASES, CAMPAIGN_SHARDS = 100_000, 4


@pytest.mark.slow
@pytest.mark.parametrize("shard", range(CAMPAIGN_SHARDS))
def test_the_c_core_answers_a_hundred_thousand_sequences_as_the_python_reference(shard):
    """The 10^5 seeds in shards that the test workers (``-n auto``) run side by side."""
    started = time.perf_counter()
    seeds = range(shard, CAMPAIGN_CASES, CAMPAIGN_SHARDS)
    calls = sum(run_case(random_case(seed)) for seed in seeds)
    print(f"shard {shard}: {len(seeds)} of 10^5 sequences, {calls} C calls, {time.perf_counter() - started:.1f} s")
