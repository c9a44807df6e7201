"""Opening a python-can bus for the rig's wire: the one place in the tree where one is made.

Both sides (the daemon's link, the HIL rig, the probe, the profiler's responder) open their
bus here, so the rule that keeps bench traffic off the lab network is kept once: the
``udp_multicast`` interface, the bench's stand-in for kernel CAN on machines without
SocketCAN, opens only inside a private network namespace (loopback only), always with a
hop limit of 1. A test scans the tree for any other ``can.Bus(`` call.
"""

from __future__ import annotations

from typing import Any


class MulticastOutsideNamespace(OSError):
    """udp_multicast asked for in a network namespace that has a real interface."""


def in_private_network_namespace() -> bool:
    """True when this thread's network namespace has no interface but loopback.

    That is what the bench's private namespaces look like, and it is the property that
    matters: multicast sent here cannot leave the machine. (Comparing with /proc/1/ns/net
    needs rights a sandboxed root may not have.)
    """
    try:
        with open("/proc/thread-self/net/dev") as table:
            lines = table.read().splitlines()[2:]
    except OSError:
        return False
    names = {line.split(":", 1)[0].strip() for line in lines if ":" in line}
    return names <= {"lo"}


def open_bus(interface: str, channel: str, *, port: int | None = None, bitrate: int | None = None,
             hint: str = "", **extra: Any) -> Any:
    """A python-can bus on ``interface``/``channel`` (``port`` for udp_multicast, ``bitrate``
    for hardware interfaces; ``extra`` passed on, e.g. ``receive_own_messages``).

    Raises MulticastOutsideNamespace (an OSError, with ``hint`` appended: how to start the
    bench in a namespace) before any socket exists when udp_multicast is asked for outside a
    private network namespace.
    """
    import can

    kwargs: dict[str, Any] = {"interface": interface, "channel": channel, **extra}
    if interface == "udp_multicast":
        if not in_private_network_namespace():
            # On the host's own interfaces the multicast group would carry the rig's traffic
            # onto the lab network.
            raise MulticastOutsideNamespace(
                "udp_multicast only inside a private network namespace (loopback only)" + (f": {hint}" if hint else ""))
        kwargs["hop_limit"] = 1
        if port is not None:
            kwargs["port"] = port
    elif interface != "virtual" and bitrate is not None:
        kwargs["bitrate"] = bitrate
    return can.Bus(**kwargs)
