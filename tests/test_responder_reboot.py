"""The minimal responder reports its encoders and reboots like the HIL's driver: on
python-can's in-process ``virtual`` bus and on a real pty, a test-side host on the other end."""

from __future__ import annotations

import os
import select
import time
import tty
import uuid

import can
import pytest

import firmware_protocol as fp
from firmware_protocol.dbc import PROTOCOL_VERSION
from rtctl.responder import MinimalResponder

TIMEOUT_S = 2.0  # bounds a hang only


class Host:
    """The host's end of a virtual bus: send a message, collect the driver's frames."""

    def __init__(self, responder_kwargs: dict) -> None:
        channel = f"test-{uuid.uuid4().hex}"
        self.responder = MinimalResponder(can.Bus(interface="virtual", channel=channel), **responder_kwargs)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.thread = self.responder.start_thread()

    def send(self, msg: fp.Message) -> None:
        self.bus.send(fp.encode_can(msg))

    def receive(self, count: int) -> list[fp.Message]:
        out, end = [], time.monotonic() + TIMEOUT_S
        while len(out) < count and time.monotonic() < end:
            frame = self.bus.recv(timeout=0.05)
            if frame is not None:
                out.append(fp.decode_can(frame)[1])
        return out

    def quiet(self, seconds: float = 0.15) -> list[fp.Message]:
        """Whatever the driver sends within ``seconds`` (nothing, if it is silent)."""
        out, end = [], time.monotonic() + seconds
        while (remaining := end - time.monotonic()) > 0:
            frame = self.bus.recv(timeout=remaining)
            if frame is not None:
                out.append(fp.decode_can(frame)[1])
        return out

    def ask(self, msg: fp.Message, count: int) -> list[fp.Message]:
        self.send(msg)
        return self.receive(count)

    def close(self) -> None:
        self.responder.stop()
        self.thread.join(TIMEOUT_S)
        self.bus.shutdown()
        self.responder.bus.shutdown()


@pytest.fixture
def host():
    made = []

    def make(**kwargs) -> Host:
        made.append(Host(kwargs))
        return made[-1]

    yield make
    for h in made:
        h.close()


def _enable(host: Host) -> fp.Status:
    (status,) = host.ask(fp.Control(fp.ControlRequest.ENABLE), 1)
    return status


def test_hello_is_answered_with_the_version_and_the_encoders_it_was_given(host):
    h = host(cart_counts_per_m=32594.9, pend_counts_per_rev=4096)
    version, encoders = h.ask(fp.host_hello(), 2)
    assert (version.protocol_major, version.protocol_minor) == PROTOCOL_VERSION
    assert encoders == fp.EncoderReport(32594.9, 4096)
    default = host()
    assert default.ask(fp.host_hello(), 2)[1] == fp.EncoderReport(51200.0, 2048)  # the rig config's defaults


def test_enable_waits_for_a_hello_as_the_firmware_does(host):
    h = host()
    refused = _enable(h)
    assert refused.state is fp.DriverState.IDLE and not refused.handshake_ok
    h.ask(fp.host_hello(), 2)
    accepted = _enable(h)
    assert accepted.state is fp.DriverState.ENABLED and accepted.handshake_ok


def test_a_reboot_announces_itself_forgets_the_handshake_and_the_config_and_restarts_the_counts(host):
    h = host(cart_counts=1234, pend_counts=3, pend_counts_per_rev=4096)
    h.ask(fp.host_hello(), 2)
    assert h.ask(fp.SetWatchdog(50_000, fp.WatchdogAction.COAST), 1) == [fp.WatchdogConfig(50_000,
                                                                                           fp.WatchdogAction.COAST)]
    assert h.ask(fp.SetLimits(6.0, -25_600, 25_600), 1) == [fp.LimitsConfig(6.0, -25_600, 25_600)]
    assert _enable(h).state is fp.DriverState.ENABLED
    h.responder.reboot()
    announced = h.receive(5)
    assert [type(m) for m in announced] == [fp.VersionReport, fp.EncoderReport, fp.WatchdogConfig, fp.LimitsConfig,
                                            fp.Status]
    assert announced[1] == fp.EncoderReport(51200.0, 4096)
    assert announced[2] == fp.WatchdogConfig(20_000, fp.WatchdogAction.BRAKE)  # the boot defaults again
    assert announced[3] == fp.LimitsConfig(16.5, -32768, 32767)
    assert announced[4].state is fp.DriverState.IDLE and not announced[4].handshake_ok
    (sensor,) = h.ask(fp.Sync(7), 1)
    assert (sensor.cart_counts, sensor.pend_counts, sensor.state) == (0, 0, fp.DriverState.IDLE)
    assert _enable(h).state is fp.DriverState.IDLE  # handshake lost
    h.ask(fp.host_hello(), 2)
    assert _enable(h).state is fp.DriverState.ENABLED
    assert h.responder.reboots == 1


def test_a_reboot_whose_announcements_were_lost_still_ignores_enable(host):
    h = host()
    h.ask(fp.host_hello(), 2)
    h.responder.reboot(announce=False)
    assert h.quiet() == []
    status = _enable(h)
    assert status.state is fp.DriverState.IDLE and not status.handshake_ok


def test_a_driver_still_booting_does_not_answer_hello_but_announces_its_reboot(host):
    h = host()
    h.responder.silent_hello = True
    h.send(fp.host_hello())
    assert h.quiet() == []
    h.responder.reboot()
    assert [type(m) for m in h.receive(5)][:2] == [fp.VersionReport, fp.EncoderReport]


def test_reset_fault_leaves_an_enabled_driver_enabled_and_clears_an_estop(host):
    h = host()
    h.ask(fp.host_hello(), 2)
    _enable(h)
    (status,) = h.ask(fp.Control(fp.ControlRequest.RESET_FAULT), 1)
    assert status.state is fp.DriverState.ENABLED  # nothing to reset
    (status,) = h.ask(fp.EStop(), 1)
    assert status.state is fp.DriverState.FAULT and status.faults == fp.FaultFlags.ESTOP_COMMAND
    (status,) = h.ask(fp.Control(fp.ControlRequest.RESET_FAULT), 1)
    assert status.state is fp.DriverState.IDLE and status.faults == fp.FaultFlags.NONE


def test_the_reboot_announcements_cross_a_pty_as_serial_frames():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    responder = MinimalResponder(fd=master, pend_counts_per_rev=4096)
    thread = responder.start_thread()
    decoder = fp.SerialStreamDecoder()
    try:
        responder.reboot()
        got: list[fp.Message] = []
        end = time.monotonic() + TIMEOUT_S
        while len(got) < 5 and time.monotonic() < end:
            if select.select([slave], [], [], 0.05)[0]:
                got += [msg for _, msg in decoder.feed(os.read(slave, 4096))]
        assert [type(m) for m in got] == [fp.VersionReport, fp.EncoderReport, fp.WatchdogConfig, fp.LimitsConfig,
                                          fp.Status]
        assert got[1] == fp.EncoderReport(51200.0, 4096)
    finally:
        responder.stop()
        thread.join(TIMEOUT_S)
        os.close(slave)
        os.close(master)
