"""The same frames over a byte stream (UART, USB CDC, pty): CRC-16 + COBS.

Frame on the wire::

    0x00 | COBS( id_lo id_hi | data[0..8] | crc_hi crc_lo ) | 0x00

* ``id`` is the 11-bit CAN arbitration id (``node_id << 5 | cmd_id``), little
  endian; ``data`` is byte-for-byte the CAN data field, so a CAN<->serial
  bridge copies bytes and never re-encodes.
* ``crc`` is CRC-16/IBM-3740 (a.k.a. CCITT-FALSE: poly 0x1021, init 0xFFFF, no
  reflection, xorout 0, check("123456789") = 0x29B1) over id + data, sent
  most-significant byte first.
* COBS removes every 0x00 from the frame so 0x00 only ever delimits. Frames
  start *and* end with a delimiter: one lost or corrupted byte can then never
  merge two frames, so a torn or garbled frame costs that frame only. Back-to-
  back delimiters are empty frames and are skipped silently.

CRC implementation: the parameters are the ``crc`` library's
``Crc16.IBM_3740`` configuration, but that library is pure Python (~9 us per
frame here, about half the per-cycle budget), so the bytes are checksummed
with the standard library's C ``binascii.crc_hqx`` seeded with 0xFFFF, which is
the same CRC; a test checks the two agree on random data.
"""

from __future__ import annotations

import binascii
from dataclasses import dataclass

from cobs import cobs

from .errors import ChecksumError, FramingError, LengthError, ProtocolError, SignalValueError, UnknownMessageError
from .cantools_codec import decode_payload, encode_payload
from .ids import CMD_ID_BITS, MAX_CMD_ID, MAX_STANDARD_ID, arbitration_id
from .messages import Message
from .schema import SCHEMA_BY_TYPE

DELIMITER = b"\x00"
CRC_INIT = 0xFFFF  # CRC-16/IBM-3740 initial value; crc_hqx does poly 0x1021, no reflection, no xorout
ID_BYTES = 2
CRC_BYTES = 2
MAX_DATA_BYTES = max(schema.length for schema in SCHEMA_BY_TYPE.values())
MAX_RAW_FRAME = ID_BYTES + MAX_DATA_BYTES + CRC_BYTES
# COBS adds exactly one byte to any input of at most 254 bytes.
MAX_ENCODED_FRAME = MAX_RAW_FRAME + 1
MAX_WIRE_FRAME = MAX_ENCODED_FRAME + 2 * len(DELIMITER)
"""Longest frame on the wire, both delimiters included."""


def frame_crc(id_and_data: bytes) -> int:
    """CRC-16/IBM-3740 of the id and data bytes of one frame."""
    return binascii.crc_hqx(id_and_data, CRC_INIT)


def encode_serial(msg: Message, node_id: int = 0) -> bytes:
    """Return the complete wire frame (delimiters included) for ``msg`` from/to ``node_id``."""
    cmd_id, data = encode_payload(msg)
    return serial_frame(arbitration_id(node_id, cmd_id).to_bytes(ID_BYTES, "little"), data)


def serial_frame(id_bytes: bytes, data: bytes) -> bytes:
    """The wire frame of already-encoded data bytes (``id_bytes``: the little-endian id)."""
    body = id_bytes + data
    return DELIMITER + cobs.encode(body + frame_crc(body).to_bytes(CRC_BYTES, "big")) + DELIMITER


def decode_serial_frame(encoded: bytes | bytearray | memoryview) -> tuple[int, Message]:
    """Decode one COBS-encoded frame (the bytes between two delimiters).

    Returns ``(node_id, message)``; raises ProtocolError (a subclass saying
    which check failed) for anything else.
    """
    if not encoded:
        raise FramingError("empty frame")
    if len(encoded) > MAX_ENCODED_FRAME:
        raise FramingError(f"frame of {len(encoded)} bytes is longer than any message")
    try:
        raw = cobs.decode(encoded)  # also rejects any 0x00 inside the frame
    except cobs.DecodeError as exc:
        raise FramingError(f"invalid COBS: {exc}") from None
    if len(raw) < ID_BYTES + CRC_BYTES:
        raise LengthError(f"frame of {len(raw)} bytes is shorter than id + CRC")
    body = raw[:-CRC_BYTES]
    if frame_crc(body) != int.from_bytes(raw[-CRC_BYTES:], "big"):
        raise ChecksumError("CRC mismatch")
    arb_id = int.from_bytes(body[:ID_BYTES], "little")
    if arb_id > MAX_STANDARD_ID:
        raise UnknownMessageError(f"not an 11-bit standard id: {arb_id:#x}")
    return arb_id >> CMD_ID_BITS, decode_payload(arb_id & MAX_CMD_ID, body[ID_BYTES:])


@dataclass(slots=True)
class SerialStreamStats:
    """What a :class:`SerialStreamDecoder` has seen so far; every rejected frame is in exactly one count."""

    frames: int = 0  # decoded successfully
    framing_errors: int = 0  # not COBS: line noise, a torn frame
    crc_errors: int = 0  # COBS-valid but corrupted
    unknown_ids: int = 0
    length_errors: int = 0  # too short for id + CRC, or wrong data length for the id
    value_errors: int = 0  # a signal outside its DBC range or enum
    oversize_frames: int = 0  # no delimiter within MAX_ENCODED_FRAME bytes: garbage or a lost delimiter
    bytes_discarded: int = 0  # bytes of all rejected frames

    @property
    def rejected(self) -> int:
        """Total frames rejected, all kinds together."""
        return (self.framing_errors + self.crc_errors + self.unknown_ids + self.length_errors
                + self.value_errors + self.oversize_frames)


# Which counter each ProtocolError subclass goes to; checked most specific first.
_ERROR_COUNTERS: tuple[tuple[type[ProtocolError], str], ...] = (
    (FramingError, "framing_errors"),
    (ChecksumError, "crc_errors"),
    (UnknownMessageError, "unknown_ids"),
    (LengthError, "length_errors"),
    (SignalValueError, "value_errors"),
    (ProtocolError, "value_errors"),
)


class SerialStreamDecoder:
    """Turn arbitrary byte chunks from a serial port into decoded messages.

    Feed whatever ``read()`` returned; frames may be split across chunks or
    several may arrive in one. Bad frames are skipped and counted in
    :attr:`stats` and decoding resumes at the next delimiter, so ``feed``
    never raises on bad input. Memory stays bounded: a run of more than
    ``MAX_ENCODED_FRAME`` bytes without a delimiter is dropped as it arrives.
    """

    __slots__ = ("stats", "_pending", "_discarding")

    def __init__(self) -> None:
        self.stats = SerialStreamStats()
        self._pending = b""  # bytes after the last delimiter
        self._discarding = False  # inside an oversize run: drop everything up to the next delimiter

    @property
    def between_frames(self) -> bool:
        """True when no partial frame is pending: the next chunk starts afresh."""
        return not self._pending and not self._discarding

    def count_fast_frame(self) -> None:
        """Count a frame its reader decoded itself (the loop's compiled decision)."""
        self.stats.frames += 1

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[tuple[int, Message]]:
        """Consume ``chunk`` and return the ``(node_id, message)`` pairs completed by it, in order."""
        return [(node, msg) for node, msg, _ in self.feed_frames(chunk)]

    def feed_for(self, chunk: bytes | bytearray | memoryview, node_id: int,
                 wanted: tuple[type, ...]) -> tuple[list[tuple[Message, bytes]], int]:
        """``feed_frames`` sorted for one receiver: the messages of the ``wanted`` types for
        (or from) ``node_id``, each with its frame, and how many decoded frames were not
        (another node's, or the receiver's own side's messages)."""
        mine: list[tuple[Message, bytes]] = []
        foreign = 0
        for node, msg, frame in self.feed_frames(chunk):
            if node == node_id and isinstance(msg, wanted):
                mine.append((msg, frame))
            else:
                foreign += 1
        return mine, foreign

    def feed_frames(self, chunk: bytes | bytearray | memoryview) -> list[tuple[int, Message, bytes]]:
        """``feed``, each message with its whole wire frame (delimiters included): a reader
        that decodes frames in compiled code can be handed the very bytes that came."""
        parts = (self._pending + bytes(chunk)).split(DELIMITER)
        tail = parts.pop()  # after the last delimiter: incomplete
        decoded: list[tuple[int, Message, bytes]] = []
        stats = self.stats
        for index, part in enumerate(parts):
            if index == 0 and self._discarding:
                # The delimiter that finally ends an oversize run.
                self._discarding = False
                stats.oversize_frames += 1
                stats.bytes_discarded += len(part)
                continue
            if not part:
                continue  # back-to-back delimiters between frames
            if len(part) > MAX_ENCODED_FRAME:
                stats.oversize_frames += 1
                stats.bytes_discarded += len(part)
                continue
            try:
                node, msg = decode_serial_frame(part)
            except ProtocolError as exc:
                self._count_rejected(exc, len(part))
            else:
                decoded.append((node, msg, DELIMITER + part + DELIMITER))
                stats.frames += 1
        if self._discarding or len(tail) > MAX_ENCODED_FRAME:
            self._discarding = True
            stats.bytes_discarded += len(tail)
            tail = b""
        self._pending = tail
        return decoded

    def _count_rejected(self, exc: ProtocolError, size: int) -> None:
        for kind, counter in _ERROR_COUNTERS:
            if isinstance(exc, kind):
                setattr(self.stats, counter, getattr(self.stats, counter) + 1)
                break
        self.stats.bytes_discarded += size
