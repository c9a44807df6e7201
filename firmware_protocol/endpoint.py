"""One end of the wire, shaped like python-can's ``BusABC``.

:meth:`Endpoint.recv` is the one receive loop: its timeout, what is for this side (the
messages of ``accepts`` for ``node_id``; everything else counted and dropped) and the
counters. A backend overrides only its raw read and write: :class:`FdEndpoint` (a
serial port or a pty, by its file descriptor, through the stream decoder) and
:class:`BusEndpoint` (a python-can bus). The host's link (``rtctl.runtime.link``), the
HIL rig's endpoints (``hil.transport``), the minimal responder and the probe are these
two with their own error handling.

The express path (``read(timeout, express=True)``) is the host's per-cycle read: a SENSOR
comes as its bytes, as they were read, for the caller's compiled decision, which says
whether it ``taken`` or ``declined`` them.
"""

from __future__ import annotations

import os
import select
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from typing import Any

from .can_codec import decode_can, encode_can, is_classical_data_frame
from .errors import ProtocolError
from .ids import arbitration_id
from .messages import Message, Sensor
from .schema import SCHEMA_BY_TYPE
from .serial_framing import SerialStreamDecoder, encode_serial

_READ_CHUNK = 4096


@dataclass
class EndpointStats:
    sent: int = 0
    received: int = 0     # messages for this side, handed over (or queued)
    foreign: int = 0      # frames for another node or of the other side's kind (our own echoes)
    malformed: int = 0    # frames the codec (or the caller's decision) rejected
    raced_reads: int = 0  # serial: reads that found nothing after select() said ready (another reader)
    tx_overflow: int = 0  # serial: frames the other side's buffer could not take (nobody reading)


def arbitration_ids(node_id: int, kinds: tuple[type, ...]) -> frozenset[int]:
    """The CAN ids of the messages ``kinds`` for ``node_id``: what a bus endpoint decodes,
    and the filter its bus is opened with."""
    return frozenset(arbitration_id(node_id, SCHEMA_BY_TYPE[cls].cmd_id) for cls in kinds)


class Endpoint(ABC):
    """The receive loop, the filter and the counters; a backend reads and writes."""

    def __init__(self, node_id: int, accepts: tuple[type, ...]) -> None:
        self.node_id = node_id
        self.accepts = accepts
        self.stats = EndpointStats()
        self.pending: deque[Any] = deque()  # what a read completed and nobody took yet

    def recv(self, timeout_s: float) -> Message | None:
        """The next message for this side within ``timeout_s``, or None."""
        return self._as_message(self.read(timeout_s, express=False))

    def read(self, timeout_s: float, express: bool) -> Any:
        """The next item for this side within ``timeout_s`` (None at the timeout): a message,
        or with ``express`` a SENSOR's bytes as they were read."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        pending = self.pending
        while True:
            if pending:
                return pending.popleft()
            remaining = max(deadline - time.monotonic(), 0.0)
            got = self._read_raw(remaining, express)
            if got is not None:
                return got
            if remaining <= 0.0 and not pending:
                return None

    def send(self, msg: Message) -> None:
        self.write_frame(self.encode(msg))

    def _as_message(self, item: Any) -> Message | None:
        """An item of ``pending`` as the message it is (a backend may queue frames)."""
        return item

    @abstractmethod
    def _read_raw(self, timeout_s: float, express: bool) -> Any:
        """Wait up to ``timeout_s`` for the wire once; queue in ``pending`` what is for this
        side; return an item to hand over as it came (the express path), else None."""

    @abstractmethod
    def encode(self, msg: Message) -> Any:
        """``msg`` as this wire's frame."""

    @abstractmethod
    def write_frame(self, frame: Any) -> None:
        """Put one frame on the wire (counted in ``stats.sent``)."""

    def taken(self) -> None:
        """The caller's decision took the SENSOR bytes the express read returned last."""
        self.stats.received += 1

    def declined(self, data: bytes | bytearray) -> None:
        """The caller's decision declined them (a wrong length, a value outside its signal)."""
        self.stats.malformed += 1

    def _read_failed(self, exc: OSError) -> None:
        """A read raised: by default the error goes up."""
        raise exc

    def _write_failed(self, exc: OSError) -> None:
        """A write raised: by default the error goes up."""
        raise exc


class FdEndpoint(Endpoint):
    """A serial port or a pty by its descriptor: select() and os.read(), the stream decoder,
    one os.write() a frame (the descriptor must be non-blocking)."""

    def __init__(self, fd: int, node_id: int, accepts: tuple[type, ...]) -> None:
        super().__init__(node_id, accepts)
        self.fd = fd
        self.decoder = SerialStreamDecoder()
        self._whole_read = False  # the last express item was a whole read the decoder never saw

    def _read_raw(self, timeout_s: float, express: bool) -> bytes | None:
        ready, _, _ = select.select([self.fd], [], [], timeout_s)
        if not ready:
            return None
        try:
            chunk = os.read(self.fd, _READ_CHUNK)
        except BlockingIOError:
            # EAGAIN after select(): another process reads this descriptor and took the bytes first
            self.stats.raced_reads += 1
            return None
        except OSError as exc:
            self._read_failed(exc)
            return None
        if not chunk:
            self._empty_read()
            return None
        if express and self.decoder.between_frames:
            # The cycle's read is nearly always exactly our SENSOR frame: the caller's decision
            # takes it as it came, or declines it to the stream decoder.
            self._whole_read = True
            return chunk
        self._feed(chunk)
        return None

    def read(self, timeout_s: float, express: bool) -> Any:
        self._whole_read = False  # until a whole read is handed over as it came
        return super().read(timeout_s, express)

    def _feed(self, data: bytes) -> None:
        mine, foreign = self.decoder.feed_for(data, self.node_id, self.accepts)
        for msg, frame in mine:
            self.pending.append(self._queued(msg, frame))
        self.stats.received += len(mine)
        self.stats.foreign += foreign
        self.stats.malformed = self.decoder.stats.rejected

    def _queued(self, msg: Message, frame: bytes) -> Any:
        """What goes into ``pending`` for a decoded frame: the message (a backend may keep
        the frame instead, for its express path)."""
        return msg

    def _empty_read(self) -> None:
        """Nothing, after select() said ready: on a tty read with VMIN = 0, another reader
        took the bytes first (a backend may check for a hung-up tty)."""
        self.stats.raced_reads += 1

    def taken(self) -> None:
        if self._whole_read:  # the read itself was the frame: the stream decoder never saw it
            self.decoder.count_fast_frame()
            self.stats.received += 1

    def declined(self, data: bytes | bytearray) -> None:
        if self._whole_read:
            self._feed(bytes(data))
        # a frame the stream decoder cut out was checked and counted already

    def encode(self, msg: Message) -> bytes:
        return encode_serial(msg, self.node_id)

    def write_frame(self, frame: bytes | memoryview) -> None:
        try:
            written = os.write(self.fd, frame)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            self._write_failed(exc)
            return
        if written < len(frame):
            self._short_write(frame, written)
        else:
            self.stats.sent += 1

    def _short_write(self, frame: bytes | memoryview, written: int) -> None:
        """The descriptor took ``written`` bytes of ``frame`` (its buffer full): by default the
        frame is dropped and counted."""
        self.stats.tx_overflow += 1


class BusEndpoint(Endpoint):
    """A python-can bus: frames with the ids of ``accepts`` for ``node_id`` are decoded, every
    other one is foreign without a decode (on udp_multicast our own frames come back)."""

    def __init__(self, bus: Any, node_id: int, accepts: tuple[type, ...]) -> None:
        super().__init__(node_id, accepts)
        self.bus = bus
        self._wanted_ids = arbitration_ids(node_id, accepts)
        self._sensor_id = arbitration_id(node_id, SCHEMA_BY_TYPE[Sensor].cmd_id)

    def _read_raw(self, timeout_s: float, express: bool) -> bytearray | None:
        import can

        try:
            frame = self.bus.recv(timeout=timeout_s)
        except (can.CanError, OSError) as exc:
            self._read_failed(exc)
            return None
        if frame is None:
            return None
        self._on_frame(frame)
        if express and frame.arbitration_id == self._sensor_id and is_classical_data_frame(frame):
            return frame.data  # for the caller's decision, which says whether it took them
        if frame.arbitration_id not in self._wanted_ids:
            self.stats.foreign += 1
            return None
        try:
            _, msg = decode_can(frame)
        except ProtocolError:
            self.stats.malformed += 1
            return None
        self.stats.received += 1
        self.pending.append(msg)
        return None

    def _on_frame(self, frame: Any) -> None:
        """Every frame read or written (a backend may log it)."""

    def encode(self, msg: Message) -> Any:
        return encode_can(msg, self.node_id)

    def write_frame(self, frame: Any) -> None:
        import can

        try:
            self.bus.send(frame)
        except (can.CanError, OSError) as exc:
            self._write_failed(exc)
            return
        self.stats.sent += 1
        self._on_frame(frame)

