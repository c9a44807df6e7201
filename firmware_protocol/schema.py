"""Bind each message dataclass to its DBC message definition.

The binding is by name only (``cls.DBC_NAME``); the frame id, length, signal
order, ranges and scales all come from ``rig.dbc``. At import this module
checks that every dataclass field is a DBC signal and vice versa, so the
Python classes cannot drift from the database unnoticed.
"""

from __future__ import annotations

import enum
import typing
from dataclasses import dataclass, fields
from typing import Any, Callable

from cantools.database.can import Message as DbcMessage

from .dbc import DATABASE
from .errors import ProtocolError, SignalValueError
from .ids import MAX_CMD_ID
from .messages import ALL_MESSAGE_TYPES, Message


@dataclass(frozen=True, slots=True)
class FieldSpec:
    """How one signal's decoded physical value becomes a dataclass field."""

    name: str
    lowest: float  # DBC minimum, widened by cantools' own encode tolerance
    highest: float  # DBC maximum, widened likewise
    to_field: Callable[[Any], Any]  # int/float/bool/enum conversion; raises KeyError/ValueError


@dataclass(frozen=True, slots=True)
class MessageSchema:
    """Everything the codecs need to know about one message type."""

    cls: type
    dbc: DbcMessage
    cmd_id: int  # the DBC frame id, i.e. the id of node 0
    length: int  # exact data length in bytes
    fields: tuple[FieldSpec, ...]  # in dataclass field order

    def signal_values(self, msg: Message) -> dict[str, Any]:
        """Physical signal values of ``msg`` keyed by DBC signal name."""
        return {spec.name: getattr(msg, spec.name) for spec in self.fields}

    def build(self, decoded: typing.Mapping[str, Any]) -> Message:
        """Validate decoded physical values against the DBC and build the dataclass.

        Raises ProtocolError for a value outside the signal's DBC range or not
        in the field's enum, i.e. bit patterns the peer must never send.
        """
        values = []
        for spec in self.fields:
            value = decoded[spec.name]
            if not spec.lowest <= value <= spec.highest:
                raise SignalValueError(
                    f"{self.dbc.name}.{spec.name}={value} outside [{spec.lowest}, {spec.highest}]"
                )
            try:
                values.append(spec.to_field(value))
            except (KeyError, ValueError):
                raise SignalValueError(f"{self.dbc.name}.{spec.name}={value} is not a valid value") from None
        return self.cls(*values)


def _field_converter(hint: Any) -> Callable[[Any], Any]:
    if isinstance(hint, type) and issubclass(hint, enum.IntFlag):
        # Any combination of known bits is valid; the DBC range rejects unknown bits.
        return hint
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        # A dict lookup is several times cheaper than calling the enum class.
        return {member.value: member for member in hint}.__getitem__
    if hint is bool:
        return bool
    if hint is float:
        return float
    if hint is int:
        return int
    raise TypeError(f"unsupported field type {hint!r}")


def _build_schema(cls: type) -> MessageSchema:
    dbc = DATABASE.get_message_by_name(cls.DBC_NAME)
    hints = typing.get_type_hints(cls)
    field_names = [f.name for f in fields(cls)]
    signal_names = [s.name for s in dbc.signals]
    if sorted(field_names) != sorted(signal_names):
        raise RuntimeError(f"{cls.__name__} fields {field_names} != {dbc.name} signals {signal_names}")
    if not 0 <= dbc.frame_id <= MAX_CMD_ID or dbc.is_extended_frame:
        raise RuntimeError(f"{dbc.name}: DBC id {dbc.frame_id:#x} must be a node-0 cmd id 0..{MAX_CMD_ID}")
    specs = []
    for name in field_names:
        signal = dbc.get_signal_by_name(name)
        if signal.minimum is None or signal.maximum is None:
            raise RuntimeError(f"{dbc.name}.{name} needs an explicit [min|max] in rig.dbc")
        # Same slack cantools allows when encoding, so decode(encode(x)) never fails the check.
        slack = abs(signal.scale) * 1e-6
        specs.append(FieldSpec(name, signal.minimum - slack, signal.maximum + slack, _field_converter(hints[name])))
    return MessageSchema(cls, dbc, dbc.frame_id, dbc.length, tuple(specs))


SCHEMA_BY_TYPE: dict[type, MessageSchema] = {cls: _build_schema(cls) for cls in ALL_MESSAGE_TYPES}


def _sent_by(node: str) -> tuple[type, ...]:
    return tuple(cls for cls in ALL_MESSAGE_TYPES if node in (SCHEMA_BY_TYPE[cls].dbc.senders or []))


# Who sends what, from the DBC's transmitter field (never kept by hand): each side's
# receiver takes only the other side's messages for its node.
DRIVER_MESSAGES: tuple[type, ...] = _sent_by("DRIVER")
HOST_MESSAGES: tuple[type, ...] = _sent_by("HOST")

# Indexed by cmd_id (0..31) so the decoders find a schema with one list index.
SCHEMA_BY_CMD_ID: tuple[MessageSchema | None, ...] = tuple(
    next((s for s in SCHEMA_BY_TYPE.values() if s.cmd_id == cmd_id), None) for cmd_id in range(MAX_CMD_ID + 1)
)

if len({s.cmd_id for s in SCHEMA_BY_TYPE.values()}) != len(SCHEMA_BY_TYPE):
    raise RuntimeError("two message classes share a DBC id")
if {m.name for m in DATABASE.messages} != {s.dbc.name for s in SCHEMA_BY_TYPE.values()}:
    raise RuntimeError("every DBC message needs a dataclass in messages.py")


def schema_for(msg: Message) -> MessageSchema:
    """Schema of a message instance; ProtocolError if it is not a protocol message."""
    try:
        return SCHEMA_BY_TYPE[type(msg)]
    except KeyError:
        raise ProtocolError(f"not a protocol message: {type(msg).__name__}") from None

