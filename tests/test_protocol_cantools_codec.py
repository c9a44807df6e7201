"""The cold path's codec (cantools) on any input: valid values round-trip with their types,
anything else is a ProtocolError, never one of cantools' or bitstruct's own errors."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_protocol import ALL_MESSAGE_TYPES, ProtocolError, UnknownMessageError, cantools_codec
from firmware_protocol.messages import field_names
from firmware_protocol.schema import SCHEMA_BY_TYPE
from tests.strategies import field_values, messages_of

CASES = settings(max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


def test_field_names_are_the_dbc_signals_in_the_schemas_order():
    for cls in ALL_MESSAGE_TYPES:
        schema = SCHEMA_BY_TYPE[cls]
        assert field_names(cls) == tuple(spec.name for spec in schema.fields)
        assert sorted(field_names(cls)) == sorted(signal.name for signal in schema.dbc.signals)


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_valid_values_round_trip_with_their_field_types(cls):
    @CASES
    @given(msg=messages_of(cls))
    def check(msg):
        cmd_id, data = cantools_codec.encode_payload(msg)
        assert cmd_id == SCHEMA_BY_TYPE[cls].cmd_id and len(data) == SCHEMA_BY_TYPE[cls].length
        decoded = cantools_codec.decode_payload(cmd_id, data)
        assert decoded == msg
        for field in dataclasses.fields(msg):
            # == would accept 1 == 1.0 and IntEnum == int; the types must match too
            assert type(getattr(decoded, field.name)) is type(getattr(msg, field.name)), field.name

    check()


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_any_value_encodes_or_raises_protocol_error(cls):
    any_value = {name: st.one_of(field_values(cls, name), st.floats(allow_nan=True, allow_infinity=True),
                                 st.integers(-(1 << 40), 1 << 40))
                 for name in field_names(cls)}

    @CASES
    @given(msg=st.builds(cls, **any_value))
    def check(msg):
        try:
            cmd_id, data = cantools_codec.encode_payload(msg)
        except ProtocolError:
            return
        cantools_codec.decode_payload(cmd_id, data)  # what the encoder accepts, its decoder accepts

    check()


@pytest.mark.parametrize("cls", ALL_MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_any_bytes_decode_or_raise_protocol_error(cls):
    schema = SCHEMA_BY_TYPE[cls]

    @CASES
    @given(data=st.one_of(st.binary(min_size=schema.length, max_size=schema.length), st.binary(max_size=12)))
    def check(data):
        try:
            msg = cantools_codec.decode_payload(schema.cmd_id, data)
        except ProtocolError:
            return
        assert cantools_codec.decode_payload(*cantools_codec.encode_payload(msg)) == msg

    check()


@pytest.mark.parametrize("cmd_id", [20, 31, -1, 32])
def test_unknown_cmd_ids_are_refused(cmd_id):
    for data in (b"", b"\x00" * 8):
        with pytest.raises(UnknownMessageError):
            cantools_codec.decode_payload(cmd_id, data)
