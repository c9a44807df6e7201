"""Decoders given arbitrary input return a valid message or raise ProtocolError, nothing else.

2,000 hypothesis cases per decoder in the default run, 100,000 under
``-m slow``. Inputs are biased towards almost-valid frames (right ids, right
lengths, correct CRC) so the fuzzing reaches the payload decoder instead of
stopping at the first check.
"""

from __future__ import annotations

import binascii
import random

import can
import pytest
from cobs import cobs
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from firmware_protocol import (
    ALL_MESSAGE_TYPES,
    MAX_NODE_ID,
    ProtocolError,
    SerialStreamDecoder,
    decode_can,
    decode_serial_frame,
    encode_can,
    encode_serial,
)
from firmware_protocol.dbc import DATABASE
from tests.strategies import random_message

DEFAULT = settings(max_examples=2_000, deadline=None, database=None,
                   suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=100_000, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])

MESSAGE_LENGTHS = sorted({m.length for m in DATABASE.messages})


def _valid_pool(size: int = 400) -> list[tuple[int, object, bytes]]:
    # A fixed pool of (node_id, message, wire frame): drawing from it is far
    # cheaper than building messages with hypothesis, which kept 10,000 cases
    # per decoder from fitting the time budget.
    rng = random.Random(20240603)
    pool = []
    for index in range(size):
        msg = random_message(rng, ALL_MESSAGE_TYPES[index % len(ALL_MESSAGE_TYPES)])
        node = rng.randint(0, MAX_NODE_ID)
        pool.append((node, msg, encode_serial(msg, node)))
    return pool


VALID_POOL = _valid_pool()
valid_entries = st.sampled_from(VALID_POOL)

# (arbitration id, data length) of real messages: random data laid over a real
# layout reaches the signal range and enum checks.
_LAYOUTS = sorted({(encode_can(msg, node).arbitration_id, len(encode_can(msg, node).data))
                   for node, msg, _ in VALID_POOL})
_random_data_on_real_layout = st.builds(
    lambda layout, noise: (layout[0], noise[: layout[1]]),
    st.sampled_from(_LAYOUTS), st.binary(min_size=8, max_size=8),
)


def _data() -> st.SearchStrategy[bytes]:
    exact_lengths = [st.binary(min_size=n, max_size=n) for n in MESSAGE_LENGTHS]
    return st.one_of(*exact_lengths, st.binary(max_size=64))


def _arbitration_ids() -> st.SearchStrategy[int]:
    ours = st.builds(lambda node, cmd: node << 5 | cmd, st.integers(0, MAX_NODE_ID), st.integers(0, 31))
    return st.one_of(ours, st.integers(-(1 << 40), 1 << 40))


# (is_extended_id, is_remote_frame, is_error_frame, is_fd): mostly plain data frames.
_FLAGS = [(False, False, False, False)] * 6 + [
    (True, False, False, False), (False, True, False, False), (False, False, True, False), (False, False, False, True),
]


def _can_frame(arb_id: int, data: bytes, dlc: int | None, flags: tuple[bool, bool, bool, bool]) -> can.Message:
    extended, remote, error, fd = flags
    return can.Message(arbitration_id=arb_id, data=data, dlc=len(data) if dlc is None else dlc,
                       is_extended_id=extended, is_remote_frame=remote, is_error_frame=error, is_fd=fd,
                       check=False)


def can_frames() -> st.SearchStrategy[can.Message]:
    anything = st.builds(_can_frame, _arbitration_ids(), _data(),
                         st.one_of(st.none(), st.integers(0, 64)), st.sampled_from(_FLAGS))
    almost_valid = st.builds(lambda id_data, flags: _can_frame(id_data[0], id_data[1], None, flags),
                             _random_data_on_real_layout, st.sampled_from(_FLAGS))
    return st.one_of(anything, almost_valid)


def _frame_with_valid_crc(id_bytes: bytes, data: bytes) -> bytes:
    body = id_bytes + data
    return cobs.encode(body + binascii.crc_hqx(body, 0xFFFF).to_bytes(2, "big"))


@st.composite
def _mutated_valid_frame(draw) -> bytes:
    encoded = bytearray(draw(valid_entries)[2][1:-1])
    position = draw(st.integers(0, len(encoded) - 1))
    encoded[position] ^= draw(st.integers(1, 255))
    return bytes(encoded)


def serial_frames() -> st.SearchStrategy[bytes]:
    return st.one_of(
        st.binary(max_size=40),
        st.builds(_frame_with_valid_crc, st.binary(min_size=2, max_size=2), st.binary(max_size=10)),
        _random_data_on_real_layout.map(lambda id_data: _frame_with_valid_crc(id_data[0].to_bytes(2, "little"),
                                                                              id_data[1])),
        _mutated_valid_frame(),
    )


def _assert_valid_result(result, redecode) -> None:
    node_id, msg = result
    assert 0 <= node_id <= MAX_NODE_ID
    assert type(msg) in ALL_MESSAGE_TYPES
    # A decoded message is encodable, and re-encoding is a fixed point (reserved bits aside).
    assert redecode(msg, node_id) == (node_id, msg)


def check_can_decoder(frame: can.Message) -> None:
    try:
        result = decode_can(frame)
    except ProtocolError as exc:
        event(type(exc).__name__)  # --hypothesis-show-statistics shows how deep the cases got
        return
    event("decoded")
    _assert_valid_result(result, lambda msg, node: decode_can(encode_can(msg, node)))


def check_serial_frame_decoder(encoded: bytes) -> None:
    try:
        result = decode_serial_frame(encoded)
    except ProtocolError as exc:
        event(type(exc).__name__)
        return
    event("decoded")
    _assert_valid_result(result, lambda msg, node: decode_serial_frame(encode_serial(msg, node)[1:-1]))


_stream_pieces = st.lists(
    st.one_of(valid_entries, st.binary(max_size=40), serial_frames()), max_size=8,
)


@st.composite
def streams(draw) -> tuple[list[bytes], list[tuple[int, object]]]:
    """A byte stream of valid frames mixed with garbage, cut into arbitrary chunks."""
    pieces = draw(_stream_pieces)
    # Pool entries are (node, message, wire) tuples, garbage is bytes.
    expected = [(piece[0], piece[1]) for piece in pieces if isinstance(piece, tuple)]
    stream = b"".join(piece[2] if isinstance(piece, tuple) else piece for piece in pieces)
    cuts = sorted(draw(st.lists(st.integers(0, len(stream)), max_size=6)))
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)])]
    return chunks, expected


def check_stream_decoder(chunks: list[bytes], expected: list) -> None:
    decoder = SerialStreamDecoder()
    received = []
    for chunk in chunks:
        received.extend(decoder.feed(chunk))  # must never raise
    for node_id, msg in received:
        assert 0 <= node_id <= MAX_NODE_ID and type(msg) in ALL_MESSAGE_TYPES
    # Garbage never costs a well-formed frame (each has its own delimiters).
    remaining = iter(received)
    assert all(any(item == want for item in remaining) for want in expected), (expected, received)
    stats = decoder.stats
    assert stats.frames == len(received)
    assert stats.bytes_discarded <= sum(map(len, chunks))


@DEFAULT
@given(can_frames())
def test_decode_can_returns_a_message_or_raises_protocol_error(frame):
    check_can_decoder(frame)


@DEFAULT
@given(serial_frames())
def test_decode_serial_frame_returns_a_message_or_raises_protocol_error(encoded):
    check_serial_frame_decoder(encoded)


@DEFAULT
@given(streams())
def test_stream_decoder_never_raises_and_never_loses_a_good_frame(case):
    check_stream_decoder(*case)


@pytest.mark.slow
@SLOW
@given(can_frames())
def test_decode_can_fuzz_slow(frame):
    check_can_decoder(frame)


@pytest.mark.slow
@SLOW
@given(serial_frames())
def test_decode_serial_frame_fuzz_slow(encoded):
    check_serial_frame_decoder(encoded)


@pytest.mark.slow
@SLOW
@given(streams())
def test_stream_decoder_fuzz_slow(case):
    check_stream_decoder(*case)
