"""The control loop's own logic over a real python-can bus (the in-process
``virtual`` interface) against the minimal responder: handshake, cycling,
telemetry without gaps, the supervisor's stops, no memory growth per cycle."""

import gc
import os
import time
import tracemalloc
import tty
import uuid

import can
import numpy as np
import pytest

import firmware_protocol as fp
from rtctl.config import ConfigError, config_from_mapping, load_config
from rtctl.runtime.link import CanLink, SerialLink
from rtctl.runtime.loop import ControlLoop, Mode
from rtctl.responder import MinimalResponder
from rtctl.runtime.telemetry import TelemetryWriter, load
from tests.wall_clock import LOGIC_NOT_TIMING


@pytest.fixture(params=["can", "serial"])
def rig(request, tmp_path):
    """The loop against the minimal responder in a thread: over the in-process python-can
    ``virtual`` bus (the SENSOR decoded to values, then decided), or over a real pty (the
    SENSOR's bytes decided on in one compiled call)."""
    import serial

    loop_cfg = {"rate_hz": 500.0, "max_missed_sensors": 20}
    common = {"controller": {"gains": "tuned"}, "telemetry": {"path": str(tmp_path / "run"), "ring_rows": 4096},
              "loop": loop_cfg}
    if request.param == "can":
        channel = f"test-{uuid.uuid4().hex}"
        cfg = config_from_mapping({"transport": {"interface": "virtual", "channel": channel}, **common})
        responder = MinimalResponder(can.Bus(interface="virtual", channel=channel))
        link = CanLink(cfg.transport, cfg.rig.node_id, bus=can.Bus(interface="virtual", channel=channel))
        closers = [link.close, responder.bus.shutdown]
    else:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        cfg = config_from_mapping({"transport": {"kind": "serial", "interface": "serial",
                                                 "device": os.ttyname(slave)}, **common})
        responder = MinimalResponder(fd=master)
        link = SerialLink(cfg.transport, cfg.rig.node_id,
                          port=serial.Serial(os.ttyname(slave), 1_000_000, timeout=0))
        closers = [link.close, lambda: os.close(master), lambda: os.close(slave)]
    serving = responder.start_thread()
    loop = ControlLoop(cfg, link)
    yield cfg, loop, responder
    responder.stop()
    # Before the descriptors close: a thread still in select() on a closed pty's number
    # would read from the next test's pty that reuses it, stealing its bytes.
    serving.join(timeout=2.0)
    assert not serving.is_alive()
    for close in closers:
        close()


def _decided_as_the_transport_allows(loop: ControlLoop) -> None:
    """On either transport nearly every SENSOR is decided on straight from the read, the
    COMMAND written by the link in the same call."""
    counters = loop.counters
    assert counters.decided_on_read >= 0.8 * (counters.cycles - counters.sensors_missing)


def test_handshake_then_armed_cycles_with_zero_force(rig):
    cfg, loop, responder = rig
    loop.handshake()
    loop.arm()
    loop.run(duration_s=0.5)
    assert loop.mode == Mode.ARMED
    assert loop.counters.cycles >= 200
    assert loop.counters.sensors_missing <= loop.counters.cycles // 10
    assert responder.commands and all(f == 0.0 for f in responder.commands)
    _decided_as_the_transport_allows(loop)


def test_a_spinning_loop_rehearses_its_cycle_once_a_cycle(rig):
    import dataclasses

    cfg, loop, responder = rig
    loop.cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, wake="spin", spin_us=100.0))
    # it judges the rehearsals, not the timing: a loaded machine's missed SENSORs or overruns
    # must not trip it (CI's did: FAULT instead of RUNNING)
    loop.supervisor.max_missed = LOGIC_NOT_TIMING["max_missed_sensors"]
    loop.supervisor.bucket_capacity = LOGIC_NOT_TIMING["overrun_bucket_capacity"]
    rehearsals = []
    real = loop.decision.rehearse
    loop.decision.rehearse = lambda: (rehearsals.append(1), real())
    loop.handshake()
    loop.arm()
    loop.start()
    loop.run(duration_s=0.4)
    # the rehearsals left the real cycle alone: it caught and balances
    assert loop.mode == Mode.RUNNING, loop.supervisor.fault
    assert abs(len(rehearsals) - loop.counters.cycles) <= 1
    _decided_as_the_transport_allows(loop)


def test_telemetry_has_every_cycle(rig):
    cfg, loop, _ = rig
    writer = TelemetryWriter(loop.ring, cfg.telemetry.path)
    writer.start()
    loop.handshake()
    loop.arm()
    loop.run(duration_s=0.4)
    files = writer.stop()
    log = load(files["npz"])
    assert len(log["cycle"]) == loop.counters.cycles
    assert np.array_equal(log["cycle"], np.arange(loop.counters.cycles))


def test_missing_sensor_trips_a_latched_fault(rig):
    cfg, loop, responder = rig
    loop.handshake()
    loop.arm()
    loop.run(duration_s=0.1)
    responder.silent = True
    loop.run(duration_s=1.0)
    assert loop.mode == Mode.FAULT
    assert "SENSOR missing" in loop.supervisor.fault.reason
    with pytest.raises(RuntimeError, match="reset the fault first"):
        loop.arm()
    loop.reset()
    assert loop.mode == Mode.IDLE and loop.supervisor.fault is None


def test_pendulum_outside_the_window_stops_the_balancing(rig):
    cfg, loop, responder = rig
    responder.pend_counts = 200  # 0.61 rad: far outside the 0.12 rad catch window
    loop.handshake()
    loop.arm()
    loop.start()
    loop.run(duration_s=0.2)
    assert loop.mode == Mode.CATCHING  # never caught: the pendulum is far from upright
    responder.pend_counts = 10         # 0.03 rad: caught once the estimated rate of that jump decays
    loop.run(duration_s=3.0, should_stop=lambda: loop.mode == Mode.RUNNING)
    assert loop.mode == Mode.RUNNING
    responder.pend_counts = 250        # 0.77 rad: out of the window while balancing
    loop.run(duration_s=0.5)
    assert loop.mode == Mode.FAULT and "outside the window" in loop.supervisor.fault.reason
    # the safe stop disabled the driver (the responder's thread handles it a moment later)
    give_up = time.monotonic() + 2.0
    while responder.state == fp.DriverState.ENABLED and time.monotonic() < give_up:
        time.sleep(0.01)
    assert responder.state != fp.DriverState.ENABLED
    assert any(f != 0.0 for f in responder.commands)  # the law did act while it balanced
    _decided_as_the_transport_allows(loop)


@pytest.fixture
def pty_loop(tmp_path):
    """The loop in this process, the responder in another one, over a real pty with pyserial."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "rtctl.responder"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    path = proc.stdout.readline().strip()
    cfg = config_from_mapping({
        "transport": {"kind": "serial", "interface": "serial", "device": path, "baudrate": 1_000_000},
        "telemetry": {"path": str(tmp_path / "run"), "ring_rows": 8192},
        "loop": {"rate_hz": 500.0, **LOGIC_NOT_TIMING},
    })
    from rtctl.runtime.link import open_link

    link = open_link(cfg.transport, 0)
    loop = ControlLoop(cfg, link)
    yield loop
    link.close()
    proc.stdin.close()
    proc.wait(timeout=5)


@pytest.mark.heavy
def test_the_cycle_does_not_grow_memory(pty_loop):
    """Live memory after thousands of cycles is what it was after the first thousand
    (frames and messages are freed within their cycle; nothing accumulates)."""
    loop = pty_loop
    loop.handshake()
    loop.arm()
    loop.run(duration_s=0.3)  # warm up: compiled paths, caches, unwrappers
    tracemalloc.start()
    loop.run(duration_s=1.0)
    gc.collect()
    early = tracemalloc.take_snapshot()
    cycles_before = loop.counters.cycles
    # counted in cycles, not seconds: a loaded machine (and tracemalloc) slows the wall-clock loop
    loop.run(duration_s=60.0, should_stop=lambda: loop.counters.cycles - cycles_before >= 1500)
    gc.collect()
    late = tracemalloc.take_snapshot()
    tracemalloc.stop()
    cycles = loop.counters.cycles - cycles_before
    growth = sum(stat.size_diff for stat in late.compare_to(early, "filename"))
    assert cycles >= 1000
    assert growth / cycles < 4, f"{growth} bytes over {cycles} cycles"


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="loop.rate_hz"):
        config_from_mapping({"loop": {"rate_hz": 1e6}})
    with pytest.raises(ConfigError, match="unknown key loop.rat_hz"):
        config_from_mapping({"loop": {"rat_hz": 100}})
    with pytest.raises(ConfigError, match="rig.plant must be one of"):
        config_from_mapping({"rig": {"plant": "vtol"}})  # three coordinates, two inputs: not this rig
    with pytest.raises(ConfigError, match="unknown section"):
        config_from_mapping({"lop": {}})
    with pytest.raises(ConfigError, match="setpoint must be inside"):
        config_from_mapping({"reference": {"setpoint": 0.5}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop\nrate_hz = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_rtctl_plot_draws_a_telemetry_log(rig, tmp_path):
    from rtctl.plot import plot_log

    cfg, loop, _ = rig
    writer = TelemetryWriter(loop.ring, cfg.telemetry.path)
    writer.start()
    loop.handshake()
    loop.arm()
    loop.run(duration_s=0.3)
    files = writer.stop()
    out = plot_log(files["npz"], str(tmp_path / "run.png"))
    assert open(out, "rb").read(4) == b"\x89PNG"
    with pytest.raises(FileNotFoundError, match="no telemetry"):
        plot_log(str(tmp_path / "missing.npz"), str(tmp_path / "x.png"))
