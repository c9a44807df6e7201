"""Protocol messages <-> python-can frames (classical CAN, 11-bit ids)."""

from __future__ import annotations

import can

from .errors import FramingError, LengthError, UnknownMessageError
from .cantools_codec import decode_payload, encode_payload
from .ids import CMD_ID_BITS, MAX_CMD_ID, MAX_STANDARD_ID, arbitration_id
from .messages import Message


def encode_can(msg: Message, node_id: int = 0) -> can.Message:
    """Build the CAN frame carrying ``msg`` for driver ``node_id`` (0..63)."""
    cmd_id, data = encode_payload(msg)
    return can_frame(arbitration_id(node_id, cmd_id), data)


def can_frame(arb_id: int, data: bytes) -> can.Message:
    """The classical CAN data frame of already-encoded data bytes."""
    return can.Message(
        arbitration_id=arb_id,
        data=data,
        is_extended_id=False,
        check=False,  # our own ids and lengths are valid by construction; skip the cost
    )


def is_classical_data_frame(frame: can.Message) -> bool:
    """True for a frame ``decode_can`` would not reject for its kind: classical, data,
    standard id, DLC agreeing with the data."""
    return not (frame.is_remote_frame or frame.is_error_frame or frame.is_fd or frame.is_extended_id) \
        and frame.data is not None and frame.dlc == len(frame.data)


def decode_can(frame: can.Message) -> tuple[int, Message]:
    """Return ``(node_id, message)`` of a received frame.

    Raises ProtocolError (and nothing else) for anything this protocol never
    sends: extended ids, remote/error/CAN FD frames, a DLC that disagrees with
    the data, unknown ids, wrong lengths and out-of-range values.
    """
    if frame.is_remote_frame or frame.is_error_frame or frame.is_fd:
        raise FramingError(f"not a classical CAN data frame: {frame!r}")
    arb_id = frame.arbitration_id
    if frame.is_extended_id or not isinstance(arb_id, int) or not 0 <= arb_id <= MAX_STANDARD_ID:
        raise UnknownMessageError(f"not an 11-bit standard id: {arb_id!r}")
    data = frame.data
    if data is None:
        data = b""
    if frame.dlc != len(data):
        raise LengthError(f"DLC {frame.dlc} disagrees with {len(data)} data bytes")
    return arb_id >> CMD_ID_BITS, decode_payload(arb_id & MAX_CMD_ID, data)
