"""The compiled per-cycle frames equal the library path byte for byte: COBS against the
``cobs`` library, the CRC against ``binascii``, whole SENSOR, SYNC and COMMAND frames against
encode_serial and the stream decoder, the CAN payloads against cantools (the oracle), on
random and corrupted input; and they decline exactly what cantools rejects."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol import (
    Command,
    ProtocolError,
    Sensor,
    SerialStreamDecoder,
    Sync,
    arbitration_id,
    encode_serial,
)
from firmware_protocol import cantools_codec
from firmware_protocol.messages import field_names
from firmware_protocol.njit_frames import (
    CRC_TABLE,
    CommandFrameWriter,
    SensorFrameReader,
    SyncFrameWriter,
    cobs_decode,
    cobs_encode,
    command_payload_of,
    command_plan,
    crc16,
    host_plan,
    sensor_from_payload,
    sensor_plan,
    sync_payload_of,
    sync_plan,
)
from firmware_protocol.schema import SCHEMA_BY_TYPE
from firmware_protocol.serial_framing import frame_crc
from tests.strategies import messages_of

MANY = settings(max_examples=1_500, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
NODE = 5


@MANY
@given(data=st.binary(max_size=64))
def test_crc_equals_binascii(data):
    buf = np.frombuffer(data, dtype=np.uint8)
    assert crc16(buf, 0, len(buf), CRC_TABLE) == frame_crc(data)


@MANY
@given(data=st.binary(max_size=253))
def test_cobs_encode_equals_the_library(data):
    out = np.zeros(len(data) + 2, dtype=np.uint8)
    end = cobs_encode(np.frombuffer(data, dtype=np.uint8), len(data), out, 0)
    assert bytes(out[:end]) == cobs.encode(data)


@MANY
@given(data=st.one_of(st.binary(max_size=40), st.binary(max_size=30).map(cobs.encode)))
def test_cobs_decode_equals_the_library_and_fails_where_it_raises(data):
    out = np.zeros(len(data) + 1, dtype=np.uint8)
    n = cobs_decode(np.frombuffer(data, dtype=np.uint8), 0, len(data), out)
    try:
        expected = cobs.decode(data)
    except cobs.DecodeError:
        assert n == -1
    else:
        assert n >= 0 and bytes(out[:n]) == expected


def _one_byte_changed(frame: bytes) -> st.SearchStrategy[bytes]:
    return st.tuples(st.integers(0, len(frame) - 1), st.integers(0, 255)).map(
        lambda e: frame[:e[0]] + bytes([e[1]]) + frame[e[0] + 1:])


_reader = SensorFrameReader(NODE)
_SENSOR_CMD_ID = SCHEMA_BY_TYPE[Sensor].cmd_id


def _values(msg) -> tuple[int, ...]:
    """A SENSOR's field values as the compiled reader gives them (enums and flags as ints)."""
    return tuple(int(getattr(msg, name)) for name in field_names(Sensor))


def _oracle_values(data: bytes) -> tuple[int, ...]:
    """cantools' decode of SENSOR data bytes, as ``_values``; ProtocolError where it rejects them."""
    return _values(cantools_codec.decode_payload(_SENSOR_CMD_ID, data))


def _data_of(msg) -> bytes:
    return cantools_codec.encode_payload(msg)[1]


@MANY
@given(msg=messages_of(Sensor))
def test_every_sensor_frame_reads_as_the_decoder_reads_it(msg):
    frame = encode_serial(msg, NODE)
    (node, decoded), = SerialStreamDecoder().feed(frame)
    assert node == NODE and decoded == msg and _reader.read(frame) == _values(msg)


@MANY
@given(chunk=st.one_of(
    st.binary(max_size=30),
    messages_of(Sensor).map(lambda m: encode_serial(m, NODE)).flatmap(_one_byte_changed),
    st.sampled_from([encode_serial(Sync(cycle=3), NODE), encode_serial(Command(cycle=1, force=1.0), NODE)]),
    messages_of(Sensor).map(lambda m: encode_serial(m, NODE + 1)),   # another node's
    messages_of(Sensor).map(lambda m: encode_serial(m, NODE) * 2),   # two frames in one read
    st.binary(min_size=8, max_size=8).map(lambda d: b"\x00" + cobs.encode(_sensor_body(d)) + b"\x00"),  # any data
))
def test_the_reader_accepts_exactly_one_intact_sensor_frame_and_declines_the_rest(chunk):
    """Whenever the stream decoder finds anything but exactly one valid SENSOR from this node
    in the chunk, the reader declines (and the link takes the decoder's path); otherwise both
    give the same values."""
    decoded = SerialStreamDecoder().feed(chunk)
    one_sensor = (len(decoded) == 1 and decoded[0][0] == NODE and isinstance(decoded[0][1], Sensor)
                  and chunk[:1] == b"\x00" and chunk[-1:] == b"\x00" and chunk[1:-1].count(0) == 0)
    got = _reader.read(chunk)
    if one_sensor:
        assert got == _values(decoded[0][1])
    else:
        assert got is None


def _sensor_body(data: bytes) -> bytes:
    """id + data + CRC of a SENSOR from NODE with arbitrary data bytes (values maybe out of range)."""
    from firmware_protocol.schema import SCHEMA_BY_TYPE

    body = arbitration_id(NODE, SCHEMA_BY_TYPE[Sensor].cmd_id).to_bytes(2, "little") + data
    return body + frame_crc(body).to_bytes(2, "big")


def test_an_out_of_range_state_is_declined():
    data = bytearray(_data_of(Sensor(cycle=1, cart_counts=0, pend_counts=0, driver_time_us=0,
                                     state=0, command_missed=False, watchdog_armed=False)))
    data[7] |= 0x30  # state = 3
    with pytest.raises(ProtocolError):
        _oracle_values(bytes(data))
    assert _reader.read(b"\x00" + cobs.encode(_sensor_body(bytes(data))) + b"\x00") is None


_writer = CommandFrameWriter(NODE)


@MANY
@given(msg=messages_of(Command))
def test_every_command_frame_equals_encode_serial(msg):
    assert bytes(_writer.frame(msg.cycle, msg.force)) == encode_serial(msg, NODE)


@MANY
@given(cycle=st.integers(-5, 70000), force=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                                                       st.floats(-16.6, 16.6)))
def test_the_writer_rounds_like_the_codec_and_declines_what_the_codec_rejects(cycle, force):
    try:
        expected = encode_serial(Command(cycle=cycle, force=force), NODE)
    except ProtocolError:
        assert _writer.frame(cycle, force) is None
    else:
        assert bytes(_writer.frame(cycle, force)) == expected


def test_rounding_at_half_steps_is_the_codecs():
    for force in (0.0005, 0.0015, -0.0025, 16.4995, math.nextafter(0.0005, 1.0)):
        assert bytes(_writer.frame(9, force)) == encode_serial(Command(cycle=9, force=force), NODE), force


_sensor_work = sensor_plan(NODE)


def _payload_values(data: bytes) -> tuple[int, ...] | None:
    signals = sensor_from_payload(np.frombuffer(data, dtype=np.uint8), _sensor_work)
    return tuple(_sensor_work[len(_sensor_work) - signals:].tolist()) if signals else None


@MANY
@given(data=st.one_of(st.binary(min_size=8, max_size=8), st.binary(max_size=12),
                      messages_of(Sensor).map(_data_of)))
def test_the_payload_decoder_gives_the_codecs_values_and_declines_what_it_rejects(data):
    try:
        expected = _oracle_values(data)
    except ProtocolError:
        assert _payload_values(data) is None
    else:
        assert _payload_values(data) == expected


_command_work = command_plan(NODE)


@MANY
@given(cycle=st.integers(-5, 70000), force=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                                                       st.floats(-16.6, 16.6)))
def test_the_command_payload_equals_the_codecs_and_is_declined_where_the_codec_rejects(cycle, force):
    out = np.zeros(8, dtype=np.uint8)
    n = command_payload_of(_command_work, cycle, force, out)
    try:
        expected = _data_of(Command(cycle=cycle, force=force))
    except ProtocolError:
        assert n == 0 and _writer.payload(cycle, force) is None
    else:
        assert bytes(out[:n]) == expected and bytes(_writer.payload(cycle, force)) == expected


_sync_writer = SyncFrameWriter(NODE)


@MANY
@given(msg=messages_of(Sync))
def test_every_sync_frame_and_payload_equal_the_codecs(msg):
    assert bytes(_sync_writer.frame(msg.cycle)) == encode_serial(msg, NODE)
    assert bytes(_sync_writer.payload(msg.cycle)) == _data_of(msg)


@MANY
@given(cycle=st.integers(-70000, 140000))
def test_the_sync_writer_declines_what_the_codec_rejects(cycle):
    out = np.zeros(8, dtype=np.uint8)
    n = sync_payload_of(sync_plan(NODE), cycle, out)
    try:
        expected = encode_serial(Sync(cycle=cycle), NODE)
    except ProtocolError:
        assert n == 0 and _sync_writer.frame(cycle) is None and _sync_writer.payload(cycle) is None
    else:
        assert bytes(out[:n]) == _data_of(Sync(cycle=cycle)) and bytes(_sync_writer.frame(cycle)) == expected


def test_a_plan_for_fields_the_dbc_no_longer_has_is_refused():
    with pytest.raises(ValueError, match="update its"):
        host_plan(Command, NODE, ("force", "cycle"))
    with pytest.raises(ValueError, match="update its"):
        host_plan(Sync, NODE, ("cycle", "extra"))


CAMPAIGN = settings(max_examples=100_000, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.slow
@CAMPAIGN
@given(chunk=st.one_of(
    st.binary(max_size=30),
    messages_of(Sensor).map(lambda m: encode_serial(m, NODE)).flatmap(_one_byte_changed),
    messages_of(Sensor).map(lambda m: encode_serial(m, NODE) * 2),
    st.binary(min_size=8, max_size=8).map(lambda d: b"\x00" + cobs.encode(_sensor_body(d)) + b"\x00"),
))
def test_fuzz_campaign_compiled_reader_agrees_with_the_library_decoder(chunk):
    """The campaign of 10^5 mutated serial reads: the compiled reader and the library's
    stream decoder never disagree, and neither raises anything (run by .ci/run)."""
    test_the_reader_accepts_exactly_one_intact_sensor_frame_and_declines_the_rest.hypothesis.inner_test(chunk)


def test_the_plans_are_laid_out_by_their_named_slots():
    """Each work array is its header, one row per DBC signal (and the SENSOR's decoded values
    after them): the lengths and the header slots the compiled code reads agree with the DBC."""
    from firmware_protocol import njit_frames as nf

    sensor = SCHEMA_BY_TYPE[Sensor]
    plan = sensor_plan(NODE)
    n = len(sensor.fields)
    assert len(plan) == nf.S_HEADER + nf.S_ROW * n + n
    assert (plan[nf.S_DATA_BYTES], plan[nf.S_SIGNALS]) == (sensor.length, n)
    assert bytes([plan[nf.S_ID_LO], plan[nf.S_ID_HI]]) == arbitration_id(NODE, sensor.cmd_id).to_bytes(2, "little")
    cart = [spec.name for spec in sensor.fields].index("cart_counts")
    row = plan[nf.S_HEADER + nf.S_ROW * cart:][:nf.S_ROW]
    signal = sensor.dbc.get_signal_by_name("cart_counts")
    assert (row[nf.R_SHIFT], row[nf.R_MASK]) == (signal.start, (1 << signal.length) - 1)

    command = SCHEMA_BY_TYPE[Command]
    work = command_plan(NODE)
    m = len(command.fields)
    head = nf.C_VALUES + m
    assert len(work) == head + nf.C_HEADER + nf.C_ROW * m
    assert (work[nf.C_SIGNALS], work[head + nf.H_DATA_BYTES], work[head + nf.H_SIGNALS]) == (m, command.length, m)
    force = command.dbc.get_signal_by_name("force")
    row = work[head + nf.C_HEADER + nf.C_ROW * 1:][:nf.C_ROW]
    assert row[nf.W_SCALE] == force.conversion.scale and row[nf.W_SHIFT] == force.start

    sync = SCHEMA_BY_TYPE[Sync]
    work = sync_plan(NODE)
    head = nf.C_VALUES + 1
    assert len(work) == head + nf.C_HEADER + nf.C_ROW
    assert (work[nf.C_SIGNALS], work[head + nf.H_DATA_BYTES], work[head + nf.H_SIGNALS]) == (1, sync.length, 1)
    assert bytes([int(work[head + nf.H_ID_LO]), int(work[head + nf.H_ID_HI])]) == \
        arbitration_id(NODE, sync.cmd_id).to_bytes(2, "little")


def test_a_plan_row_missing_a_slot_is_refused():
    from firmware_protocol import njit_frames as nf

    with pytest.raises(ValueError, match="slots 0..4"):
        nf._slots(nf.S_ROW, {nf.R_SHIFT: 0, nf.R_MASK: 1})
