"""rtctl profile: the ratio logic on synthetic histograms, and a short real run's JSON."""

import json

import numpy as np
import pytest

from rtctl.cli import main
from rtctl.profile import histogram_of, ratio, summarize
from rtctl.profile import spread as prof_spread


def test_summary_percentiles_of_a_known_distribution():
    values_ns = np.arange(1, 100_001) * 1000  # 1..100000 us, uniform
    s = summarize(histogram_of(values_ns))
    assert s["count"] == 100_000
    assert s["p50"] == pytest.approx(50_000, rel=2e-3)
    assert s["p99"] == pytest.approx(99_000, rel=2e-3)
    assert s["p99.9"] == pytest.approx(99_900, rel=2e-3)
    assert s["max"] == pytest.approx(100_000, rel=2e-3)


def test_ratio_of_p99s_and_its_edge_cases():
    fast = summarize(histogram_of(np.full(1000, 20_000)))    # 20 us
    slow = summarize(histogram_of(np.full(1000, 30_000)))    # 30 us
    assert ratio(slow, fast) == pytest.approx(1.5, rel=2e-3)
    assert prof_spread(fast, slow) == prof_spread(slow, fast) == pytest.approx(1.5, rel=2e-3)
    assert prof_spread(fast, fast) == pytest.approx(1.0)
    assert prof_spread(fast, {}) is None
    assert ratio(slow, {}) is None
    assert ratio(slow, {"p99": 0.0}) is None
    assert summarize(histogram_of(np.zeros(0)))["count"] == 0


@pytest.mark.realtime
def test_a_short_profile_prints_every_figure(tmp_path, capsys):
    hgrm, png = tmp_path / "l.hgrm", tmp_path / "l.png"
    assert main(["profile", "--duration", "2", "--rate", "500", "--json", "--hgrm", str(hgrm), "--plot", str(png)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["kernel"]["loop_call_ns"] > 0 and r["kernel"]["njit_floor_ns"] > 0
    for key in ("without_rt", "with_rt_sleep", "with_rt_spin"):
        assert r["wakeup_lateness_us"][key]["count"] > 0
    assert r["wake"] == "spin"  # the shipped rig configuration is the default
    assert set(r["wakeup_cpu_percent"]) >= {"plain", "sleep", "spin"}
    assert all(v >= 0 for v in r["wakeup_overruns"].values()) and set(r["wakeup_overruns"]) == set(r["wakeup_cpu_percent"])
    for key in ("sync_to_command", "sync_to_sensor", "raw_ping_pong"):
        assert r["io_us"][key]["count"] > 0 and r["io_us"][key]["p99"] >= r["io_us"][key]["p50"]
    io = r["io_us"]
    # the law ran in the measured window (the minimal responder holds the rig upright), and
    # over the pty the SENSORs were decided on as read
    assert 0 < io["law_cycles"] <= io["loop_cycles"] and 0 < io["decided_on_read"] <= io["loop_cycles"]
    assert "steal_s" in r["context"] and "preemption" in r["context"]
    assert set(r["ratios"]) >= {"wakeup_p99_vs_cyclictest", "sync_to_command_p99_vs_raw_ping_pong"}
    assert r["ratios"]["sync_to_command_p99_vs_raw_ping_pong"] is not None
    assert r["ratios"]["noise_floor"]["raw_ping_pong_halves_p99_spread"] >= 1.0
    assert "Percentile" in hgrm.read_text() and png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.realtime
def test_profile_over_udp_multicast_in_its_own_namespace(tmp_path):
    """A subprocess: the profile moves itself into a fresh network namespace."""
    import os
    import subprocess
    import sys

    if os.geteuid() != 0:
        pytest.skip("a private network namespace needs root")
    out = subprocess.run([sys.executable, "-m", "rtctl.cli", "profile", "--duration", "2", "--rate", "500",
                          "--transport", "udp_multicast", "--no-rt", "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    assert "udp_multicast" in r["io_us"]["transport"]
    assert r["io_us"]["sync_to_command"]["count"] > 0 and r["io_us"]["raw_ping_pong"]["count"] > 0


@pytest.mark.realtime
def test_profile_against_the_hil_rig(tmp_path):
    """--target hil: the I/O figures come from the whole simulated rig in its own process."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "rtctl.cli", "profile", "--duration", "2", "--rate", "500",
                          "--target", "hil", "--no-rt", "--json"], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout)
    assert r["io_us"]["target"] == "hil" and "HIL rig" in r["io_us"]["transport"]
    assert r["io_us"]["sync_to_command"]["count"] > 0 and r["io_us"]["raw_ping_pong"]["count"] > 0
    assert r["io_us"]["blocks"] >= 2


def test_interleaving_gives_every_block_its_share(monkeypatch):
    """The raw ping-pong and the loop alternate over the same link, block by block."""
    from rtctl.profile import roundtrip

    calls = []

    class FakeLoop:
        def __init__(self, cfg, link):
            self.link = link
            # every loop block writes 10 rows; a row's SYNC->COMMAND is its position in its block
            data = np.zeros((40, 4))
            data[:, 1] = np.tile(np.arange(10.0), 4)
            data[:, 3] = np.where(data[:, 1] >= 7, 3.0, 2.0)  # the law runs (RUNNING) in the last 3 rows of a block
            self.ring = type("R", (), {"head": 0, "rows": 40, "data": data,
                                       "index": {"sensor_latency_us": 0, "sync_to_command_us": 1, "lateness_us": 2,
                                                 "mode": 3}})()
            self.counters = type("C", (), {"overruns": 0, "sensors_missing": 0, "decided_on_read": 33,
                                           "cycles": 40})()

        def handshake(self):
            calls.append("hello")

        def arm(self):
            calls.append("arm")

        def start(self):
            calls.append("start")

        def run(self, duration_s):
            calls.append(("loop", round(duration_s, 3)))
            self.ring.head += 10

        def stop(self):
            calls.append("stop")

    class FakeLink:
        def close(self):
            calls.append("close")

    monkeypatch.setattr("rtctl.runtime.loop.ControlLoop", FakeLoop)
    monkeypatch.setattr("rtctl.runtime.link.open_link", lambda transport, node: FakeLink())
    monkeypatch.setattr(roundtrip, "raw_ping_pong", lambda link, rate, cycles, wait: (calls.append(("raw", cycles)),
                                                                           np.full(cycles, 1000))[1])
    from rtctl.config import RigConfig

    io = roundtrip.interleaved_io(RigConfig(), duration_s=0.8, blocks=4)
    assert calls[0] == "hello" and calls[-1] == "close"
    body = calls[1:-1]
    assert body == [("raw", 100), "arm", "start", ("loop", 0.1), "stop"] * 4
    assert io["law_cycles"] == 4 * 3 and io["decided_on_read"] == 33 and io["cycles"] == 40
    # the first WARMUP_CYCLES of every block, raw and loop, are kept apart
    w = roundtrip.WARMUP_CYCLES
    assert len(io["raw_ns"]) == 4 * (100 - w) and len(io["raw_warmup_ns"]) == 4 * w
    assert sorted(set(io["sync_to_command_warmup_ns"] / 1e3)) == list(range(w))
    assert sorted(set(io["sync_to_command_ns"] / 1e3)) == list(range(w, 10))
    assert len(io["sync_to_command_ns"]) == 4 * (10 - w)
    even, odd = io["raw_halves_ns"]  # blocks 0 and 2 against 1 and 3: the baseline's own noise floor
    assert len(even) == len(odd) == 2 * (100 - w)


def test_raw_ping_pong_counts_only_the_reply_to_its_own_sync():
    """A late SENSOR (from the loop's block, or a reply that missed its period) must not
    pass for the next SYNC's reply: it would read as a round trip of a few microseconds."""
    import os
    import tty

    import firmware_protocol as fp
    from rtctl.profile.roundtrip import raw_ping_pong_serial

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    try:
        def sensor(cycle):
            return fp.encode_serial(fp.Sensor(cycle=cycle, cart_counts=0, pend_counts=0, driver_time_us=0,
                                              state=fp.DriverState.IDLE, command_missed=False,
                                              watchdog_armed=False))
        os.write(master, sensor(3000) + sensor(1))  # stale, and one for the second SYNC before it is sent
        out = raw_ping_pong_serial(slave, rate_hz=500.0, cycles=4)  # nobody answers
        assert list(out) == [-1, -1, -1, -1]
    finally:
        os.close(master)
        os.close(slave)


def test_a_stall_is_one_late_wake_up_as_in_cyclictest(monkeypatch):
    """After a wake-up past the next deadlines, those deadlines are skipped (cyclictest's
    rule), not each woken for at once: a 10 ms stall at 1 kHz is one late sample, not ten."""
    from rtctl.profile import wakeup

    clock = {"now": 0, "sleeps": 0}

    def fake_sleep(deadline_ns):
        clock["sleeps"] += 1
        late = 10_000_000 if clock["sleeps"] == 3 else 10_000  # the third wake-up comes 10 ms late
        clock["now"] = max(clock["now"], deadline_ns + late)

    monkeypatch.setattr(wakeup, "sleep_until_ns", fake_sleep)
    monkeypatch.setattr(wakeup, "monotonic_ns", lambda: clock["now"])
    out = wakeup.wakeup_lateness(1000.0, 0.02)
    assert len(out) == 20
    assert sorted(out)[-2:] == [10_000, 10_000_000]  # one stall sample; every other wake-up 10 us late
    assert np.count_nonzero(out > 1_000_000) == 1
