"""The rig's end of the wire: a python-can bus or the master side of a pseudo-terminal.

Both endpoints hand the server only what a driver would act on: host
messages addressed to this node. Everything else is counted and dropped:
frames for other nodes, the rig's own frames coming back (``udp_multicast``
echoes every frame to every socket), and frames the codec rejects.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tty
from typing import Protocol

import firmware_protocol as fp
from firmware_protocol.bus import open_bus
from firmware_protocol.endpoint import BusEndpoint, EndpointStats, FdEndpoint, arbitration_ids

from .config import TransportSection
from .faults import TxDecision, corrupt_frame


class Endpoint(Protocol):
    stats: EndpointStats

    def recv(self, timeout_s: float) -> fp.Message | None: ...

    def send(self, msg: fp.Message, decision: TxDecision | None = None) -> None: ...

    def connect_info(self) -> dict: ...

    def close(self) -> None: ...


class CanEndpoint(BusEndpoint):
    """A python-can bus: ``udp_multicast`` (in a private netns), ``socketcan`` (vcan0) or ``virtual``."""

    def __init__(self, section: TransportSection, node_id: int) -> None:
        self.section = section
        extra = {"receive_own_messages": False} if section.interface == "virtual" else {}
        # the host's messages to this node, filtered below Python where the interface can
        bus = open_bus(section.interface, section.channel, port=section.port,
                       receive_ids=sorted(arbitration_ids(node_id, fp.HOST_MESSAGES)),
                       hint="start the rig with --netns (or transport.netns = true), or use a pty "
                            "(transport.kind = 'serial')", **extra)
        super().__init__(bus, node_id, fp.HOST_MESSAGES)

    def send(self, msg: fp.Message, decision: TxDecision | None = None) -> None:
        self.write_frame(self.encode(msg))

    def connect_info(self) -> dict:
        info = {"transport": "can", "interface": self.section.interface, "channel": self.section.channel,
                "node_id": self.node_id}
        if self.section.interface == "udp_multicast":
            info["port"] = self.section.port
        return info

    def close(self) -> None:
        self.bus.shutdown()


class PtyEndpoint(FdEndpoint):
    """The rig on the master side of a pty pair; the controller opens the slave path with pyserial.

    The rig keeps its own handle on the slave open so the pair survives a
    controller that closes and reopens the port. Writes never block: if
    nobody reads, the frame is dropped and counted in ``tx_overflow``.
    """

    def __init__(self, section: TransportSection, node_id: int) -> None:
        self.section = section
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
        super().__init__(self.master, node_id, fp.HOST_MESSAGES)

    def _read_failed(self, exc: OSError) -> None:
        if exc.errno != errno.EIO:  # EIO: no slave open (cannot happen while we hold one)
            raise exc

    def send(self, msg: fp.Message, decision: TxDecision | None = None) -> None:
        wire = self.encode(msg)
        self.write_frame(corrupt_frame(wire, decision) if decision is not None else wire)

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
