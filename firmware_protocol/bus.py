"""Opening a python-can bus for the rig's wire: the one place in the tree where one is made.

Both sides (the daemon's link, the HIL rig, the probe, the profiler's responder) open their
bus here, so the rule that keeps bench traffic off the lab network is kept once: the
``udp_multicast`` interface, the bench's stand-in for kernel CAN on machines without
SocketCAN, opens only inside a private network namespace (loopback only), always with a
hop limit of 1. A test scans the tree for any other ``can.Bus(`` call.
"""

from __future__ import annotations

from typing import Any, Iterable

# Interfaces whose driver filters by id below Python (in the kernel for socketcan): there a
# receive filter costs nothing and spares the receiver a wake-up for every frame it would
# drop (on a real bus: the other nodes' traffic; on vcan, our own echoes). On the others
# (udp_multicast, virtual) python-can filters in Python after the receive, which costs more
# per frame than the receivers' own check by id, so there they keep that check alone.
NATIVE_FILTER_INTERFACES = frozenset({"socketcan"})
STANDARD_ID_MASK = 0x7FF


def receive_filters(arbitration_ids: Iterable[int]) -> list[dict[str, Any]]:
    """python-can ``can_filters`` that pass exactly these standard (11-bit) ids."""
    return [{"can_id": arb_id, "can_mask": STANDARD_ID_MASK, "extended": False}
            for arb_id in sorted(set(arbitration_ids))]


def native_filters(interface: str, arbitration_ids: Iterable[int]) -> list[dict[str, Any]] | None:
    """The receive filters to give ``interface``'s bus: those of the ids where the interface
    filters natively, else None (no filter: the receiver checks ids itself)."""
    ids = list(arbitration_ids)
    return receive_filters(ids) if ids and interface in NATIVE_FILTER_INTERFACES else None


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
             hint: str = "", receive_ids: Iterable[int] = (), **extra: Any) -> Any:
    """A python-can bus on ``interface``/``channel`` (``port`` for udp_multicast, ``bitrate``
    for hardware interfaces; ``receive_ids``: the ids this side takes, a receive filter where
    the interface filters natively; ``extra`` passed on, e.g. ``receive_own_messages``).

    Raises MulticastOutsideNamespace (an OSError, with ``hint`` appended: how to start the
    bench in a namespace) before any socket exists when udp_multicast is asked for outside a
    private network namespace.
    """
    import can

    kwargs: dict[str, Any] = {"interface": interface, "channel": channel, **extra}
    filters = native_filters(interface, receive_ids)
    if filters is not None:
        kwargs["can_filters"] = filters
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
