"""The codecs on the real transports the runtime uses: a python-can bus and a pseudo-terminal via pyserial."""

from __future__ import annotations

import os
import random
import select
import tty

import can
import pytest
import serial

from firmware_protocol import (
    ALL_MESSAGE_TYPES,
    Command,
    DriverState,
    Sensor,
    SerialStreamDecoder,
    Sync,
    decode_can,
    encode_can,
    encode_serial,
)
from tests.protocol_reference import SequenceKind, SequenceTracker
from tests.strategies import random_message

RECV_TIMEOUT_S = 5.0  # generous: only bounds a hang, never asserted on


@pytest.fixture
def bus_pair():
    channel = f"fp-test-{os.getpid()}-{random.random()}"
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    driver = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    yield host, driver
    host.shutdown()
    driver.shutdown()


def _recv(bus: can.BusABC) -> can.Message:
    frame = bus.recv(timeout=RECV_TIMEOUT_S)
    assert frame is not None, "frame not delivered"
    return frame


def test_control_cycles_over_a_python_can_bus(bus_pair):
    host, driver = bus_pair
    node = 5
    host_tracker, driver_tracker = SequenceTracker(), SequenceTracker()
    for k in range(65530, 65540):  # through the counter wrap
        cycle = k % 65536
        host.send(encode_can(Sync(cycle=cycle), node))
        got_node, sync = decode_can(_recv(driver))
        assert (got_node, sync) == (node, Sync(cycle))
        driver.send(encode_can(Sensor(sync.cycle, k - 65535, -k % 2048, k * 1000 % 4096,
                                      DriverState.ENABLED, False, True), node))
        _, sensor = decode_can(_recv(host))
        assert host_tracker.observe(sensor.cycle).kind in (SequenceKind.FIRST, SequenceKind.IN_ORDER)
        host.send(encode_can(Command(cycle=sensor.cycle, force=-0.5), node))
        _, command = decode_can(_recv(driver))
        assert command == Command(cycle, -0.5)
        assert driver_tracker.observe(command.cycle).kind in (SequenceKind.FIRST, SequenceKind.IN_ORDER)
    assert host_tracker.lost == driver_tracker.lost == 0


def test_every_message_type_crosses_the_bus_for_several_nodes(bus_pair):
    host, driver = bus_pair
    rng = random.Random(11)
    sent = [(node, random_message(rng, cls)) for cls in ALL_MESSAGE_TYPES for node in (0, 1, 63)]
    for node, msg in sent:
        host.send(encode_can(msg, node))
    assert [decode_can(_recv(driver)) for _ in sent] == sent


@pytest.fixture
def pty_port():
    master, slave = os.openpty()
    tty.setraw(master)  # no line discipline on our end either
    port = serial.Serial(os.ttyname(slave), baudrate=1_000_000, timeout=RECV_TIMEOUT_S)
    yield master, port
    port.close()
    os.close(slave)
    os.close(master)


def _read_master(master: int, size: int) -> bytes:
    data = b""
    while len(data) < size:
        ready, _, _ = select.select([master], [], [], RECV_TIMEOUT_S)
        assert ready, "pty delivered nothing"
        data += os.read(master, size - len(data))
    return data


def test_frames_cross_a_pseudo_terminal_both_ways(pty_port):
    master, port = pty_port
    rng = random.Random(12)
    messages = [(rng.randint(0, 63), random_message(rng, cls)) for cls in ALL_MESSAGE_TYPES for _ in range(20)]
    wire = b"".join(encode_serial(msg, node) for node, msg in messages)

    # "Driver" (master side) to host (pyserial): arbitrary read sizes exercise reassembly.
    os.write(master, wire)
    decoder = SerialStreamDecoder()
    received = []
    while len(received) < len(messages):
        # Never ask for more than is waiting: pyserial would block until its timeout.
        chunk = port.read(min(rng.randint(1, 40), max(port.in_waiting, 1)))
        assert chunk, "serial read timed out"
        received.extend(decoder.feed(chunk))
    assert received == messages
    assert decoder.stats.rejected == 0

    # Host (pyserial) to "driver": every byte value, including 0x0d/0x11/0x13, arrives untouched.
    port.write(wire)
    port.flush()
    assert _read_master(master, len(wire)) == wire


def test_pty_line_noise_is_survived(pty_port):
    master, port = pty_port
    good = encode_serial(Sync(cycle=42))
    os.write(master, b"\xde\xad\x00\xbe\xef" + good + b"\x01\x02" + good)
    decoder = SerialStreamDecoder()
    received = []
    while len(received) < 2:
        chunk = port.read(port.in_waiting or 1)
        assert chunk, "serial read timed out"
        received.extend(decoder.feed(chunk))
    assert [msg for _, msg in received] == [Sync(42), Sync(42)]
    # b"\xde\xad", b"\xbe\xef" and b"\x01\x02" are each delimited: three rejected frames.
    assert decoder.stats.framing_errors == 3 and decoder.stats.rejected == 3
