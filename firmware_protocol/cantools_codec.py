"""Message dataclass <-> CAN data bytes through cantools' own encode/decode.

One of the three codecs, each with one job: this one is the oracle and the
cold path (every message object the CAN and serial codecs, the HIL and the
tests encode or decode); the compiled plans (:mod:`njit_frames`) are the hot
path, tested against this one; the C codec (``c/``) is the firmware's.
"""

from __future__ import annotations

import bitstruct
from cantools.database.errors import DecodeError, EncodeError

from .errors import LengthError, SignalValueError, UnknownMessageError
from .messages import Message
from .schema import SCHEMA_BY_CMD_ID, schema_for

# What cantools/bitstruct raise for values the wire cannot carry: out of range
# (EncodeError), NaN (ValueError from round), infinity (OverflowError), wrong
# type (TypeError/KeyError/AttributeError), raw value wider than its bits
# (bitstruct.Error).
_ENCODE_FAILURES = (EncodeError, ValueError, OverflowError, TypeError, KeyError, AttributeError, bitstruct.Error)


def encode_payload(msg: Message) -> tuple[int, bytes]:
    """Return ``(cmd_id, data)`` for ``msg``; ProtocolError if a value does not fit its signal."""
    schema = schema_for(msg)
    try:
        data = schema.dbc.encode(schema.signal_values(msg), scaling=True, strict=True)
    except _ENCODE_FAILURES as exc:
        raise SignalValueError(f"cannot encode {msg!r}: {exc}") from None
    return schema.cmd_id, data


def decode_payload(cmd_id: int, data: bytes | bytearray | memoryview) -> Message:
    """Decode the data bytes of message ``cmd_id``; ProtocolError on anything malformed."""
    schema = SCHEMA_BY_CMD_ID[cmd_id] if 0 <= cmd_id < len(SCHEMA_BY_CMD_ID) else None
    if schema is None:
        raise UnknownMessageError(f"unknown cmd_id {cmd_id:#x}")
    if len(data) != schema.length:
        raise LengthError(f"{schema.dbc.name} needs {schema.length} data bytes, got {len(data)}")
    try:
        decoded = schema.dbc.decode(bytes(data), decode_choices=False, scaling=True)
    except DecodeError as exc:  # cannot happen for a correct length, but never leak it
        raise LengthError(f"cannot decode {schema.dbc.name}: {exc}") from None
    return schema.build(decoded)
