"""Private network namespaces for python-can's ``udp_multicast`` bus (no kernel CAN needed).

The wire's rule, kept once for both sides (the daemon's tools and the HIL rig): the
multicast bus opens only inside such a namespace (:func:`firmware_protocol.bus.open_bus`
refuses it elsewhere), and this module is how a process gets into one.

Where the kernel has no SocketCAN, the rig and the controller share a
``udp_multicast`` bus on the loopback interface of a network namespace of
their own, so the multicast never touches the host's interfaces and parallel
benches never hear each other (recipe: ../shared/MEASURED.md). Root is needed.

Three ways in:

* ``enter_private_netns()``: the calling process moves into a fresh namespace
  (``unshare(CLONE_NEWNET)``) and sets up loopback multicast; every child it
  starts afterwards inherits it. ``python -m hil --netns`` does this before
  opening the bus and puts its pid in the ready file.
* ``joined(pid)``: a context manager that moves the calling thread into the
  namespace of process ``pid`` (``setns``) and back; sockets created inside
  the block (a ``can.Bus``) stay in that namespace for good. Tests and the
  bench talk to a rig this way.
* ``join_namespace_of(pid)``: the calling thread moves into that namespace for
  good (``python -m hil.netns --join PID -- CMD`` runs CMD there).

A namespace made by unshare disappears by itself when its last process (and
last socket) is gone, so nothing is left to delete.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import subprocess
import sys
from typing import Iterator

CLONE_NEWNET = 0x40000000
MULTICAST_ROUTE = "224.0.0.0/4"  # the IPv4 group worked over lo; the IPv6 default did not (MEASURED.md)

_libc = ctypes.CDLL(None, use_errno=True)


class NetnsError(RuntimeError):
    """A namespace could not be created or joined (usually: not root)."""


def _check(result: int, what: str) -> None:
    if result != 0:
        errno = ctypes.get_errno()
        raise NetnsError(f"{what} failed: {os.strerror(errno)} (network namespaces need root / CAP_SYS_ADMIN)")


def setup_loopback_multicast() -> None:
    """Bring lo up with multicast and route the IPv4 multicast range over it (inside the namespace)."""
    for command in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                    ["ip", "route", "add", MULTICAST_ROUTE, "dev", "lo"]):
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            raise NetnsError(f"{' '.join(command)}: {result.stderr.strip()}")


def enter_private_netns() -> None:
    """Move this process into a new network namespace with loopback multicast (children inherit it)."""
    # os.unshare exists only from Python 3.12; libc's is the same system call.
    _check(_libc.unshare(CLONE_NEWNET), "unshare(CLONE_NEWNET)")
    setup_loopback_multicast()


def netns_path(pid: int) -> str:
    return f"/proc/{pid}/ns/net"


def join_namespace_of(pid: int) -> None:
    """Move the calling thread into the network namespace of process ``pid`` for good."""
    _setns(netns_path(pid))


def _setns(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        _check(_libc.setns(fd, CLONE_NEWNET), f"setns({path})")
    finally:
        os.close(fd)


@contextlib.contextmanager
def joined(pid: int) -> Iterator[None]:
    """Run the block in the network namespace of process ``pid``; sockets made there stay there."""
    own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        _setns(netns_path(pid))
        try:
            yield
        finally:
            _check(_libc.setns(own, CLONE_NEWNET), "setns(back)")
    finally:
        os.close(own)


def private_netns_available() -> tuple[bool, str]:
    """Whether this machine lets us create a namespace with loopback multicast, and why not."""
    probe = "import firmware_protocol.netns as n; n.enter_private_netns()"
    try:
        result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"cannot test network namespaces: {exc}"
    if result.returncode != 0:
        lines = result.stderr.strip().splitlines()
        return False, lines[-1] if lines else "network namespaces unavailable"
    return True, ""
