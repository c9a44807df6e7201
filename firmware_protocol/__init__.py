"""Wire protocol between the rtctl host and the cart-pendulum motor driver.

``rig.dbc`` defines every message; this package encodes and decodes them over
CAN (python-can frames) and over a serial byte stream (CRC-16 + COBS), and
helps the receiver check the cycle counters. It imports nothing from rtctl,
plants or hil. The full specification is docs/protocol.md.

Typical host cycle::

    bus.send(encode_can(Sync(cycle=wire_cycle(k)), node_id))
    node, sensor = decode_can(bus.recv(timeout))
    ...
    bus.send(encode_can(Command(cycle=sensor.cycle, force=force_n), node_id))
"""

from .can_codec import can_frame, decode_can, encode_can, is_classical_data_frame
from .dbc import DBC_PATH, PROTOCOL_VERSION
from .errors import (
    ChecksumError,
    EncoderMismatchError,
    FramingError,
    LengthError,
    ProtocolError,
    SignalValueError,
    UnknownMessageError,
    VersionMismatchError,
)
from .handshake import (
    ENCODER_REPORT_SINCE_MINOR,
    check_driver_version,
    check_encoder_report,
    encoder_report,
    host_hello,
    is_compatible,
)
from .ids import MAX_NODE_ID, arbitration_id, split_arbitration_id
from .messages import (
    ALL_MESSAGE_TYPES,
    Command,
    Control,
    ControlRequest,
    DriverState,
    EncoderReport,
    EStop,
    EstopReason,
    FaultFlags,
    Hello,
    LimitsConfig,
    Message,
    Power,
    Sensor,
    SetLimits,
    SetWatchdog,
    Status,
    Sync,
    VersionReport,
    WatchdogAction,
    WatchdogConfig,
)
from .sequence import CYCLE_MODULUS, cycle_delta, wire_cycle
from .serial_framing import (
    MAX_WIRE_FRAME,
    SerialStreamDecoder,
    SerialStreamStats,
    decode_serial_frame,
    encode_serial,
    serial_frame,
)
from .schema import DRIVER_MESSAGES, HOST_MESSAGES

__all__ = [
    "ALL_MESSAGE_TYPES", "CYCLE_MODULUS", "DBC_PATH", "DRIVER_MESSAGES", "ENCODER_REPORT_SINCE_MINOR", "HOST_MESSAGES",
    "MAX_NODE_ID", "MAX_WIRE_FRAME", "PROTOCOL_VERSION",
    "ChecksumError", "Command", "Control", "ControlRequest",
    "DriverState", "EStop", "EncoderMismatchError", "EncoderReport", "EstopReason", "FaultFlags", "FramingError",
    "Hello", "LengthError", "LimitsConfig", "Message", "Power",
    "ProtocolError", "Sensor", "SerialStreamDecoder",
    "SerialStreamStats", "SetLimits", "SetWatchdog", "SignalValueError", "Status", "Sync", "UnknownMessageError",
    "VersionMismatchError", "VersionReport", "WatchdogAction", "WatchdogConfig",
    "arbitration_id", "can_frame", "check_driver_version", "check_encoder_report", "cycle_delta", "decode_can",
    "decode_serial_frame", "encode_can", "encode_serial", "encoder_report", "host_hello", "is_classical_data_frame",
    "is_compatible", "serial_frame",
    "split_arbitration_id", "wire_cycle",
]
