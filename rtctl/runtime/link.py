"""The host's end of the wire: one :class:`DriverLink` over python-can or pyserial.

Both transports carry the same messages (``firmware_protocol``); the link hides
which one, filters what is not for this host (other nodes; on
``udp_multicast`` our own frames come back to us) and counts what it dropped.
The control loop calls ``send``/``recv`` for messages and, every cycle, ``send_sync``,
``read_cycle`` (then ``taken`` or ``declined``), ``write_reply`` or ``send_command``.

The cycle is the loop's: ``read_cycle`` returns the very bytes of every SENSOR of ours
(on serial the read itself when it may be exactly one frame, else each SENSOR frame the
stream decoder cut out of a read; on CAN the frame's data bytes), the loop offers them to
its compiled decision and tells the link whether the decision ``taken`` them or
``declined`` them (the link then decodes them as usual, counting what was wrong), and
writes the COMMAND the decision built with ``write_reply``. ``send_sync`` and
``send_command`` build theirs in compiled code too (:mod:`firmware_protocol.njit_frames`).
The library codecs (cantools, :mod:`firmware_protocol.cantools_codec`) do everything else:
the cold path.
"""

from __future__ import annotations

import os
import select
import termios
import time
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import firmware_protocol as fp
from firmware_protocol.bus import open_bus
from firmware_protocol.cantools_codec import encode_payload
from firmware_protocol.njit_frames import CommandFrameWriter, SyncFrameWriter
from firmware_protocol.schema import SCHEMA_BY_TYPE

from ..config import TransportSection

DRIVER_MESSAGES, HOST_MESSAGES = fp.DRIVER_MESSAGES, fp.HOST_MESSAGES  # from the DBC's transmitters

# The per-cycle messages without message objects (send_sync, read_cycle, send_command),
# inside the SYNC -> COMMAND window: a SENSOR goes to the decision as its bytes; SYNC and
# COMMAND are built from their values by the compiled writers. Where a writer declines (a
# value its signal cannot carry), cantools encodes the message, which raises the codec's error.
_SENSOR_CMD_ID = SCHEMA_BY_TYPE[fp.Sensor].cmd_id
_COMMAND_CMD_ID = SCHEMA_BY_TYPE[fp.Command].cmd_id
_SYNC_CMD_ID = SCHEMA_BY_TYPE[fp.Sync].cmd_id


class LinkLost(OSError):
    """The link to the driver is gone (the port closed, the adapter unplugged, the bus down):
    the loop trips with this reason; the driver's watchdog stops the motor."""


@dataclass
class LinkStats:
    sent: int = 0
    received: int = 0
    foreign: int = 0        # frames for another node or sent by a host (incl. our own echoes)
    malformed: int = 0      # frames the codec rejected (ProtocolError)
    raced_reads: int = 0    # reads that found nothing after select() said ready: another reader of the tty


class DriverLink(Protocol):
    stats: LinkStats

    def send(self, msg: fp.Message) -> None: ...

    def recv(self, timeout_s: float) -> fp.Message | None: ...

    def read_cycle(self, timeout_s: float) -> fp.Message | bytes | bytearray | None:
        """As ``recv``, but a SENSOR of ours comes as its bytes (a serial frame or a CAN
        frame's data) for the decision, which the caller then says it ``taken`` or
        ``declined``; the next other message; None at the timeout."""

    def taken(self) -> None:
        """The decision took the SENSOR bytes ``read_cycle`` returned last: counted."""

    def declined(self, data: bytes | bytearray) -> None:
        """The decision declined them: decoded as any other read (counted by kind)."""

    def write_reply(self, reply: memoryview | bytes) -> None:
        """Write the COMMAND the decision built (a serial frame, or a CAN frame's data)."""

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
                           receive_ids=[fp.arbitration_id(node_id, SCHEMA_BY_TYPE[cls].cmd_id)
                                        for cls in DRIVER_MESSAGES],
                           hint="run both sides under `rtctl hil --netns` / `python -m hil.netns --join PID -- ...`")
        self.bus = bus
        self._logger = can.Logger(transport.can_log) if transport.can_log else None
        self._sensor_id = fp.arbitration_id(node_id, _SENSOR_CMD_ID)
        self._command_id = fp.arbitration_id(node_id, _COMMAND_CMD_ID)
        self._sync_id = fp.arbitration_id(node_id, _SYNC_CMD_ID)
        self._command_writer = CommandFrameWriter(node_id)  # data bytes views: can_frame copies them
        self._sync_writer = SyncFrameWriter(node_id)
        # Ids of what hosts send to any node: on udp_multicast our own SYNC and COMMAND come
        # back every cycle, and decoding each echo only to drop it cost ~3 us of the cycle.
        self._host_ids = frozenset(fp.arbitration_id(node, SCHEMA_BY_TYPE[cls].cmd_id)
                                   for node in range(fp.MAX_NODE_ID + 1) for cls in HOST_MESSAGES)

    def send(self, msg: fp.Message) -> None:
        self._send_frame(fp.encode_can(msg, self.node_id))

    def send_command(self, cycle: int, force: float) -> None:
        data = self._command_writer.payload(cycle, force)
        if data is None:
            data = encode_payload(fp.Command(cycle=cycle, force=force))[1]
        self._send_frame(fp.can_frame(self._command_id, data))

    def send_sync(self, cycle: int) -> None:
        data = self._sync_writer.payload(cycle)
        if data is None:
            data = encode_payload(fp.Sync(cycle=cycle))[1]
        self._send_frame(fp.can_frame(self._sync_id, data))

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
        return self._receive(timeout_s, cycle=False)

    def read_cycle(self, timeout_s: float) -> fp.Message | bytearray | None:
        return self._receive(timeout_s, cycle=True)

    def taken(self) -> None:
        self.stats.received += 1

    def declined(self, data: bytes | bytearray) -> None:
        self.stats.malformed += 1  # a wrong length or a value outside its signal

    def write_reply(self, reply: memoryview | bytes) -> None:
        self._send_frame(fp.can_frame(self._command_id, reply))

    def _receive(self, timeout_s: float, cycle: bool) -> fp.Message | bytearray | None:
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
            if cycle and frame.arbitration_id == self._sensor_id and fp.is_classical_data_frame(frame):
                return frame.data  # for the decision, which says whether it took them
            if frame.arbitration_id in self._host_ids and not frame.is_extended_id:
                self.stats.foreign += 1  # an echo of ours, or another host's: never for us
            else:
                try:
                    node, msg = fp.decode_can(frame)
                except fp.ProtocolError:
                    self.stats.malformed += 1
                else:
                    if node == self.node_id and isinstance(msg, DRIVER_MESSAGES):
                        self.stats.received += 1
                        return msg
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
        # what the stream decoder completed and nobody took yet: messages, and SENSOR frames
        # of ours as their wire bytes (for the decision's compiled route)
        self.pending: deque[fp.Message | bytes] = deque()
        # a COMMAND the decision did not write on the read (decided at the SENSOR timeout,
        # or held back for the loop's checks), in compiled code; the library encoder is the
        # cold path that raises the codec's error for a value the frame cannot carry
        self._command_writer = CommandFrameWriter(node_id)
        self._sync_writer = SyncFrameWriter(node_id)
        self._command_id = fp.arbitration_id(node_id, _COMMAND_CMD_ID).to_bytes(2, "little")
        self._sync_id = fp.arbitration_id(node_id, _SYNC_CMD_ID).to_bytes(2, "little")
        self._whole_read = False  # the last SENSOR bytes read_cycle returned were a whole read

    @property
    def crc_errors(self) -> int:
        """Frames that arrived whole but corrupted (a CAN controller drops those itself)."""
        return self.decoder.stats.crc_errors

    def send(self, msg: fp.Message) -> None:
        self._write(fp.encode_serial(msg, self.node_id))

    def send_command(self, cycle: int, force: float) -> None:
        frame = self._command_writer.frame(cycle, force)
        if frame is None:  # a value the frame cannot carry: cantools raises the codec's error
            frame = fp.serial_frame(self._command_id, encode_payload(fp.Command(cycle=cycle, force=force))[1])
        self._write(frame)

    def send_sync(self, cycle: int) -> None:
        frame = self._sync_writer.frame(cycle)
        if frame is None:  # as send_command
            frame = fp.serial_frame(self._sync_id, encode_payload(fp.Sync(cycle=cycle))[1])
        self._write(frame)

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
        mine, foreign = self.decoder.feed_for(data, self.node_id, DRIVER_MESSAGES)
        for msg, frame in mine:
            self.pending.append(frame if isinstance(msg, fp.Sensor) else msg)
        self.stats.received += len(mine)
        self.stats.foreign += foreign
        self.stats.malformed = self.decoder.stats.rejected

    def recv(self, timeout_s: float) -> fp.Message | None:
        got = self._receive(timeout_s, cycle=False)
        if type(got) is bytes:  # a SENSOR frame a cycle left: decoded by the library here
            return fp.decode_serial_frame(got[1:-1])[1]
        return got

    def read_cycle(self, timeout_s: float) -> fp.Message | bytes | None:
        return self._receive(timeout_s, cycle=True)

    def taken(self) -> None:
        if self._whole_read:  # the read itself was the frame: the stream decoder never saw it
            self.decoder.count_fast_frame()
            self.stats.received += 1

    def declined(self, data: bytes | bytearray) -> None:
        if self._whole_read:
            self._feed(data)
        # a frame the stream decoder cut out was checked and counted already

    def write_reply(self, reply: memoryview | bytes) -> None:
        self._write(reply)

    def _receive(self, timeout_s: float, cycle: bool) -> fp.Message | bytes | None:
        # select() on the descriptor rather than pyserial's timeout: setting
        # ``port.timeout`` reconfigures the tty (a tcsetattr) on every call.
        deadline = time.monotonic() + max(timeout_s, 0.0)
        fd = self._fd
        pending = self.pending
        while True:
            if pending:
                # a message, or a SENSOR frame the stream decoder cut out (already counted, checked)
                self._whole_read = False
                return pending.popleft()
            remaining = max(deadline - time.monotonic(), 0.0)
            ready, _, _ = select.select([fd], [], [], remaining)
            if not ready:
                if remaining <= 0.0:
                    return None
                continue
            try:
                chunk = os.read(fd, 4096)
            except BlockingIOError:
                # EAGAIN after select(): another process reads this tty and took the bytes
                # first. The link is still there (a lost link is EOF or EIO); what this
                # costs is missing SENSORs, which the supervisor counts and trips on.
                self.stats.raced_reads += 1
                continue
            except OSError as exc:
                raise LinkLost(f"{self.device}: read failed: {exc.strerror} (the other side closed?)") from None
            if not chunk:
                # Nothing, after select() said ready: a hung-up tty (the adapter unplugged),
                # or, on a tty read with VMIN = 0, another reader that took the bytes first.
                if self._hung_up():
                    raise LinkLost(f"{self.device}: end of file (the other side closed)")
                self.stats.raced_reads += 1
                continue
            if cycle and self.decoder.between_frames:
                # The cycle's read is nearly always exactly our SENSOR frame: the decision
                # takes it as it came. What it declines goes through the stream decoder,
                # which also counts what was wrong and cuts out each SENSOR frame.
                self._whole_read = True
                return chunk
            self._feed(chunk)

    def _hung_up(self) -> bool:
        """Whether the tty was hung up: its descriptor then fails every ioctl with EIO."""
        try:
            termios.tcgetattr(self._fd)
        except termios.error:
            return True
        return False

    def close(self) -> None:
        self.port.close()


def open_link(transport: TransportSection, node_id: int) -> DriverLink:
    """The link the config asks for (``kind = "can"`` or ``"serial"``)."""
    if transport.kind == "serial":
        return SerialLink(transport, node_id)
    return CanLink(transport, node_id)
