"""The host's end of the wire: one :class:`DriverLink` over python-can or pyserial.

Both transports carry the same messages (``firmware_protocol``); the link hides
which one, filters what is not for this host (other nodes; on
``udp_multicast`` our own frames come back to us) and counts what it dropped.
The control loop calls ``send``/``recv`` for messages and, every cycle,
``send_sync``, ``recv_cycle`` (which on serial offers each read to the loop's
compiled decision) and ``send_command``.
"""

from __future__ import annotations

import os
import select
import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import firmware_protocol as fp
from firmware_protocol.bus import open_bus
from firmware_protocol.dbc import dbc_message
from firmware_protocol.fast_codec import encode_payload, field_names, values_decoder, values_encoder
from firmware_protocol.njit_frames import CommandFrameWriter, SensorFrameReader
from firmware_protocol.schema import SCHEMA_BY_TYPE

from ..config import TransportSection

# Messages the driver sends: read from the DBC's transmitter field, never kept by hand.
DRIVER_MESSAGES: tuple[type, ...] = tuple(
    cls for cls in fp.ALL_MESSAGE_TYPES if "DRIVER" in (dbc_message(cls.DBC_NAME).senders or [])
)
HOST_MESSAGES: tuple[type, ...] = tuple(cls for cls in fp.ALL_MESSAGE_TYPES if cls not in DRIVER_MESSAGES)

# The per-cycle messages without message objects (send_sync, recv_cycle, send_command):
# ~2 us of dataclasses and generic dispatch each, inside the SYNC -> COMMAND window. A
# SENSOR is the tuple of its field values in this order; SYNC and COMMAND are built
# from their values.
SENSOR_FIELDS: tuple[str, ...] = field_names(fp.Sensor)
SensorValues = tuple
_decode_sensor = values_decoder(fp.Sensor)
_encode_command = values_encoder(fp.Command)
_encode_sync = values_encoder(fp.Sync)
_SENSOR_CMD_ID = SCHEMA_BY_TYPE[fp.Sensor].cmd_id
_COMMAND_CMD_ID = SCHEMA_BY_TYPE[fp.Command].cmd_id
_SYNC_CMD_ID = SCHEMA_BY_TYPE[fp.Sync].cmd_id


def sensor_values(msg: fp.Sensor) -> SensorValues:
    """A decoded SENSOR as the tuple ``recv_cycle`` gives (through its own data bytes, so
    both paths give the same values)."""
    return _decode_sensor(encode_payload(msg)[1])


class LinkLost(OSError):
    """The link to the driver is gone (the port closed, the adapter unplugged, the bus down):
    the loop trips with this reason; the driver's watchdog stops the motor."""


@dataclass
class LinkStats:
    sent: int = 0
    received: int = 0
    foreign: int = 0        # frames for another node or sent by a host (incl. our own echoes)
    malformed: int = 0      # frames the codec rejected (ProtocolError)


# What a SensorHandler says of a read it was offered
OFFER_DECLINED, OFFER_TAKEN, OFFER_DECIDED = 0, 1, 2


class SensorHandler(Protocol):
    """Acts on SENSOR bytes as they are read (the control loop's compiled decision,
    :class:`rtctl.runtime.cycle_decision.CycleDecision`)."""

    reply: memoryview | bytes | None  # the frame to write back at once, if any

    def handle(self, chunk: bytes) -> int:
        """OFFER_DECIDED when ``chunk`` was exactly one SENSOR of ours and it decided the
        cycle (``reply`` is then written at once); OFFER_TAKEN when it took the SENSOR
        without deciding (an older one, folded or ignored: keep reading); OFFER_DECLINED
        (nothing changed) for anything else, which the link decodes as usual."""


class Handled:
    """What ``recv_cycle`` returns when its ``handler`` took the read."""

    def __repr__(self) -> str:
        return "HANDLED"


HANDLED = Handled()


class DriverLink(Protocol):
    stats: LinkStats

    def send(self, msg: fp.Message) -> None: ...

    def recv(self, timeout_s: float) -> fp.Message | None: ...

    def recv_cycle(self, timeout_s: float,
                   handler: SensorHandler | None = None) -> SensorValues | fp.Message | Handled | None:
        """As ``recv``, but a SENSOR comes as its field values (``SENSOR_FIELDS`` order);
        a link that reads bytes first offers each read to ``handler`` (then HANDLED, with
        the handler's reply written)."""

    def send_command(self, cycle: int, force: float) -> None:
        """Send COMMAND(cycle, force), as ``send(fp.Command(cycle=cycle, force=force))``."""

    def send_sync(self, cycle: int) -> None:
        """Send SYNC(cycle), as ``send(fp.Sync(cycle=cycle))``."""

    def close(self) -> None: ...


class CanLink:
    """python-can bus (socketcan, udp_multicast, virtual, ...) to one driver node."""

    def __init__(self, transport: TransportSection, node_id: int, bus: object | None = None) -> None:
        import can

        self.node_id = node_id
        self.stats = LinkStats()
        self.channel = transport.channel
        if bus is None:
            bus = open_bus(transport.interface, transport.channel, port=transport.port, bitrate=transport.bitrate,
                           hint="run both sides under `rtctl hil --netns` / `python -m hil.netns --join PID -- ...`")
        self.bus = bus
        self._logger = can.Logger(transport.can_log) if transport.can_log else None
        self._sensor_id = fp.arbitration_id(node_id, _SENSOR_CMD_ID)
        self._command_id = fp.arbitration_id(node_id, _COMMAND_CMD_ID)
        self._sync_id = fp.arbitration_id(node_id, _SYNC_CMD_ID)
        # Ids of what hosts send to any node: on udp_multicast our own SYNC and COMMAND come
        # back every cycle, and decoding each echo only to drop it cost ~3 us of the cycle.
        self._host_ids = frozenset(fp.arbitration_id(node, SCHEMA_BY_TYPE[cls].cmd_id)
                                   for node in range(fp.MAX_NODE_ID + 1) for cls in HOST_MESSAGES)

    def send(self, msg: fp.Message) -> None:
        self._send_frame(fp.encode_can(msg, self.node_id))

    def send_command(self, cycle: int, force: float) -> None:
        self._send_frame(fp.can_frame(self._command_id, _encode_command(cycle, force)))

    def send_sync(self, cycle: int) -> None:
        self._send_frame(fp.can_frame(self._sync_id, _encode_sync(cycle)))

    def _send_frame(self, frame: object) -> None:
        import can

        try:
            self.bus.send(frame)
        except (can.CanError, OSError) as exc:
            raise LinkLost(f"CAN {self.channel}: send failed: {exc}") from None
        self.stats.sent += 1
        if self._logger is not None:
            self._logger.on_message_received(frame)

    def recv(self, timeout_s: float) -> fp.Message | None:
        return self._receive(timeout_s, False)

    def recv_cycle(self, timeout_s: float,
                   handler: SensorHandler | None = None) -> SensorValues | fp.Message | Handled | None:
        # python-can hands over frames, not bytes: the value decoder is already one call,
        # so the handler is not used; the loop decides on the values.
        return self._receive(timeout_s, True)

    def _receive(self, timeout_s: float, sensor_as_values: bool) -> SensorValues | fp.Message | None:
        import can

        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            remaining = deadline - time.monotonic()
            try:
                frame = self.bus.recv(timeout=max(remaining, 0.0))
            except (can.CanError, OSError) as exc:
                raise LinkLost(f"CAN {self.channel}: receive failed: {exc}") from None
            if frame is None:
                return None
            if self._logger is not None:
                self._logger.on_message_received(frame)
            if sensor_as_values and frame.arbitration_id == self._sensor_id and fp.is_classical_data_frame(frame):
                try:
                    values = _decode_sensor(frame.data)
                except fp.ProtocolError:
                    self.stats.malformed += 1
                else:
                    self.stats.received += 1
                    return values
            elif frame.arbitration_id in self._host_ids and not frame.is_extended_id:
                self.stats.foreign += 1  # an echo of ours, or another host's: never for us
            else:
                try:
                    node, msg = fp.decode_can(frame)
                except fp.ProtocolError:
                    self.stats.malformed += 1
                else:
                    if node == self.node_id and isinstance(msg, DRIVER_MESSAGES):
                        self.stats.received += 1
                        return sensor_values(msg) if sensor_as_values and isinstance(msg, fp.Sensor) else msg
                    self.stats.foreign += 1
            if remaining <= 0:
                return None

    def close(self) -> None:
        if self._logger is not None:
            self._logger.stop()
        self.bus.shutdown()


class SerialLink:
    """pyserial port (a USB-serial adapter, or a pty in the HIL bench)."""

    def __init__(self, transport: TransportSection, node_id: int, port: object | None = None) -> None:
        import serial

        self.node_id = node_id
        self.stats = LinkStats()
        # exclusive: a second process opening the port (another daemon on the same config)
        # is refused by the OS instead of reading half of this daemon's replies
        self.port = port or serial.Serial(transport.device, transport.baudrate, timeout=0, exclusive=True)
        self.device = transport.device if port is None else getattr(port, "port", transport.device)
        self._fd = self.port.fileno()
        self.decoder = fp.SerialStreamDecoder()
        self.pending: deque[fp.Message] = deque()
        # the cycle's SENSOR and COMMAND frames in compiled code; the library path is the fallback
        self._sensor_reader = SensorFrameReader(node_id)
        self._command_writer = CommandFrameWriter(node_id)
        self._command_id = fp.arbitration_id(node_id, _COMMAND_CMD_ID).to_bytes(2, "little")
        self._sync_id = fp.arbitration_id(node_id, _SYNC_CMD_ID).to_bytes(2, "little")

    @property
    def crc_errors(self) -> int:
        """Frames that arrived whole but corrupted (a CAN controller drops those itself)."""
        return self.decoder.stats.crc_errors

    def send(self, msg: fp.Message) -> None:
        self._write(fp.encode_serial(msg, self.node_id))

    def send_command(self, cycle: int, force: float) -> None:
        frame = self._command_writer.frame(cycle, force)
        # None: a value the frame cannot carry; the library encoder raises the codec's error
        self._write(frame if frame is not None else fp.serial_frame(self._command_id, _encode_command(cycle, force)))

    def send_sync(self, cycle: int) -> None:
        self._write(fp.serial_frame(self._sync_id, _encode_sync(cycle)))

    def _write(self, frame: bytes | memoryview) -> None:
        # One os.write on the descriptor: pyserial's blocking write follows every write
        # with a select() for writability, which cost ~15 us a frame on the pty
        # (profiled). A frame is 10-20 bytes, so a short write only happens when the
        # tty's buffer is full; then pyserial's loop finishes it.
        try:
            written = os.write(self._fd, frame)  # the descriptor is O_NONBLOCK (pyserial opens it so)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            raise LinkLost(f"{self.device}: write failed: {exc.strerror}") from None
        if written < len(frame):
            try:
                self.port.write(frame[written:])
            except (OSError, ValueError) as exc:  # pyserial's SerialException is an OSError
                raise LinkLost(f"{self.device}: write failed: {exc}") from None
        self.stats.sent += 1

    def _feed(self, data: bytes) -> None:
        for node, msg in self.decoder.feed(data):
            if node == self.node_id and isinstance(msg, DRIVER_MESSAGES):
                self.pending.append(msg)
                self.stats.received += 1
            else:
                self.stats.foreign += 1
        self.stats.malformed = self.decoder.stats.rejected

    def recv(self, timeout_s: float) -> fp.Message | None:
        return self._receive(timeout_s, False, None)

    def recv_cycle(self, timeout_s: float,
                   handler: SensorHandler | None = None) -> SensorValues | fp.Message | Handled | None:
        return self._receive(timeout_s, True, handler)

    def _receive(self, timeout_s: float, sensor_as_values: bool,
                 handler: SensorHandler | None) -> SensorValues | fp.Message | Handled | None:
        # select() on the descriptor rather than pyserial's timeout: setting
        # ``port.timeout`` reconfigures the tty (a tcsetattr) on every call.
        deadline = time.monotonic() + max(timeout_s, 0.0)
        fd = self._fd
        while not self.pending:
            remaining = max(deadline - time.monotonic(), 0.0)
            ready, _, _ = select.select([fd], [], [], remaining)
            if ready:
                try:
                    chunk = os.read(fd, 4096)
                except OSError as exc:
                    raise LinkLost(f"{self.device}: read failed: {exc.strerror} (the other side closed?)") from None
                if not chunk:
                    raise LinkLost(f"{self.device}: end of file (the other side closed)")
                if sensor_as_values and self.decoder.between_frames:
                    # The cycle's read is nearly always exactly our SENSOR frame: the
                    # handler acts on it, or it is decoded straight to values. Anything
                    # else takes the stream decoder's path, which also counts what was wrong.
                    offered = handler.handle(chunk) if handler is not None else OFFER_DECLINED
                    if offered != OFFER_DECLINED:
                        self.decoder.count_fast_frame()
                        self.stats.received += 1
                        if offered == OFFER_TAKEN:
                            continue
                        reply = handler.reply
                        if reply is not None:
                            self._write(reply)
                        return HANDLED
                    values = self._sensor_reader.read(chunk)
                    if values is not None:
                        self.decoder.count_fast_frame()
                        self.stats.received += 1
                        return values
                self._feed(chunk)
            elif remaining <= 0.0:
                break
        if not self.pending:
            return None
        msg = self.pending.popleft()
        return sensor_values(msg) if sensor_as_values and isinstance(msg, fp.Sensor) else msg

    def close(self) -> None:
        self.port.close()


def open_link(transport: TransportSection, node_id: int) -> DriverLink:
    """The link the config asks for (``kind = "can"`` or ``"serial"``)."""
    if transport.kind == "serial":
        return SerialLink(transport, node_id)
    return CanLink(transport, node_id)
