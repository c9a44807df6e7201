"""The rig's end of the wire: a python-can bus or the master side of a pseudo-terminal.

Both endpoints hand the server only what a driver would act on: host
messages addressed to this node. Everything else is counted and dropped:
frames for other nodes, the rig's own frames coming back (``udp_multicast``
echoes every frame to every socket), and frames the codec rejects.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import os
import select
import tty
from dataclasses import dataclass
from typing import Protocol

import firmware_protocol as fp
from firmware_protocol.bus import open_bus
from firmware_protocol.ids import arbitration_id
from firmware_protocol.schema import SCHEMA_BY_TYPE

from .config import TransportSection
from .faults import TxDecision, corrupt_frame

_READ_CHUNK = 4096


@dataclass
class EndpointStats:
    received: int = 0    # host messages for this node, handed to the rig
    foreign: int = 0     # other nodes, driver-side messages (own echoes)
    malformed: int = 0   # rejected by the codec
    sent: int = 0
    tx_overflow: int = 0  # serial: frames the pty could not take (nobody reading)


class Endpoint(Protocol):
    stats: EndpointStats

    def recv(self, timeout_s: float) -> fp.Message | None: ...

    def send(self, msg: fp.Message, decision: TxDecision | None = None) -> None: ...

    def connect_info(self) -> dict: ...

    def close(self) -> None: ...


class CanEndpoint:
    """A python-can bus: ``udp_multicast`` (in a private netns), ``socketcan`` (vcan0) or ``virtual``."""

    def __init__(self, section: TransportSection, node_id: int) -> None:
        self.section = section
        self.node_id = node_id
        self.stats = EndpointStats()
        extra = {"receive_own_messages": False} if section.interface == "virtual" else {}
        # Ids worth decoding: the host's messages to this node (checked before the codec runs,
        # and filtered below Python where the interface can)
        self._host_ids = frozenset(arbitration_id(node_id, SCHEMA_BY_TYPE[cls].cmd_id) for cls in fp.HOST_MESSAGES)
        self.bus = open_bus(section.interface, section.channel, port=section.port, receive_ids=self._host_ids,
                            hint="start the rig with --netns (or transport.netns = true), or use a pty "
                                 "(transport.kind = 'serial')", **extra)

    def recv(self, timeout_s: float) -> fp.Message | None:
        frame = self.bus.recv(timeout=max(timeout_s, 0.0))
        while frame is not None:
            if frame.arbitration_id in self._host_ids and not frame.is_extended_id:
                try:
                    _, msg = fp.decode_can(frame)
                except fp.ProtocolError:
                    self.stats.malformed += 1
                else:
                    self.stats.received += 1
                    return msg
            else:
                self.stats.foreign += 1
            frame = self.bus.recv(timeout=0.0)  # drain what is already there, never wait twice
        return None

    def send(self, msg: fp.Message, decision: TxDecision | None = None) -> None:
        self.bus.send(fp.encode_can(msg, self.node_id))
        self.stats.sent += 1

    def connect_info(self) -> dict:
        info = {"transport": "can", "interface": self.section.interface, "channel": self.section.channel,
                "node_id": self.node_id}
        if self.section.interface == "udp_multicast":
            info["port"] = self.section.port
        return info

    def close(self) -> None:
        self.bus.shutdown()


class PtyEndpoint:
    """The rig on the master side of a pty pair; the controller opens the slave path with pyserial.

    The rig keeps its own handle on the slave open so the pair survives a
    controller that closes and reopens the port. Writes never block: if
    nobody reads, the frame is dropped and counted in ``tx_overflow``.
    """

    def __init__(self, section: TransportSection, node_id: int) -> None:
        self.section = section
        self.node_id = node_id
        self.stats = EndpointStats()
        self.master, self._slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self._slave)  # no echo or line discipline before the controller's pyserial sets its own
        os.set_blocking(self.master, False)
        self.slave_path = os.ttyname(self._slave)
        self.link = section.serial_link
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)
            os.symlink(self.slave_path, self.link)
        self.decoder = fp.SerialStreamDecoder()
        self.pending: collections.deque[fp.Message] = collections.deque()

    def _feed(self, data: bytes) -> None:
        mine, foreign = self.decoder.feed_for(data, self.node_id, fp.HOST_MESSAGES)
        self.pending.extend(msg for msg, _ in mine)
        self.stats.received += len(mine)
        self.stats.foreign += foreign
        self.stats.malformed = self.decoder.stats.rejected

    def recv(self, timeout_s: float) -> fp.Message | None:
        if not self.pending:
            ready, _, _ = select.select([self.master], [], [], max(timeout_s, 0.0))
            if ready:
                try:
                    self._feed(os.read(self.master, _READ_CHUNK))
                except BlockingIOError:
                    pass
                except OSError as exc:  # EIO: no slave open (cannot happen while we hold one)
                    if exc.errno != errno.EIO:
                        raise
        return self.pending.popleft() if self.pending else None

    def send(self, msg: fp.Message, decision: TxDecision | None = None) -> None:
        wire = fp.encode_serial(msg, self.node_id)
        if decision is not None:
            wire = corrupt_frame(wire, decision)
        try:
            written = os.write(self.master, wire)
        except BlockingIOError:
            written = 0
        if written < len(wire):
            self.stats.tx_overflow += 1
        else:
            self.stats.sent += 1

    def connect_info(self) -> dict:
        return {"transport": "serial", "serial_path": self.slave_path, "serial_link": self.link or None,
                "node_id": self.node_id}

    def close(self) -> None:
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)
        os.close(self.master)
        os.close(self._slave)


def open_endpoint(section: TransportSection, node_id: int) -> Endpoint:
    """The endpoint the config asks for."""
    if section.kind == "serial":
        return PtyEndpoint(section, node_id)
    return CanEndpoint(section, node_id)
