"""One place opens a CAN bus (firmware_protocol.bus), one makes or joins a network namespace
(firmware_protocol.netns), and the udp_multicast guard holds."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from firmware_protocol.bus import MulticastOutsideNamespace, in_private_network_namespace, open_bus

ROOT = Path(__file__).resolve().parent.parent
OPENER = re.compile(r"\bcan\.(interface\.)?Bus\(|\bBus\(\s*interface\s*=|udp_multicast\.UdpMulticastBus\(")


def _lines_matching(pattern: re.Pattern, except_in: Path) -> list[str]:
    """Every line of the shipped packages that ``pattern`` matches, outside ``except_in``."""
    where = []
    for package in ("rtctl", "hil", "firmware_protocol"):
        for path in (ROOT / package).rglob("*.py"):
            if path == except_in:
                continue
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line):
                    where.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    return where


def test_no_bus_is_opened_anywhere_but_the_wire_endpoint():
    where = _lines_matching(OPENER, ROOT / "firmware_protocol" / "bus.py")
    assert not where, "a bus opened outside firmware_protocol/bus.py:\n" + "\n".join(where)


NAMESPACE_CALL = re.compile(r"\b(unshare|setns)\(|CLONE_NEWNET\s*=")


def test_no_namespace_is_made_or_joined_anywhere_but_the_namespace_module():
    where = _lines_matching(NAMESPACE_CALL, ROOT / "firmware_protocol" / "netns.py")
    assert not where, "a namespace made outside firmware_protocol/netns.py:\n" + "\n".join(where)
    assert NAMESPACE_CALL.search('    if ctypes.CDLL(None).unshare(0x40000000) != 0:')


def test_the_scan_would_see_an_opener():
    assert OPENER.search("        bus = can.Bus(interface='udp_multicast', channel=g)")
    assert OPENER.search("can.interface.Bus(**kwargs)")


def test_udp_multicast_is_refused_outside_a_private_namespace_before_any_socket():
    if in_private_network_namespace():
        pytest.skip("this process is in a private network namespace: multicast would open here")
    with pytest.raises(MulticastOutsideNamespace, match="private network namespace.*: start it in one"):
        open_bus("udp_multicast", "239.74.163.2", port=43113, hint="start it in one")


def test_a_virtual_bus_opens_and_carries_a_frame():
    import can

    a = open_bus("virtual", "wire-endpoint-test", receive_own_messages=False)
    b = open_bus("virtual", "wire-endpoint-test")
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()


def test_the_receive_filters_pass_exactly_this_sides_messages_for_its_node():
    """The filter data open_bus gives a natively filtering interface, applied by python-can
    itself on a real (virtual) bus: the host of node 3 gets node 3's driver messages only."""
    import can

    import firmware_protocol as fp
    from firmware_protocol.bus import receive_filters
    from firmware_protocol.schema import SCHEMA_BY_TYPE

    ids = [fp.arbitration_id(3, SCHEMA_BY_TYPE[cls].cmd_id) for cls in fp.DRIVER_MESSAGES]
    sensor = fp.Sensor(cycle=1, cart_counts=0, pend_counts=0, driver_time_us=0, state=fp.DriverState.ENABLED,
                       command_missed=False, watchdog_armed=True)
    driver = open_bus("virtual", "filter-test", receive_own_messages=False)
    host = open_bus("virtual", "filter-test", can_filters=receive_filters(ids))
    try:
        driver.send(fp.encode_can(fp.Sync(cycle=1), 3))         # a host message (an echo of ours)
        driver.send(fp.encode_can(sensor, 4))                  # another node's
        extended = fp.encode_can(sensor, 3)
        extended.is_extended_id = True                         # our id, but extended
        driver.send(extended)
        driver.send(fp.encode_can(sensor, 3))                  # ours
        got = [host.recv(timeout=0.3) for _ in range(2)]
        assert [fp.decode_can(m) for m in got if m is not None] == [(3, sensor)]
    finally:
        driver.shutdown()
        host.shutdown()


def test_filters_go_only_to_interfaces_that_filter_below_python():
    from firmware_protocol.bus import native_filters

    assert native_filters("socketcan", [0x65, 0x64]) == [
        {"can_id": 0x64, "can_mask": 0x7FF, "extended": False}, {"can_id": 0x65, "can_mask": 0x7FF, "extended": False}]
    assert native_filters("udp_multicast", [0x65]) is None and native_filters("virtual", [0x65]) is None
    assert native_filters("socketcan", []) is None
