"""Every message survives both transports, for every node id; encoders reject what the wire cannot carry."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import (
    ALL_MESSAGE_TYPES,
    Command,
    Control,
    ControlRequest,
    DriverState,
    EStop,
    FaultFlags,
    ProtocolError,
    Power,
    Sensor,
    SetLimits,
    SetWatchdog,
    SignalValueError,
    Status,
    Sync,
    WatchdogAction,
    decode_can,
    decode_serial_frame,
    encode_can,
    encode_serial,
)
from firmware_protocol.serial_framing import DELIMITER, MAX_WIRE_FRAME
from tests.strategies import messages_of

node_ids = st.integers(0, 63)
ROUND_TRIP = settings(max_examples=300, deadline=None, database=None)


def _serial_round_trip(wire: bytes):
    assert wire.startswith(DELIMITER) and wire.endswith(DELIMITER)
    assert DELIMITER not in wire[1:-1]
    return decode_serial_frame(wire[1:-1])


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_every_message_round_trips_over_can_and_serial(cls):
    @ROUND_TRIP
    @given(msg=messages_of(cls), node_id=node_ids)
    def check(msg, node_id):
        frame = encode_can(msg, node_id)
        assert isinstance(frame, can.Message)
        assert not frame.is_extended_id and frame.dlc == len(frame.data) <= 8
        assert frame.arbitration_id >> 5 == node_id
        assert decode_can(frame) == (node_id, msg)

        wire = encode_serial(msg, node_id)
        assert len(wire) <= MAX_WIRE_FRAME
        assert _serial_round_trip(wire) == (node_id, msg)
        # The serial payload is the CAN id and data field, byte for byte.
        assert wire == encode_serial(decode_can(frame)[1], node_id)

    check()


def test_sensor_bit_layout_matches_the_documented_example():
    sensor = Sensor(cycle=0x1234, cart_counts=-2, pend_counts=1024, driver_time_us=0xABC,
                    state=DriverState.ENABLED, command_missed=False, watchdog_armed=True)
    frame = encode_can(sensor, node_id=1)
    assert frame.arbitration_id == 0x022
    # cycle LE, cart -2 LE, pend 1024 LE, then time low byte, time high nibble | state<<4 | armed<<7
    assert bytes(frame.data) == bytes.fromhex("3412feff0004bc9a")


def test_command_force_is_integer_millinewtons_on_the_wire():
    frame = encode_can(Command(cycle=7, force=-1.5))
    assert int.from_bytes(frame.data[2:4], "little", signed=True) == -1500
    # Off-grid values round to the nearest millinewton.
    assert decode_can(encode_can(Command(cycle=7, force=1.2346)))[1].force == pytest.approx(1.235, abs=1e-12)


@pytest.mark.parametrize("force", [16.5, -16.5, 0.0])
def test_force_limits_encode(force):
    assert decode_can(encode_can(Command(cycle=0, force=force)))[1].force == pytest.approx(force)


@pytest.mark.parametrize("bad", [
    Command(cycle=0, force=16.6),
    Command(cycle=0, force=-17.0),
    Command(cycle=0, force=math.nan),
    Command(cycle=0, force=math.inf),
    Command(cycle=65536, force=0.0),
    Command(cycle=-1, force=0.0),
    Command(cycle="3", force=0.0),
    Sync(cycle=1 << 16),
    SetWatchdog(timeout_us=100, action=WatchdogAction.COAST),  # below the DBC minimum
    Control(request=0),
    EStop(reason=7),
    Status(DriverState.IDLE, False, WatchdogAction.COAST, False, FaultFlags(1 << 12), 0, 0.0, 0),
    SetLimits(force_limit=-0.5, cart_min_counts=0, cart_max_counts=1),  # a limit is a magnitude
    SetLimits(force_limit=17.0, cart_min_counts=0, cart_max_counts=1),  # above the motor's 16.5 N
    SetLimits(force_limit=6.0, cart_min_counts=-32769, cart_max_counts=1),
    Power(bus_voltage=-1.0, motor_current=0.0),
    Power(bus_voltage=24.0, motor_current=40.0),
])
def test_encoders_reject_values_the_wire_cannot_carry(bad):
    with pytest.raises(SignalValueError):
        encode_can(bad)
    with pytest.raises(ProtocolError):
        encode_serial(bad)


def test_encoders_reject_foreign_objects_and_bad_node_ids():
    with pytest.raises(ProtocolError):
        encode_can(object())
    with pytest.raises(ProtocolError):
        encode_can(Sync(cycle=1), node_id=64)
    with pytest.raises(ProtocolError):
        encode_serial(Sync(cycle=1), node_id=-1)


def test_enums_and_flags_decode_to_their_python_types():
    status = Status(DriverState.FAULT, True, WatchdogAction.BRAKE, True,
                    FaultFlags.WATCHDOG | FaultFlags.ESTOP_INPUT, 65535, 16.5, 255)
    _, decoded = decode_can(encode_can(status))
    assert decoded.state is DriverState.FAULT
    assert decoded.watchdog_action is WatchdogAction.BRAKE
    assert isinstance(decoded.faults, FaultFlags) and FaultFlags.ESTOP_INPUT in decoded.faults
    assert decoded.watchdog_armed is True
    _, control = decode_can(encode_can(Control(ControlRequest.RESET_FAULT)))
    assert control.request is ControlRequest.RESET_FAULT


def test_set_limits_and_power_layouts_match_the_documented_examples():
    limits = encode_can(SetLimits(force_limit=6.0, cart_min_counts=-25600, cart_max_counts=25600), node_id=1)
    assert limits.arbitration_id == 0x02A
    # 6000 mN LE, -25600 LE, 25600 LE
    assert bytes(limits.data) == bytes.fromhex("7017009c0064")
    power = encode_can(Power(bus_voltage=24.01, motor_current=-3.2), node_id=1)
    assert power.arbitration_id == 0x02C
    # 2401 x 10 mV LE, -3200 mA LE
    assert bytes(power.data) == bytes.fromhex("610980f3")
