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

import termios
from typing import Protocol

import firmware_protocol as fp
from firmware_protocol.bus import open_bus
from firmware_protocol.cantools_codec import encode_payload
from firmware_protocol.endpoint import BusEndpoint, EndpointStats, FdEndpoint, arbitration_ids
from firmware_protocol.njit_frames import CommandFrameWriter, SyncFrameWriter
from firmware_protocol.schema import SCHEMA_BY_TYPE

from ..config import TransportSection

DRIVER_MESSAGES = fp.DRIVER_MESSAGES  # what the driver sends (from the DBC's transmitters)

# The per-cycle messages without message objects (send_sync, read_cycle, send_command),
# inside the SYNC -> COMMAND window: a SENSOR goes to the decision as its bytes; SYNC and
# COMMAND are built from their values by the compiled writers. Where a writer declines (a
# value its signal cannot carry), cantools encodes the message, which raises the codec's error.
_COMMAND_CMD_ID = SCHEMA_BY_TYPE[fp.Command].cmd_id
_SYNC_CMD_ID = SCHEMA_BY_TYPE[fp.Sync].cmd_id


class LinkLost(OSError):
    """The link to the driver is gone (the port closed, the adapter unplugged, the bus down):
    the loop trips with this reason; the driver's watchdog stops the motor."""


LinkStats = EndpointStats  # what the loop reads of the wire's counters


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


class CanLink(BusEndpoint):
    """python-can bus (socketcan, udp_multicast, virtual, ...) to one driver node."""

    def __init__(self, transport: TransportSection, node_id: int, bus: object | None = None) -> None:
        import can

        self.channel = transport.channel
        if bus is None:
            bus = open_bus(transport.interface, transport.channel, port=transport.port, bitrate=transport.bitrate,
                           receive_ids=sorted(arbitration_ids(node_id, DRIVER_MESSAGES)),
                           hint="run both sides under `rtctl hil --netns` / `python -m hil.netns --join PID -- ...`")
        super().__init__(bus, node_id, DRIVER_MESSAGES)
        self._logger = can.Logger(transport.can_log) if transport.can_log else None
        self._command_id = fp.arbitration_id(node_id, _COMMAND_CMD_ID)
        self._sync_id = fp.arbitration_id(node_id, _SYNC_CMD_ID)
        self._command_writer = CommandFrameWriter(node_id)  # data bytes views: can_frame copies them
        self._sync_writer = SyncFrameWriter(node_id)

    def send_command(self, cycle: int, force: float) -> None:
        data = self._command_writer.payload(cycle, force)
        if data is None:
            data = encode_payload(fp.Command(cycle=cycle, force=force))[1]
        self.write_frame(fp.can_frame(self._command_id, data))

    def send_sync(self, cycle: int) -> None:
        data = self._sync_writer.payload(cycle)
        if data is None:
            data = encode_payload(fp.Sync(cycle=cycle))[1]
        self.write_frame(fp.can_frame(self._sync_id, data))

    def read_cycle(self, timeout_s: float) -> fp.Message | bytearray | None:
        return self.read(timeout_s, express=True)

    def write_reply(self, reply: memoryview | bytes) -> None:
        self.write_frame(fp.can_frame(self._command_id, reply))

    def _on_frame(self, frame: object) -> None:
        if self._logger is not None:
            self._logger.on_message_received(frame)

    def _read_failed(self, exc: OSError) -> None:
        raise LinkLost(f"CAN {self.channel}: receive failed: {exc}") from None

    def _write_failed(self, exc: OSError) -> None:
        raise LinkLost(f"CAN {self.channel}: send failed: {exc}") from None

    def close(self) -> None:
        if self._logger is not None:
            self._logger.stop()
        self.bus.shutdown()


class SerialLink(FdEndpoint):
    """pyserial port (a USB-serial adapter, or a pty in the HIL bench)."""

    def __init__(self, transport: TransportSection, node_id: int, port: object | None = None) -> None:
        import serial

        # exclusive: a second process opening the port (another daemon on the same config)
        # is refused by the OS instead of reading half of this daemon's replies
        self.port = port or serial.Serial(transport.device, transport.baudrate, timeout=0, exclusive=True)
        self.device = transport.device if port is None else getattr(port, "port", transport.device)
        # select() and one os.write on the descriptor rather than pyserial's timeout and write:
        # setting ``port.timeout`` reconfigures the tty (a tcsetattr) on every call, and its
        # blocking write follows every write with a select() for writability (~15 us a frame
        # on the pty, profiled). pyserial opens the descriptor O_NONBLOCK.
        super().__init__(self.port.fileno(), node_id, DRIVER_MESSAGES)
        # a COMMAND the decision did not write on the read (decided at the SENSOR timeout,
        # or held back for the loop's checks), in compiled code; the library encoder is the
        # cold path that raises the codec's error for a value the frame cannot carry
        self._command_writer = CommandFrameWriter(node_id)
        self._sync_writer = SyncFrameWriter(node_id)
        self._command_id = fp.arbitration_id(node_id, _COMMAND_CMD_ID).to_bytes(2, "little")
        self._sync_id = fp.arbitration_id(node_id, _SYNC_CMD_ID).to_bytes(2, "little")

    @property
    def crc_errors(self) -> int:
        """Frames that arrived whole but corrupted (a CAN controller drops those itself)."""
        return self.decoder.stats.crc_errors

    def send_command(self, cycle: int, force: float) -> None:
        frame = self._command_writer.frame(cycle, force)
        if frame is None:  # a value the frame cannot carry: cantools raises the codec's error
            frame = fp.serial_frame(self._command_id, encode_payload(fp.Command(cycle=cycle, force=force))[1])
        self.write_frame(frame)

    def send_sync(self, cycle: int) -> None:
        frame = self._sync_writer.frame(cycle)
        if frame is None:  # as send_command
            frame = fp.serial_frame(self._sync_id, encode_payload(fp.Sync(cycle=cycle))[1])
        self.write_frame(frame)

    def read_cycle(self, timeout_s: float) -> fp.Message | bytes | None:
        return self.read(timeout_s, express=True)

    def write_reply(self, reply: memoryview | bytes) -> None:
        self.write_frame(reply)

    def _queued(self, msg: fp.Message, frame: bytes) -> fp.Message | bytes:
        # a SENSOR frame of ours stays its wire bytes, for the decision's compiled route
        return frame if isinstance(msg, fp.Sensor) else msg

    def _as_message(self, item: fp.Message | bytes | None) -> fp.Message | None:
        if type(item) is bytes:  # a SENSOR frame a cycle left: decoded by the library here
            return fp.decode_serial_frame(item[1:-1])[1]
        return item

    def _read_failed(self, exc: OSError) -> None:
        raise LinkLost(f"{self.device}: read failed: {exc.strerror} (the other side closed?)") from None

    def _empty_read(self) -> None:
        # a hung-up tty (the adapter unplugged), or another reader that took the bytes first
        if self._hung_up():
            raise LinkLost(f"{self.device}: end of file (the other side closed)")
        self.stats.raced_reads += 1

    def _short_write(self, frame: bytes | memoryview, written: int) -> None:
        # a frame is 10-20 bytes: only a full tty buffer takes part of one; pyserial finishes it
        try:
            self.port.write(frame[written:])
        except (OSError, ValueError) as exc:  # pyserial's SerialException is an OSError
            raise LinkLost(f"{self.device}: write failed: {exc}") from None
        self.stats.sent += 1

    def _write_failed(self, exc: OSError) -> None:
        raise LinkLost(f"{self.device}: write failed: {exc.strerror}") from None

    def _hung_up(self) -> bool:
        """Whether the tty was hung up: its descriptor then fails every ioctl with EIO."""
        try:
            termios.tcgetattr(self.fd)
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
