"""rig.dbc is well-formed and the Python side agrees with it."""

from __future__ import annotations

import ast
import dataclasses
import enum
import subprocess
import sys
import typing
from pathlib import Path

import cantools
import pytest

import firmware_protocol
from firmware_protocol import driver_rules, handshake
from firmware_protocol.dbc import DATABASE, DBC_PATH, PROTOCOL_VERSION
from firmware_protocol.doc_tables import all_signal_tables
from firmware_protocol.errors import ProtocolError, UnknownMessageError, VersionMismatchError
from firmware_protocol.ids import MAX_NODE_ID, arbitration_id, split_arbitration_id
from firmware_protocol.messages import (
    ALL_MESSAGE_TYPES,
    Hello,
    LimitsConfig,
    SetLimits,
    VersionReport,
    WatchdogAction,
)
from firmware_protocol.schema import SCHEMA_BY_TYPE
from tests.strategies import raw_bounds

PACKAGE_DIR = Path(firmware_protocol.__file__).parent


def test_cantools_dump_reads_the_dbc_cleanly():
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DBC_PATH)],
        capture_output=True, text=True, check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "error" not in result.stderr.lower()
    for message in DATABASE.messages:
        assert f"Name:           {message.name}" in result.stdout


def test_dbc_loads_in_strict_mode_with_node_zero_ids_only():
    database = cantools.database.load_file(str(DBC_PATH), strict=True)
    for message in database.messages:
        assert not message.is_extended_frame
        assert 0 <= message.frame_id < 32, f"{message.name} is not a node-0 cmd id"
        assert message.length <= 8  # classical CAN


def test_every_dbc_message_has_exactly_one_dataclass_with_matching_fields():
    assert {cls.DBC_NAME for cls in ALL_MESSAGE_TYPES} == {m.name for m in DATABASE.messages}
    for cls, schema in SCHEMA_BY_TYPE.items():
        assert {f.name for f in dataclasses.fields(cls)} == {s.name for s in schema.dbc.signals}
        assert schema.cmd_id == schema.dbc.frame_id and schema.length == schema.dbc.length


def test_every_signal_has_a_range_that_fits_its_bits():
    for message in DATABASE.messages:
        for signal in message.signals:
            low, high = raw_bounds(signal)
            if signal.is_signed:
                assert -(1 << (signal.length - 1)) <= low <= high <= (1 << (signal.length - 1)) - 1, signal.name
            else:
                assert 0 <= low <= high <= (1 << signal.length) - 1, signal.name
            assert signal.byte_order == "little_endian", f"{message.name}.{signal.name}"


def _enum_fields():
    for cls, schema in SCHEMA_BY_TYPE.items():
        hints = typing.get_type_hints(cls)
        for spec in schema.fields:
            hint = hints[spec.name]
            if isinstance(hint, type) and issubclass(hint, enum.Enum):
                yield cls, spec.name, hint


@pytest.mark.parametrize(("cls", "name", "enum_type"), list(_enum_fields()),
                         ids=lambda v: getattr(v, "__name__", str(v)))
def test_python_enums_mirror_the_dbc_value_tables(cls, name, enum_type):
    signal = SCHEMA_BY_TYPE[cls].dbc.get_signal_by_name(name)
    table = {value: str(choice) for value, choice in signal.choices.items()}
    # IntFlag's NONE (0) is a Python convenience, not a wire bit.
    is_flag = issubclass(enum_type, enum.IntFlag)
    members = {member.value: member.name for member in enum_type if not (is_flag and member.value == 0)}
    assert members == table
    low, high = raw_bounds(signal)
    assert all(low <= value <= high for value in table)


def test_fault_flags_are_single_bits_covering_the_faults_range():
    signal = SCHEMA_BY_TYPE[firmware_protocol.Status].dbc.get_signal_by_name("faults")
    bits = list(signal.choices)
    assert all(bit & (bit - 1) == 0 for bit in bits)
    assert sum(bits) == signal.maximum  # the range admits exactly the defined bits


def test_arbitration_id_puts_the_node_above_the_cmd_id():
    assert arbitration_id(0, 2) == 0x002
    assert arbitration_id(1, 2) == 0x022
    assert arbitration_id(MAX_NODE_ID, 31) == 0x7FF
    for node in (0, 5, MAX_NODE_ID):
        for cmd in (0, 3, 31):
            assert split_arbitration_id(arbitration_id(node, cmd)) == (node, cmd)


@pytest.mark.parametrize(("node", "cmd"), [(-1, 0), (64, 0), (0, 32), (0, -1)])
def test_arbitration_id_rejects_out_of_range_parts(node, cmd):
    with pytest.raises(ProtocolError):
        arbitration_id(node, cmd)


@pytest.mark.parametrize("arb_id", [-1, 0x800, 0x1FFFFFFF])
def test_split_rejects_ids_that_are_not_11_bit(arb_id):
    with pytest.raises(UnknownMessageError):
        split_arbitration_id(arb_id)


def test_protocol_version_comes_from_the_dbc_and_matches_the_start_values():
    assert PROTOCOL_VERSION == tuple(int(x) for x in DATABASE.version.split("."))
    for name in ("HELLO", "VERSION_REPORT"):
        message = DATABASE.get_message_by_name(name)
        assert message.get_signal_by_name("protocol_major").raw_initial == PROTOCOL_VERSION[0]
        assert message.get_signal_by_name("protocol_minor").raw_initial == PROTOCOL_VERSION[1]


def test_handshake_accepts_any_minor_and_rejects_another_major():
    assert handshake.host_hello() == Hello(*PROTOCOL_VERSION)
    major, minor = PROTOCOL_VERSION
    handshake.check_driver_version(VersionReport(major, minor + 7, 2, 3, 4))
    with pytest.raises(VersionMismatchError):
        handshake.check_driver_version(VersionReport(major + 1, minor, 2, 3, 4))
    assert issubclass(VersionMismatchError, ProtocolError)


def test_boot_watchdog_defaults_come_from_the_dbc_start_values():
    # The HIL issue fixes the boot watchdog at 20 ms.
    assert driver_rules.BOOT_WATCHDOG_CONFIG.timeout_us == 20_000
    assert driver_rules.BOOT_WATCHDOG_CONFIG.action is WatchdogAction.BRAKE
    assert driver_rules.STATUS_PERIOD_MS == 100
    assert driver_rules.POWER_PERIOD_MS == 100
    assert driver_rules.STALE_COMMANDS_MAX == 255


def test_boot_limits_are_the_motor_limit_and_the_whole_count_range():
    limits = driver_rules.BOOT_LIMITS_CONFIG
    assert limits.force_limit == pytest.approx(16.5) == driver_rules.MOTOR_FORCE_LIMIT_N
    assert (limits.cart_min_counts, limits.cart_max_counts) == (-32768, 32767)
    # 51,200 counts/m: the full i16 range is the +-0.64 m the spec promises.
    assert limits.cart_max_counts / 51200 == pytest.approx(0.64, abs=0.001)


def test_force_clamp_takes_the_tighter_of_the_set_limit_and_the_motor_limit():
    six = LimitsConfig(6.0, -100, 100)
    assert driver_rules.clamp_force(7.5, six) == 6.0
    assert driver_rules.clamp_force(-9.0, six) == -6.0
    assert driver_rules.clamp_force(-2.25, six) == -2.25
    assert driver_rules.clamp_force(40.0, driver_rules.BOOT_LIMITS_CONFIG) == 16.5
    assert driver_rules.clamp_force(1.0, LimitsConfig(0.0, -1, 1)) == 0.0


def test_cart_window_includes_its_ends_and_is_checked_on_the_32_bit_count():
    window = LimitsConfig(6.0, -25600, 25600)
    assert driver_rules.cart_in_window(-25600, window) and driver_rules.cart_in_window(25600, window)
    assert not driver_rules.cart_in_window(25601, window) and not driver_rules.cart_in_window(-25601, window)
    # The boot window is the 16-bit range; an accumulated count beyond it is outside.
    assert not driver_rules.cart_in_window(40000, driver_rules.BOOT_LIMITS_CONFIG)


@pytest.mark.parametrize(("low", "high", "accepted"), [(-10, 10, True), (-10, -9, True), (5, 5, False), (10, -10, False)])
def test_set_limits_needs_a_non_empty_window(low, high, accepted):
    assert driver_rules.limits_acceptable(SetLimits(6.0, low, high)) is accepted


def test_firmware_protocol_imports_nothing_from_the_rest_of_the_project():
    forbidden = {"rtctl", "plants", "hil"}
    for path in PACKAGE_DIR.glob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            assert not {n.split(".")[0] for n in names} & forbidden, f"{path.name} imports {names}"


def test_public_api_is_exported():
    for name in ("ProtocolError", "encode_can", "decode_can", "encode_serial", "SerialStreamDecoder",
                 "wire_cycle", "cycle_delta", "Sensor", "Command"):
        assert name in firmware_protocol.__all__
        assert hasattr(firmware_protocol, name)


def test_protocol_doc_signal_tables_match_the_dbc():
    doc = PACKAGE_DIR.parent / "docs" / "protocol.md"
    if not doc.exists():
        pytest.skip("docs/ not present (installed package)")
    text = doc.read_text()
    for name, table in all_signal_tables().items():
        assert table in text, f"docs/protocol.md table for {name} is stale: python -m firmware_protocol.doc_tables"
