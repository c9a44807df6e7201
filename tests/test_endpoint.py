"""The one receive loop (firmware_protocol.endpoint) on both its backends, both sides of the
wire: each side hands over only the other side's messages for its node, counts the rest by
kind, and waits no longer than its timeout. A real pty and real python-can buses."""

from __future__ import annotations

import os
import time
import tty
import uuid

import can
import pytest

import firmware_protocol as fp
from firmware_protocol.endpoint import BusEndpoint, FdEndpoint

NODE = 2
SYNC = fp.Sync(cycle=9)
SENSOR = fp.Sensor(cycle=9, cart_counts=-5, pend_counts=1024, driver_time_us=17, state=fp.DriverState.ENABLED,
                   command_missed=False, watchdog_armed=True)
STATUS = fp.Status(state=fp.DriverState.IDLE, watchdog_armed=False, watchdog_action=fp.WatchdogAction.BRAKE,
                   handshake_ok=True, faults=fp.FaultFlags(0), last_command_cycle=5, applied_force=0.0,
                   stale_commands=0)


@pytest.fixture
def pty_ends():
    master, slave = os.openpty()
    for fd in (master, slave):
        tty.setraw(fd)
        os.set_blocking(fd, False)
    driver = FdEndpoint(master, NODE, fp.HOST_MESSAGES)
    host = FdEndpoint(slave, NODE, fp.DRIVER_MESSAGES)
    yield host, driver
    os.close(master)
    os.close(slave)


@pytest.fixture
def bus_ends():
    channel = f"test-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    host, driver = BusEndpoint(buses[0], NODE, fp.DRIVER_MESSAGES), BusEndpoint(buses[1], NODE, fp.HOST_MESSAGES)
    yield host, driver, buses[2]
    for bus in buses:
        bus.shutdown()


def test_each_side_of_a_pty_takes_only_the_other_sides_messages_for_its_node(pty_ends):
    host, driver = pty_ends
    host.send(SYNC)
    assert driver.recv(0.5) == SYNC and driver.stats.received == 1
    driver.send(SENSOR)
    driver.send(STATUS)
    assert [host.recv(0.5), host.recv(0.5)] == [SENSOR, STATUS]
    os.write(driver.fd, fp.encode_serial(SENSOR, NODE + 1) + fp.encode_serial(SYNC, NODE))  # another node; a host's
    bad = bytearray(fp.encode_serial(SENSOR, NODE))
    bad[4] ^= 0x01
    os.write(driver.fd, bytes(bad))
    assert host.recv(0.1) is None
    assert host.stats.foreign == 2 and host.stats.malformed == 1 and host.decoder.stats.crc_errors == 1
    assert host.stats.received == 2 and driver.stats.sent == 2 and host.stats.sent == 1


def test_the_express_read_hands_over_a_whole_read_and_what_is_declined_is_decoded(pty_ends):
    host, driver = pty_ends
    frame = fp.encode_serial(SENSOR, NODE)
    driver.send(SENSOR)
    assert host.read(0.5, express=True) == frame
    host.taken()
    assert host.stats.received == 1 and host.decoder.stats.frames == 1
    driver.send(STATUS)
    driver.send(SENSOR)
    time.sleep(0.05)  # both frames in one read
    got = host.read(0.5, express=True)
    assert got == fp.encode_serial(STATUS, NODE) + frame
    host.declined(got)  # two frames: the stream decoder cuts them, each counted once
    assert [host.read(0.5, express=True), host.read(0.5, express=True)] == [STATUS, SENSOR]
    host.declined(b"")  # a cut-out frame declined: already counted, nothing fed again
    assert host.stats.received == 3 and host.pending == type(host.pending)()


def test_each_side_of_a_bus_takes_only_the_other_sides_frames_for_its_node(bus_ends):
    host, driver, other = bus_ends
    host.send(SYNC)
    assert driver.recv(0.5) == SYNC
    driver.send(SENSOR)
    other.send(fp.encode_can(SYNC, NODE))  # a host's frame, as udp_multicast echoes our own: never decoded
    other.send(fp.encode_can(SENSOR, NODE + 1))  # another node's
    other.send(can.Message(arbitration_id=fp.encode_can(STATUS, NODE).arbitration_id, data=b"\x01",
                           is_extended_id=False))  # our id, a length the codec rejects
    assert host.recv(0.5) == SENSOR
    assert host.recv(0.1) is None
    assert host.stats.received == 1 and host.stats.foreign == 2 and host.stats.malformed == 1
    sensor_frame = fp.encode_can(SENSOR, NODE)
    driver.send(SENSOR)
    assert host.read(0.5, express=True) == sensor_frame.data  # the data bytes, for a decision


@pytest.mark.parametrize("ends", ["pty_ends", "bus_ends"])
def test_recv_waits_its_timeout_and_no_longer(ends, request):
    host = request.getfixturevalue(ends)[0]
    t0 = time.monotonic()
    assert host.recv(0.2) is None
    waited = time.monotonic() - t0
    assert 0.19 <= waited < 2.0  # the deadline, not a busy return and not a hang
    assert host.recv(0.0) is None  # a zero timeout polls once
