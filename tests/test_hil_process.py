"""The rig as its own process on real transports, driven by a test-side host (hil.probe).

Transports: a pseudo-terminal (pyserial on the slave path, always here),
python-can ``udp_multicast`` inside a private network namespace (needs root;
skipped with the reason otherwise) and ``socketcan`` on vcan0 (skipped here:
this kernel has no CAN). Every wait is bounded; no test asserts a timing
maximum: latencies are printed, and only generous medians and exact logic
(counts, cycle echoes, rig-time bounds from the ground truth) are asserted.
"""

from __future__ import annotations

import functools
import math
import signal
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from firmware_protocol import (
    ControlRequest,
    DriverState,
    EncoderReport,
    FaultFlags,
    LimitsConfig,
    Power,
    Sensor,
    Status,
    Sync,
    VersionReport,
    WatchdogConfig,
    wire_cycle,
)
from firmware_protocol.netns import private_netns_available
from hil.probe import Probe, wait_ready
from hil.truth import read_truth
from tests.protocol_reference import SequenceTracker

pytestmark = pytest.mark.realtime

START_TIMEOUT_S = 120.0  # first start may compile the plant (cold cache)
STOP_TIMEOUT_S = 60.0
REPLY_TIMEOUT_S = 1.0  # bounds a hang only


@functools.lru_cache(maxsize=1)
def _netns() -> tuple[bool, str]:
    return private_netns_available()


def _socketcan_reason() -> str | None:
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return "kernel has no CAN (no AF_CAN sockets)"
    sock.close()
    if not Path("/sys/class/net/vcan0").exists():
        return "no vcan0 interface (ip link add dev vcan0 type vcan)"
    return None


TRANSPORTS = {
    "serial": {"kind": "serial"},
    "udp_multicast": {"kind": "can", "interface": "udp_multicast", "netns": True},
    "socketcan": {"kind": "can", "interface": "socketcan", "channel": "vcan0"},
}


def _skip_unless_available(transport: str) -> None:
    if transport == "udp_multicast":
        ok, reason = _netns()
        if not ok:
            pytest.skip(f"no private network namespace for udp_multicast: {reason}")
    elif transport == "socketcan":
        reason = _socketcan_reason()
        if reason:
            pytest.skip(reason)


@dataclass
class RigProcess:
    process: subprocess.Popen
    info: dict
    truth: Path
    summary: Path

    def stop(self) -> tuple[dict, dict]:
        """SIGTERM, wait, and return (ground-truth arrays, summary)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        self.process.wait(timeout=STOP_TIMEOUT_S)
        assert self.process.returncode == 0, self.process.stderr.read()
        return read_truth(self.truth)


def start_rig(tmp_path: Path, transport: str, document: dict | None = None, *args: str,
              name: str = "rig") -> RigProcess:
    _skip_unless_available(transport)
    document = dict(document or {})
    document["transport"] = {**TRANSPORTS[transport], **document.get("transport", {})}
    config = tmp_path / f"{name}.toml"
    config.write_text(tomli_w.dumps(document))
    ready, truth, summary = (tmp_path / f"{name}-{suffix}" for suffix in ("ready.json", "truth.npz", "summary.json"))
    process = subprocess.Popen(
        [sys.executable, "-m", "hil", "-c", str(config), "--ready-file", str(ready), "--truth", str(truth),
         "--summary", str(summary), "--duration", "120", "--quiet", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    info = wait_ready(ready, START_TIMEOUT_S, process)
    return RigProcess(process, info, truth, summary)


@pytest.fixture
def rigs():
    started: list[RigProcess] = []
    yield started
    for rig in started:  # never leave a rig behind, whatever the test did
        if rig.process.poll() is None:
            rig.process.kill()
            rig.process.wait(timeout=STOP_TIMEOUT_S)


def run(tmp_path, rigs, transport, document=None, *args, name="rig") -> RigProcess:
    rig = start_rig(tmp_path, transport, document, *args, name=name)
    rigs.append(rig)
    return rig


def pipelined_syncs(probe: Probe, count: int, period_s: float = 0.001, first: int = 0,
                    arrivals: list[int] | None = None) -> dict[int, list[Sensor]]:
    """SYNC every ``period_s`` without waiting for answers; SENSORs collected as they come, by cycle.

    ``arrivals`` (if given) receives the cycles in the order their SENSORs arrived.
    """
    sensors: dict[int, list[Sensor]] = {}
    arrivals = [] if arrivals is None else arrivals

    def keep(msg: Sensor) -> None:
        sensors.setdefault(msg.cycle, []).append(msg)
        arrivals.append(msg.cycle)

    start = time.monotonic()
    for k in range(first, first + count):
        probe.send(Sync(wire_cycle(k)))
        while True:
            remaining = start + (k - first + 1) * period_s - time.monotonic()
            msg = probe.recv(max(remaining, 0.0), Sensor)
            if msg is None:
                break
            keep(msg)
    while (msg := probe.recv(0.5, Sensor)) is not None:  # stragglers (injected latency, reordering)
        keep(msg)
    return sensors


ALL = ["serial", "udp_multicast", "socketcan"]


@pytest.mark.parametrize("transport", ALL)
def test_sensor_answers_every_sync_with_its_counter(tmp_path, rigs, transport, record_property):
    rig = run(tmp_path, rigs, transport)
    latencies = []
    with Probe(rig.info) as probe:
        for k in range(65_000, 65_000 + 800):  # through the 16-bit wrap
            sensor, latency = probe.cycle(k, timeout_s=REPLY_TIMEOUT_S)
            assert sensor is not None, f"no SENSOR for cycle {k}"
            assert sensor.cycle == wire_cycle(k) and sensor.state is DriverState.IDLE
            latencies.append(latency)
            time.sleep(0.0005)
    median_us = statistics.median(latencies) / 1e3
    print(f"\n{transport}: SYNC -> SENSOR median {median_us:.0f} us, "
          f"p99 {np.percentile(latencies, 99) / 1e3:.0f} us over {len(latencies)} cycles")
    record_property(f"sync_to_sensor_median_us_{transport}", round(median_us, 1))  # in the junit report
    assert median_us < 50_000  # sanity only: the figures are what the bench reports
    _, summary = rig.stop()
    assert summary["rig"]["firmware"]["sync"] == 800
    assert summary["rig"]["faults_injected"]["tx_lost"] == 0


def _predicted_x(t_end: float, t_on: float, force: float, x0: np.ndarray, h: float) -> np.ndarray:
    """Offline: the crane from x0, force 0 until t_on, then ``force``, to t_end (scipy, independent code)."""
    from scipy.integrate import solve_ivp

    import plants
    from tests.helpers import numeric_model

    plant = plants.get("crane")
    model = numeric_model(plant)
    P = np.array(plant.param_vector())

    def rhs(force_now):
        return lambda t, x: np.concatenate([x[2:], model.accelerations(x, np.array([force_now]), P)])

    x = solve_ivp(rhs(0.0), (0.0, t_on), x0, rtol=1e-10, atol=1e-12).y[:, -1]
    return solve_ivp(rhs(force), (t_on, t_end), x, rtol=1e-10, atol=1e-12).y[:, -1]


@pytest.mark.parametrize("transport", ALL)
def test_a_command_moves_the_cart_as_the_plant_predicts(tmp_path, rigs, transport):
    rig = run(tmp_path, rigs, transport, {"rig": {"plant": "crane", "initial": {"theta": 0.0}},
                                          "driver": {"lag_ms": 0.0}})
    force = 2.0
    with Probe(rig.info) as probe:
        probe.enable()
        for k in range(300):
            sensor, _ = probe.cycle(k, force, timeout_s=REPLY_TIMEOUT_S)
            assert sensor is not None
            time.sleep(0.001)  # roughly a 1 kHz loop: the rig's clock, not ours, says how long it was
        last = probe.cycle(300, timeout_s=REPLY_TIMEOUT_S)[0]  # latched with the force still on
        probe.control(ControlRequest.DISABLE)
    truth, _ = rig.stop()
    fresh_t = truth["cmd_t"][truth["cmd_fresh"]]
    assert len(fresh_t) == 300
    t_on = fresh_t[0]  # the driver applies a fresh COMMAND from the internal step it arrived in
    index = np.flatnonzero(truth["sync_cycle"] == 300)[0]
    t_latch = truth["sync_t"][index]
    predicted = _predicted_x(t_latch, t_on, force, np.zeros(4), 1e-4)
    np.testing.assert_allclose(truth["sync_x"][index], predicted, atol=1e-6)
    # What the host saw is the nearest count of that position.
    assert abs(last.cart_counts - predicted[0] * 51200.0) <= 0.5 + 0.05
    assert predicted[0] > 0.01  # ~2 N for 0.3 s moved the cart a few centimetres


@pytest.mark.parametrize("transport", ALL)
def test_watchdog_switches_off_latches_and_only_reset_clears_it(tmp_path, rigs, transport):
    rig = run(tmp_path, rigs, transport, {"driver": {"lag_ms": 0.0}}, "--record-steps")
    with Probe(rig.info) as probe:
        probe.enable()
        for k in range(40):
            assert probe.cycle(k, 0.2, REPLY_TIMEOUT_S)[0] is not None
        states = []
        for k in range(40, 100):  # the host stops commanding
            sensor = probe.cycle(k, None, REPLY_TIMEOUT_S)[0]
            states.append(sensor.state)
            time.sleep(0.001)
        assert states[-1] is DriverState.FAULT and DriverState.ENABLED in states
        fault = probe.control(ControlRequest.REQUEST_STATUS)
        assert fault.state is DriverState.FAULT and fault.faults == FaultFlags.WATCHDOG
        assert any(isinstance(m, Status) and m.faults == FaultFlags.WATCHDOG for m in probe.seen)  # reported
        # ENABLE and COMMANDs do not clear it; RESET_FAULT does, to IDLE; then ENABLE works again.
        assert probe.control(ControlRequest.ENABLE).state is DriverState.FAULT
        assert probe.cycle(100, 1.0, REPLY_TIMEOUT_S)[0].state is DriverState.FAULT
        assert probe.control(ControlRequest.RESET_FAULT).state is DriverState.IDLE
        assert probe.control(ControlRequest.ENABLE).state is DriverState.ENABLED
    truth, summary = rig.stop()
    last_fresh = truth["cmd_t"][truth["cmd_fresh"]][-1]
    step_t, mode = truth["step_t"], truth["step_mode"]
    first_off = step_t[np.argmax((step_t > last_fresh) & (mode != 1))]
    h = 1.0 / summary["rig"]["internal_hz"]
    assert 0.020 - 1e-9 <= first_off - last_fresh <= 0.020 + h + 1e-9  # watchdog time plus one internal step
    assert summary["rig"]["firmware"]["watchdog_trips"] == 1


def test_encoder_counts_are_the_documented_rounding_of_the_true_state(tmp_path, rigs):
    rig = run(tmp_path, rigs, "serial", {"rig": {"initial": {"theta": 0.6}}, "encoders": {"pend_offset_counts": 7}})
    seen = {}
    with Probe(rig.info) as probe:
        for k in range(1000):  # the pendulum falls and swings through many counts
            sensor = probe.cycle(k, None, REPLY_TIMEOUT_S)[0]
            seen[sensor.cycle] = sensor
            time.sleep(0.001)
    truth, _ = rig.stop()
    x, theta = truth["sync_x"][:, 0], truth["sync_x"][:, 1]
    wrap = lambda c: (c + 32768) % 65536 - 32768  # noqa: E731
    cart = wrap(np.floor(x * 51200.0 + 0.5).astype(np.int64))
    pend = wrap(np.floor(theta * (2048 / (2 * math.pi)) + 0.5).astype(np.int64) + 7)
    np.testing.assert_array_equal(truth["sync_cart_wire"], cart)
    np.testing.assert_array_equal(truth["sync_pend_wire"], pend)
    for cycle, c, p in zip(truth["sync_cycle"], truth["sync_cart_wire"], truth["sync_pend_wire"]):
        assert (seen[cycle].cart_counts, seen[cycle].pend_counts) == (c, p)
    assert np.ptp(truth["sync_pend_counts"]) > 200  # it really moved


def _lost_cycles(tmp_path, rigs, seed: int, name: str, count: int = 1500) -> tuple[set[int], dict]:
    rig = run(tmp_path, rigs, "serial", {"faults": {"seed": seed, "tx_loss_rate": 0.2}}, name=name)
    with Probe(rig.info) as probe:
        sensors = pipelined_syncs(probe, count)
    _, summary = rig.stop()
    return set(range(count)) - set(sensors), summary


def test_injected_loss_is_binomial_and_the_same_seed_gives_the_same_run(tmp_path, rigs):
    count, rate = 1500, 0.2
    lost_a, summary_a = _lost_cycles(tmp_path, rigs, 21, "a", count)
    lost_b, _ = _lost_cycles(tmp_path, rigs, 21, "b", count)
    lost_c, _ = _lost_cycles(tmp_path, rigs, 22, "c", count)
    sd = math.sqrt(count * rate * (1 - rate))
    assert abs(len(lost_a) - count * rate) <= 5 * sd
    assert summary_a["rig"]["faults_injected"]["tx_by_message"]["SENSOR"]["lost"] == len(lost_a)
    assert lost_a == lost_b  # same seed, same SYNC sequence: the same SENSORs lost
    assert lost_a != lost_c


def test_duplicates_reordering_and_latency_reach_the_host(tmp_path, rigs):
    document = {"faults": {"seed": 5, "duplicate_rate": 0.05, "reorder_rate": 0.05, "latency_fixed_us": 2000.0}}
    rig = run(tmp_path, rigs, "serial", document)
    arrivals: list[int] = []
    with Probe(rig.info) as probe:
        latencies = [probe.cycle(k, None, REPLY_TIMEOUT_S)[1] for k in range(200)]
        sensors = pipelined_syncs(probe, 1000, period_s=0.001, first=1000, arrivals=arrivals)
    _, summary = rig.stop()
    injected = summary["rig"]["faults_injected"]["tx_by_message"]["SENSOR"]
    # Every SENSOR of the pipelined run arrived, some twice, some after their successor.
    assert set(sensors) == set(range(1000, 2000))
    duplicates = sum(len(v) - 1 for v in sensors.values())
    assert 0 < duplicates <= injected["duplicated"]
    tracker = SequenceTracker()
    for cycle in arrivals:
        tracker.observe(cycle)
    assert tracker.duplicates == duplicates and 0 < tracker.late <= injected["reordered"]
    assert min(latencies) >= 2e6  # the injected 2 ms is a floor: the rig never answers earlier
    assert statistics.median(latencies) < 2e6 + 50e6


def test_serial_corruption_costs_exactly_the_corrupted_frames(tmp_path, rigs):
    rig = run(tmp_path, rigs, "serial", {"faults": {"seed": 8, "corrupt_rate": 0.1}})
    with Probe(rig.info) as probe:
        sensors = pipelined_syncs(probe, 1000)
        rejected = probe.decoder.stats.rejected
    _, summary = rig.stop()
    corrupted = summary["rig"]["faults_injected"]["tx_by_message"]["SENSOR"]["corrupted"]
    assert corrupted > 0 and rejected >= corrupted
    assert 1000 - len(sensors) == corrupted


def test_the_rig_runs_without_a_controller_and_stops_at_its_duration(tmp_path):
    config = tmp_path / "hil.toml"
    config.write_text(tomli_w.dumps({"transport": {"kind": "serial"}}))
    summary = tmp_path / "summary.json"
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "hil", "-c", str(config), "--duration", "1.0", "--summary",
                             str(summary)], capture_output=True, text=True, timeout=START_TIMEOUT_S)
    assert result.returncode == 0, result.stderr
    assert "hil ready" in result.stdout and "pyserial /dev/" in result.stdout
    import json

    data = json.loads(summary.read_text())
    assert data["run"]["stop_reason"] == "duration" and data["run"]["wall_s"] >= 1.0
    assert data["rig"]["rig_time_s"] == pytest.approx(1.0, abs=0.05)
    assert data["wire"]["sent"] >= 4 + 2 * 9  # boot announcements + STATUS and POWER heartbeats
    assert time.monotonic() - started < START_TIMEOUT_S


def test_sigterm_stops_cleanly_and_writes_the_ground_truth(tmp_path, rigs):
    rig = run(tmp_path, rigs, "serial")
    with Probe(rig.info) as probe:
        for k in range(20):
            probe.cycle(k, None, REPLY_TIMEOUT_S)
    truth, summary = rig.stop()
    assert summary["run"]["stop_reason"] == "signal"
    assert list(truth["sync_cycle"]) == list(range(20))
    assert list(truth["state_names"]) == ["x", "theta", "x_dot", "theta_dot"]
    assert not (tmp_path / "rig-ready.json").exists()  # the ready file goes when the rig stops serving


@pytest.mark.parametrize("transport", ["serial", "udp_multicast"])
def test_a_driver_reboot_reaches_the_host_with_its_announcements(tmp_path, rigs, transport):
    """On a real wire: the announcements arrive unasked, the counts restart, ENABLE waits for a HELLO."""
    reboot_s = 3.0  # rig time from "ready": the probe has connected and enabled well before
    rig = run(tmp_path, rigs, transport, {"rig": {"initial": {"x": 0.05, "theta": 0.0}, "hold": "until_driven"},
                                          "encoders": {"cart_counts_per_m": 32594.9, "pend_counts_per_rev": 4096},
                                          "faults": {"driver_reboot_at_s": [reboot_s]}})
    with Probe(rig.info) as probe:
        probe.enable()  # HELLO -> VERSION_REPORT, ENCODER_REPORT (taken on the way to ENABLE's STATUS)
        assert [m for m in probe.seen if isinstance(m, EncoderReport)] == [EncoderReport(32594.9, 4096)]
        probe.seen.clear()
        sensors: list[Sensor] = []

        def one_cycle() -> None:
            sensor = probe.cycle(len(sensors), 0.0, REPLY_TIMEOUT_S)[0]
            assert sensor is not None
            sensors.append(sensor)
            time.sleep(0.001)

        deadline = time.monotonic() + 30.0  # bounds a hang only: the rig's clock says when it rebooted
        while not any(isinstance(m, VersionReport) for m in probe.seen):
            assert time.monotonic() < deadline, "no VERSION_REPORT from the reboot"
            one_cycle()
        for _ in range(5):  # SENSORs latched after the reboot
            one_cycle()
        announced = [type(m) for m in probe.seen if not isinstance(m, (Sensor, Power))]
        start = announced.index(VersionReport)
        assert announced[start:start + 5] == [VersionReport, EncoderReport, WatchdogConfig, LimitsConfig, Status]
        states = [s.state for s in sensors]
        rebooted = states.index(DriverState.IDLE)
        assert set(states[:rebooted]) == {DriverState.ENABLED} and set(states[rebooted:]) == {DriverState.IDLE}
        assert {(s.cart_counts, s.pend_counts) for s in sensors[:rebooted]} == {(round(0.05 * 32594.9), 0)}  # held
        assert {(s.cart_counts, s.pend_counts) for s in sensors[rebooted:]} == {(0, 0)}  # restarted where it was
        refused = probe.control(ControlRequest.ENABLE)
        assert refused.state is DriverState.IDLE and not refused.handshake_ok
        probe.enable()  # HELLO again, then ENABLE works
    truth, summary = rig.stop()
    index = list(truth["transition_reason"]).index("reboot")
    assert truth["transition_t"][index] == pytest.approx(reboot_s, abs=1e-4)
    assert truth["cmd_t"][truth["cmd_fresh"]][0] < reboot_s  # enabled and commanding before it
    assert summary["rig"]["firmware"]["reboots"] == 1
