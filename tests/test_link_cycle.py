"""The link's per-cycle calls (send_sync, read_cycle with taken/declined, write_reply,
send_command) put the same bytes on the wire as the message path, and the loop's read ->
decide -> write (``read_until_decided``) hands every SENSOR of ours to the decision as its
bytes (a serial frame, a CAN frame's data), over a real pty and a real python-can bus,
leaving everything else to the message path."""

from __future__ import annotations

import os
import tty
import uuid

import can
import pytest

import firmware_protocol as fp
from rtctl.config import TransportSection
from rtctl.runtime.cycle_decision import OFFER_DECIDED, OFFER_DECLINED, OFFER_TAKEN
from rtctl.runtime.link import CanLink, SerialLink
from rtctl.runtime.loop import read_until_decided
from rtctl.runtime.realtime import monotonic_ns

NODE = 3
SENSOR = fp.Sensor(cycle=65535, cart_counts=-32768, pend_counts=1234, driver_time_us=4095,
                   state=fp.DriverState.ENABLED, command_missed=True, watchdog_armed=True)
STATUS = fp.Status(state=fp.DriverState.IDLE, watchdog_armed=False, watchdog_action=fp.WatchdogAction.BRAKE,
                   handshake_ok=True, faults=fp.FaultFlags(0), last_command_cycle=5, applied_force=0.0,
                   stale_commands=0)


def _cycle(link, decision, timeout_s: float) -> tuple[bool, list]:
    """One cycle's read -> decide -> write through the loop's own function: whether a
    SENSOR decided it, and the messages read meanwhile."""
    messages: list = []
    decided = read_until_decided(link, decision, monotonic_ns() + int(timeout_s * 1e9), messages.append)
    return decided, messages


class _DecidesOnEverySensor:
    """A decision that checks what it is offered with the library codec (the oracle)
    and decides on every valid SENSOR of ours, answering with ``answer`` (None: nothing
    to write); it declines anything else, as the compiled decision does."""

    def __init__(self, answer: bytes | None = None) -> None:
        self.answer, self.reply, self.sensors, self.offers = answer, None, [], 0

    def _decide(self, decode) -> int:
        self.offers += 1
        try:
            node, msg = decode()
        except fp.ProtocolError:
            return OFFER_DECLINED
        if node != NODE or not isinstance(msg, fp.Sensor):
            return OFFER_DECLINED
        self.sensors.append(msg)
        self.reply = self.answer
        return OFFER_DECIDED

    def offer(self, chunk: bytes | bytearray) -> int:
        if type(chunk) is bytearray:  # CAN data bytes
            return self._offer_payload(chunk)
        if len(chunk) < 3 or chunk[:1] != b"\0" or chunk[-1:] != b"\0" or b"\0" in chunk[1:-1]:
            return OFFER_DECLINED  # not exactly one frame
        return self._decide(lambda: fp.decode_serial_frame(chunk[1:-1]))

    def _offer_payload(self, data: bytearray) -> int:
        sensor_id = fp.encode_can(SENSOR, NODE).arbitration_id
        return self._decide(lambda: fp.decode_can(can.Message(arbitration_id=sensor_id, data=data,
                                                              is_extended_id=False)))


@pytest.fixture
def pty_link():
    import serial

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    port = serial.Serial(os.ttyname(slave), 1_000_000, timeout=0)
    link = SerialLink(TransportSection(kind="serial", interface="serial"), NODE, port=port)
    yield link, master
    link.close()
    os.close(master)
    os.close(slave)


def _read_all(fd: int) -> bytes:
    import select

    out = b""
    while select.select([fd], [], [], 0.05)[0]:
        out += os.read(fd, 4096)
    return out


def test_serial_sync_and_command_bytes_equal_the_message_encoder(pty_link):
    link, master = pty_link
    link.send_sync(40000)
    link.send_command(40000, -6.0)
    assert _read_all(master) == (fp.encode_serial(fp.Sync(cycle=40000), NODE)
                                 + fp.encode_serial(fp.Command(cycle=40000, force=-6.0), NODE))
    assert link.stats.sent == 2
    with pytest.raises(fp.SignalValueError):
        link.send_command(1, 99.0)  # outside the DBC's range: the codec's own error


def test_serial_read_cycle_hands_every_sensor_frame_to_the_decision_and_messages_otherwise(pty_link):
    link, master = pty_link
    decision = _DecidesOnEverySensor()
    frame = fp.encode_serial(SENSOR, NODE)
    os.write(master, frame)  # one whole frame: the read itself is offered
    assert _cycle(link, decision, 0.5) == (True, [])
    assert decision.sensors == [SENSOR] and decision.offers == 1
    assert link.decoder.stats.frames == 1 and link.stats.received == 1
    os.write(master, frame + fp.encode_serial(STATUS, NODE) + frame)  # several: the stream decoder cuts them
    assert [_cycle(link, decision, 0.5) for _ in range(2)] == [(True, []), (True, [STATUS])]
    assert decision.sensors == [SENSOR] * 3 and link.stats.received == 4
    os.write(master, fp.encode_serial(SENSOR, NODE + 1))  # another node's
    bad = bytearray(frame)
    bad[4] ^= 0x01
    os.write(master, bytes(bad))  # CRC wrong
    assert _cycle(link, decision, 0.1) == (False, [])
    assert link.stats.foreign == 1 and link.stats.malformed == 1 and link.decoder.stats.crc_errors == 1
    os.write(master, frame[:6])  # a frame split across two reads: the whole frame is offered
    assert _cycle(link, decision, 0.05) == (False, [])
    os.write(master, frame[6:])
    assert _cycle(link, decision, 0.5) == (True, []) and decision.sensors[-1] == SENSOR
    assert link.recv(0.05) is None


def test_serial_recv_gives_a_sensor_a_cycle_left_behind_as_its_message(pty_link):
    link, master = pty_link
    frame = fp.encode_serial(SENSOR, NODE)
    os.write(master, frame + frame)  # the stream path keeps the second frame's bytes
    assert _cycle(link, _DecidesOnEverySensor(), 0.5) == (True, [])
    assert link.recv(0.5) == SENSOR


class _TakesOnlyCycle:
    """A decision that decides on exactly the one SENSOR frame it waits for (and
    answers it), takes ``older`` without deciding, and declines everything else."""

    def __init__(self, wanted: bytes, answer: bytes | None, older: bytes = b"") -> None:
        self.wanted, self.answer, self.older, self.reply, self.seen = wanted, answer, older, None, []

    def offer(self, chunk: bytes) -> int:
        self.seen.append(chunk)
        self.reply = self.answer if chunk == self.wanted else None
        if chunk == self.wanted:
            return OFFER_DECIDED
        return OFFER_TAKEN if chunk == self.older else OFFER_DECLINED


def test_serial_the_loop_offers_each_read_to_the_decision_and_writes_its_reply(pty_link):
    link, master = pty_link
    frame = fp.encode_serial(SENSOR, NODE)
    answer = fp.encode_serial(fp.Command(cycle=65535, force=1.5), NODE)
    decision = _TakesOnlyCycle(frame, answer)
    os.write(master, frame)
    assert _cycle(link, decision, 0.5) == (True, [])
    assert _read_all(master) == answer  # written before the read -> decide -> write returned
    assert link.stats.received == 1 and link.stats.sent == 1 and link.decoder.stats.frames == 1
    os.write(master, fp.encode_serial(STATUS, NODE))  # declined: decoded as ever
    assert _cycle(link, decision, 0.1) == (False, [STATUS])
    assert decision.seen[-1] == fp.encode_serial(STATUS, NODE)
    decision.answer = None  # decided without a reply (a trip): nothing written
    os.write(master, frame)
    assert _cycle(link, decision, 0.5) == (True, [])
    assert _read_all(master) == b"" and link.stats.sent == 1


def test_serial_the_loop_keeps_reading_after_a_sensor_taken_without_a_decision(pty_link):
    import threading

    link, master = pty_link
    older = fp.encode_serial(fp.Sensor(cycle=65534, cart_counts=0, pend_counts=0, driver_time_us=0,
                                       state=fp.DriverState.ENABLED, command_missed=False, watchdog_armed=True), NODE)
    frame = fp.encode_serial(SENSOR, NODE)
    decision = _TakesOnlyCycle(frame, b"", older)
    os.write(master, older)
    later = threading.Timer(0.05, lambda: os.write(master, frame))
    later.start()
    assert _cycle(link, decision, 1.0) == (True, [])  # the older one was taken, the wait went on
    later.join()
    assert decision.seen == [older, frame] and link.stats.received == 2
    os.write(master, older)
    assert _cycle(link, decision, 0.05) == (False, [])  # taken, nothing decided before the timeout


@pytest.fixture
def can_links():
    channel = f"test-{uuid.uuid4().hex}"
    host_bus = can.Bus(interface="virtual", channel=channel)
    driver_bus = can.Bus(interface="virtual", channel=channel)
    link = CanLink(TransportSection(interface="virtual", channel=channel), NODE, bus=host_bus)
    yield link, driver_bus
    link.close()
    driver_bus.shutdown()


def test_can_sync_and_command_frames_equal_the_message_encoder(can_links):
    link, driver = can_links
    link.send_sync(7)
    link.send_command(7, 1.234)
    got = [driver.recv(1.0) for _ in range(2)]
    expected = [fp.encode_can(fp.Sync(cycle=7), NODE), fp.encode_can(fp.Command(cycle=7, force=1.234), NODE)]
    for frame, want in zip(got, expected):
        assert (frame.arbitration_id, bytes(frame.data), frame.is_extended_id) == \
            (want.arbitration_id, bytes(want.data), want.is_extended_id)


def test_can_read_cycle_hands_sensor_data_to_the_decision_and_the_loop_writes_its_reply(can_links):
    link, driver = can_links
    answer = fp.encode_can(fp.Command(cycle=65535, force=1.5), NODE)
    decision = _DecidesOnEverySensor(answer=bytes(answer.data))
    driver.send(fp.encode_can(SENSOR, NODE))
    assert _cycle(link, decision, 1.0) == (True, []) and decision.sensors == [SENSOR]
    reply = driver.recv(1.0)  # the COMMAND, written before the read -> decide -> write returned
    assert (reply.arbitration_id, bytes(reply.data), reply.is_extended_id) == \
        (answer.arbitration_id, bytes(answer.data), False)
    assert link.stats.sent == 1


def test_can_read_cycle_counts_what_the_decision_and_decode_can_reject(can_links):
    link, driver = can_links
    decision = _DecidesOnEverySensor()
    driver.send(fp.encode_can(SENSOR, NODE))
    assert _cycle(link, decision, 1.0) == (True, [])
    driver.send(fp.encode_can(STATUS, NODE))
    sensor_id = fp.encode_can(SENSOR, NODE).arbitration_id
    data = bytearray(fp.encode_can(SENSOR, NODE).data)
    data[7] = 0xF0  # state = 3: outside the DBC's range
    driver.send(can.Message(arbitration_id=sensor_id, data=data, is_extended_id=False))
    driver.send(can.Message(arbitration_id=sensor_id, data=bytes(8), is_extended_id=True))  # extended id
    driver.send(can.Message(arbitration_id=sensor_id, data=bytes(4), is_extended_id=False))  # too short
    assert _cycle(link, decision, 0.2) == (False, [STATUS])
    assert link.stats.malformed == 3 and link.stats.received == 2 and decision.sensors == [SENSOR]


def test_can_frames_with_host_ids_are_foreign_without_a_decode(can_links):
    """Our own SYNC and COMMAND come back on udp_multicast every cycle; any host-to-driver id
    (any node's) is dropped by its id alone, even a frame that would not decode."""
    link, driver = can_links
    decision = _DecidesOnEverySensor()
    driver.send(fp.encode_can(fp.Sync(cycle=1), NODE))
    driver.send(fp.encode_can(fp.Command(cycle=1, force=0.5), NODE + 1))
    driver.send(can.Message(arbitration_id=fp.encode_can(fp.Sync(cycle=1), NODE).arbitration_id, data=b"\x01",
                            is_extended_id=False))  # wrong length: still only an echo-like id
    driver.send(fp.encode_can(SENSOR, NODE))
    assert _cycle(link, decision, 1.0) == (True, []) and decision.offers == 1
    assert link.stats.foreign == 3 and link.stats.malformed == 0
