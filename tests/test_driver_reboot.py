"""A driver that reboots on the bus (its power, its reset line, a CAN rig restarted): the
daemon introduces it again (HELLO, watchdog, limits) before anything is enabled, `arm`
answers only once the driver says ENABLED, and `reset` after a reboot recovers without a
restart of the daemon. In this process, against the minimal responder on python-can's
``virtual`` bus; the HIL rig's reboot is in tests/test_bench_reboot.py."""

from __future__ import annotations

import uuid

import can
import pytest

import firmware_protocol as fp
from rtctl.config import config_from_mapping
from rtctl.responder import MinimalResponder
from rtctl.runtime.link import CanLink
from rtctl.runtime.loop import ControlLoop, HandshakeError, Mode
from rtctl.runtime.modes import CommandRefused


def _config(channel: str, tmp_path, **encoders):
    return config_from_mapping({"transport": {"interface": "virtual", "channel": channel},
                                "controller": {"gains": "tuned"},
                                "loop": {"rate_hz": 200.0, "max_missed_sensors": 1000,
                                         "overrun_bucket_capacity": 1e6},
                                "encoders": encoders,
                                "telemetry": {"path": str(tmp_path / "runs"), "ring_rows": 4096}})


@pytest.fixture
def rig(tmp_path):
    channel = f"test-{uuid.uuid4().hex}"
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel), pend_counts=3)
    serving = responder.start_thread()
    link = CanLink(_config(channel, tmp_path).transport, 0, bus=can.Bus(interface="virtual", channel=channel))
    loop = ControlLoop(_config(channel, tmp_path), link)
    events: list[str] = []
    loop.on_event = events.append
    loop.handshake()
    yield loop, responder, events
    responder.stop()
    serving.join(2.0)
    link.close()
    responder.bus.shutdown()


def _balancing(loop: ControlLoop) -> None:
    loop.command("arm")
    loop.run(duration_s=0.05)
    loop.command("start")
    loop.run(duration_s=0.3, should_stop=lambda: loop.mode == Mode.RUNNING)
    assert loop.mode == Mode.RUNNING


def _idle_until(loop: ControlLoop, predicate, seconds: float = 3.0) -> None:
    for _ in range(int(seconds / 0.02)):
        if predicate():
            return
        loop.listen(0.02)
    raise AssertionError("not within the time")


def _later(loop: ControlLoop) -> None:
    """A reboot's announcement comes long after our HELLO (an answer to one does not count)."""
    loop.hello_ns -= 2_000_000_000


def test_a_reboot_while_balancing_trips_and_reset_then_arm_recovers_without_a_restart(rig):
    loop, responder, events = rig
    _balancing(loop)
    _later(loop)
    responder.reboot()
    loop.run(duration_s=0.5)
    assert loop.mode == Mode.FAULT and "driver rebooted" in loop.supervisor.fault.reason
    _idle_until(loop, lambda: not loop.driver.reintroduce)  # introduced again while the loop idles
    assert any("introduced again:" in e for e in events), events
    loop.command("reset")
    loop.command("arm")
    assert loop.mode == Mode.ARMED and responder.state == fp.DriverState.ENABLED
    loop.run(duration_s=0.05)
    loop.command("start")
    loop.run(duration_s=0.3, should_stop=lambda: loop.mode == Mode.RUNNING)
    assert loop.mode == Mode.RUNNING and loop.supervisor.fault is None


def test_a_reboot_while_idle_is_introduced_again_before_arm(rig):
    loop, responder, events = rig
    _later(loop)
    responder.reboot()
    _idle_until(loop, lambda: any("introduced again:" in e for e in events))
    assert not loop.driver.reintroduce
    assert loop.mode == Mode.IDLE and loop.supervisor.fault is None  # nothing was driving: no trip
    loop.command("arm")
    assert loop.mode == Mode.ARMED and responder.state == fp.DriverState.ENABLED


def test_arm_is_refused_with_the_driver_s_reason_while_it_ignores_enable(rig):
    """A driver that lost its handshake without our hearing its announcement (the frames
    lost on the bus) ignores ENABLE: `arm` says so instead of 'ok: ARMED', and the daemon
    introduces it again, after which `arm` works."""
    loop, responder, events = rig
    responder.reboot(announce=False)
    with pytest.raises(CommandRefused, match=r"arm refused: the driver rebooted \(its STATUS says no HELLO since it "
                                             r"started\); it is introduced again before arming"):
        loop.command("arm")
    assert loop.mode == Mode.IDLE and responder.state == fp.DriverState.IDLE
    _idle_until(loop, lambda: not loop.driver.reintroduce)
    loop.command("arm")
    assert loop.mode == Mode.ARMED


def test_arm_before_the_rebooted_driver_answers_is_refused_naming_why(rig):
    loop, responder, events = rig
    _later(loop)
    responder.silent_hello = True  # it rebooted and does not answer HELLO (yet)
    responder.reboot()
    _idle_until(loop, lambda: loop.driver.reintroduce_error != "")
    with pytest.raises(CommandRefused, match=r"arm refused: the driver rebooted \(it sent VERSION_REPORT unasked\) "
                                             r"and is not introduced again yet: no VERSION_REPORT"):
        loop.command("arm")
    responder.silent_hello = False
    _idle_until(loop, lambda: not loop.driver.reintroduce)
    loop.command("arm")
    assert loop.mode == Mode.ARMED


def test_an_encoder_resolution_the_driver_does_not_count_is_refused_at_the_handshake(tmp_path):
    channel = f"test-{uuid.uuid4().hex}"
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel))  # counts 2048 a turn
    serving = responder.start_thread()
    cfg = _config(channel, tmp_path, pend_counts_per_rev=4096)
    link = CanLink(cfg.transport, 0, bus=can.Bus(interface="virtual", channel=channel))
    try:
        loop = ControlLoop(cfg, link)
        with pytest.raises(HandshakeError, match=r"the driver counts 2048 per pendulum revolution, the rig config "
                                                 r"says 4096 \(encoders.pend_counts_per_rev\)"):
            loop.handshake()
        assert responder.state == fp.DriverState.IDLE
    finally:
        responder.stop()
        serving.join(2.0)
        link.close()
        responder.bus.shutdown()


def test_arm_is_refused_naming_the_driver_s_state_when_it_does_not_enable(rig):
    loop, responder, events = rig
    responder.state = fp.DriverState.FAULT  # a fault the driver latched on its own (its e-stop input, say)
    with pytest.raises(CommandRefused, match="arm refused: the driver reports FAULT, not ENABLED"):
        loop.command("arm")
    assert loop.mode == Mode.IDLE and not loop.cycling  # nothing cycles, nothing is commanded


def test_a_fault_status_sent_before_the_enable_is_not_taken_for_its_answer(rig):
    """reset then arm at once on a loaded machine: a STATUS the driver sent while still in
    FAULT (a heartbeat, its answer to the e-stop) can reach the loop after arm's ENABLE went
    out. The loop waits for the answer to ENABLE instead of refusing on the stale one."""
    loop, responder, events = rig
    loop.command("estop")
    _idle_until(loop, lambda: responder.state == fp.DriverState.FAULT)
    stale = responder.status()
    assert stale.state == fp.DriverState.FAULT
    loop.command("reset")
    _idle_until(loop, lambda: responder.state == fp.DriverState.IDLE)
    responder.bus.send(fp.encode_can(stale, 0))  # queued ahead of the answer to ENABLE
    loop.command("arm")
    assert loop.mode == Mode.ARMED and responder.state == fp.DriverState.ENABLED


def test_an_autostart_the_driver_refuses_ends_a_batch_run_with_the_reason(tmp_path):
    """--autostart --no-socket with a driver that will not enable: nobody can arm it by
    hand, so the run ends at once, its summary saying why (exit 1), with no traceback."""
    from rtctl.runtime.daemon import Daemon

    channel = f"test-{uuid.uuid4().hex}"
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel))
    serving = responder.start_thread()
    responder.state = fp.DriverState.FAULT
    cfg = config_from_mapping({"transport": {"interface": "virtual", "channel": channel},
                               "telemetry": {"path": str(tmp_path / "runs")},
                               "daemon": {"socket": str(tmp_path / "rtctl.sock")}})
    try:
        daemon = Daemon(cfg, say=lambda text: None,
                        link_factory=lambda t, n: CanLink(t, n, bus=can.Bus(interface="virtual", channel=channel)))
        summary = daemon.serve(autostart=True, duration_s=30.0, with_socket=False)
    finally:
        responder.stop()
        serving.join(2.0)
        responder.bus.shutdown()
    assert summary["mode"] == "IDLE" and summary["counters"]["cycles"] == 0
    assert summary["problems"] == ["autostart: arm refused: the driver reports FAULT, not ENABLED"]
