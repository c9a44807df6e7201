"""The fast codec is bit-identical to cantools for every signal, valid or not."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol import ALL_MESSAGE_TYPES, ProtocolError, cantools_codec, fast_codec
from firmware_protocol.schema import SCHEMA_BY_TYPE
from tests.strategies import field_values, messages_of

EQUIVALENCE = settings(max_examples=1_000, deadline=None, database=None,
                       suppress_health_check=[HealthCheck.too_slow])


def _outcome(function, *args):
    """Result of a codec call, or the ProtocolError subclass it raised."""
    try:
        return function(*args)
    except ProtocolError as exc:
        return type(exc)


def _assert_same_message(fast, reference):
    assert fast == reference
    if dataclasses.is_dataclass(fast):
        for field in dataclasses.fields(fast):
            # == would accept 1 == 1.0 and IntEnum == int; the types must match too.
            assert type(getattr(fast, field.name)) is type(getattr(reference, field.name)), field.name


def test_fast_path_compiles_every_message():
    assert fast_codec.COMPILED_MESSAGE_TYPES == set(ALL_MESSAGE_TYPES)


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_fast_codec_equals_cantools_on_random_valid_values_of_every_signal(cls):
    @EQUIVALENCE
    @given(msg=messages_of(cls))
    def check(msg):
        encoded = fast_codec.encode_payload(msg)
        assert encoded == cantools_codec.encode_payload(msg)
        _assert_same_message(fast_codec.decode_payload(*encoded), cantools_codec.decode_payload(*encoded))

    check()


def _any_value_for(cls, name):
    return st.one_of(
        field_values(cls, name),
        st.floats(allow_nan=True, allow_infinity=True),  # off-grid, out of range, NaN, inf
        st.integers(-(1 << 20), 1 << 20),
    )


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_fast_codec_rounds_and_rejects_exactly_like_cantools(cls):
    fields = {spec.name: _any_value_for(cls, spec.name) for spec in SCHEMA_BY_TYPE[cls].fields}

    @EQUIVALENCE
    @given(msg=st.builds(cls, **fields))
    def check(msg):
        assert _outcome(fast_codec.encode_payload, msg) == _outcome(cantools_codec.encode_payload, msg)

    check()


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_fast_codec_decodes_random_bytes_exactly_like_cantools(cls):
    schema = SCHEMA_BY_TYPE[cls]

    @EQUIVALENCE
    @given(data=st.one_of(st.binary(min_size=schema.length, max_size=schema.length), st.binary(max_size=12)))
    def check(data):
        fast = _outcome(fast_codec.decode_payload, schema.cmd_id, data)
        reference = _outcome(cantools_codec.decode_payload, schema.cmd_id, data)
        _assert_same_message(fast, reference)

    check()


@pytest.mark.parametrize("cmd_id", [20, 31, -1, 32])
def test_both_codecs_reject_unknown_cmd_ids(cmd_id):
    assert _outcome(fast_codec.decode_payload, cmd_id, b"") is _outcome(cantools_codec.decode_payload, cmd_id, b"")
    with pytest.raises(ProtocolError):
        fast_codec.decode_payload(cmd_id, b"\x00" * 8)


# -- the value codecs: the loop's per-cycle SENSOR, SYNC and COMMAND without message objects --

def _as_values(msg):
    """A message's field values the way the value decoder gives them (enums and flags as ints)."""
    return tuple(int(v) if isinstance(v, (bool, int)) else v
                 for v in (getattr(msg, spec.name) for spec in SCHEMA_BY_TYPE[type(msg)].fields))


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_the_values_decoder_gives_the_decoders_fields_and_rejects_the_same_bytes(cls):
    schema = SCHEMA_BY_TYPE[cls]
    decode_values = fast_codec.values_decoder(cls)

    @EQUIVALENCE
    @given(data=st.one_of(st.binary(min_size=schema.length, max_size=schema.length), st.binary(max_size=12)))
    def check(data):
        reference = _outcome(cantools_codec.decode_payload, schema.cmd_id, data)
        values = _outcome(decode_values, data)
        if isinstance(reference, type):
            assert values is reference  # the same ProtocolError subclass
        else:
            assert values == _as_values(reference)
            assert [type(v) for v in values] == [type(v) for v in _as_values(reference)]

    check()


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_the_values_encoder_rounds_and_rejects_exactly_like_the_message_encoder(cls):
    fields = {spec.name: _any_value_for(cls, spec.name) for spec in SCHEMA_BY_TYPE[cls].fields}
    encode_values = fast_codec.values_encoder(cls)

    @EQUIVALENCE
    @given(msg=st.builds(cls, **fields))
    def check(msg):
        values = [getattr(msg, spec.name) for spec in SCHEMA_BY_TYPE[cls].fields]
        reference = _outcome(cantools_codec.encode_payload, msg)
        expected = reference if isinstance(reference, type) else reference[1]
        assert _outcome(encode_values, *values) == expected

    check()
