"""ENCODER_REPORT (protocol 1.2): its layout, and the host's check of the driver's encoder
resolution against the rig config."""

from __future__ import annotations

import pytest

import firmware_protocol as fp
from firmware_protocol import EncoderMismatchError, EncoderReport, VersionMismatchError, check_encoder_report
from firmware_protocol.dbc import PROTOCOL_VERSION
from firmware_protocol.schema import DRIVER_MESSAGES, SCHEMA_BY_TYPE

HOST = {"cart_counts_per_m": 32594.9, "pend_counts_per_rev": 4096}
MINOR = PROTOCOL_VERSION[1]


def test_the_protocol_minor_that_brought_encoder_report_is_this_one():
    assert PROTOCOL_VERSION == (1, 2) and fp.ENCODER_REPORT_SINCE_MINOR == 2
    assert EncoderReport in DRIVER_MESSAGES and SCHEMA_BY_TYPE[EncoderReport].cmd_id == 0x0D


def test_layout_matches_the_documented_example():
    frame = fp.encode_can(EncoderReport(cart_counts_per_m=32594.9, pend_counts_per_rev=4096), node_id=1)
    assert frame.arbitration_id == 0x02D and frame.data.hex(" ") == "62 bc 31 00 00 10 00 00"


@pytest.mark.parametrize(("cart", "pend"), [(32594.9, 2048), (100.0, 64), (1e7, 1 << 20), (51200.0, 65536)])
def test_every_scale_both_configs_accept_crosses_the_wire_exactly(cart, pend):
    report = fp.encoder_report(cart, pend)
    assert fp.decode_can(fp.encode_can(report))[1] == report
    assert fp.decode_serial_frame(fp.encode_serial(report)[1:-1])[1] == report
    assert abs(report.cart_counts_per_m - cart) <= 0.005


def test_encoder_report_puts_the_cart_scale_on_the_wire_grid():
    assert fp.encoder_report(32594.904, 2048).cart_counts_per_m == fp.encoder_report(32594.9, 2048).cart_counts_per_m
    assert fp.encoder_report(32594.906, 2048).cart_counts_per_m == fp.encoder_report(32594.91, 2048).cart_counts_per_m


def test_a_driver_that_agrees_passes():
    assert check_encoder_report(fp.encoder_report(**HOST), protocol_minor=MINOR, **HOST) is None


@pytest.mark.parametrize("host_cart", [32594.896, 32594.9, 32594.904])
def test_a_cart_scale_within_half_a_wire_step_agrees(host_cart):
    report = fp.encoder_report(32594.9, 4096)
    assert check_encoder_report(report, protocol_minor=MINOR, cart_counts_per_m=host_cart, pend_counts_per_rev=4096) is None


@pytest.mark.parametrize("host_cart", [32594.88, 32594.92, 51200.0])
def test_a_cart_scale_beyond_half_a_wire_step_is_refused_naming_both_sides(host_cart):
    report = fp.encoder_report(32594.9, 4096)
    with pytest.raises(EncoderMismatchError) as err:
        check_encoder_report(report, protocol_minor=MINOR, cart_counts_per_m=host_cart, pend_counts_per_rev=4096)
    text = str(err.value)
    assert "the driver counts 32594.9 per metre on the cart" in text and "encoders.cart_counts_per_m" in text
    assert f"the rig config says {host_cart:.2f}".rstrip("0").rstrip(".") in text
    assert "\n" not in text and "pend" not in text


def test_a_pendulum_scale_off_by_one_count_is_refused_with_the_briefs_sentence():
    with pytest.raises(EncoderMismatchError, match=r"^the driver counts 2048 per pendulum revolution, the rig config "
                                                   r"says 4096 \(encoders\.pend_counts_per_rev\)$"):
        check_encoder_report(fp.encoder_report(32594.9, 2048), protocol_minor=MINOR, **HOST)
    with pytest.raises(EncoderMismatchError, match="4095 per pendulum revolution"):
        check_encoder_report(fp.encoder_report(32594.9, 4095), protocol_minor=MINOR, **HOST)


def test_both_fields_wrong_are_named_in_one_line():
    with pytest.raises(EncoderMismatchError) as err:
        check_encoder_report(fp.encoder_report(51200, 2048), protocol_minor=MINOR, **HOST)
    text = str(err.value)
    assert "encoders.cart_counts_per_m" in text and "encoders.pend_counts_per_rev" in text and "\n" not in text


def test_a_driver_older_than_the_report_gets_a_warning_not_an_error():
    warning = check_encoder_report(None, protocol_minor=1, **HOST)
    assert warning is not None and "\n" not in warning
    assert "protocol 1.1" in warning and "check by hand" in warning
    assert "32594.9 per metre" in warning and "4096 per pendulum revolution" in warning
    assert check_encoder_report(None, protocol_minor=0, **HOST) is not None


def test_an_old_driver_that_reports_anyway_is_checked():
    with pytest.raises(EncoderMismatchError):
        check_encoder_report(fp.encoder_report(32594.9, 2048), protocol_minor=1, **HOST)


@pytest.mark.parametrize("minor", [2, 3, 200])
def test_a_driver_that_must_report_and_sent_nothing_is_refused(minor):
    with pytest.raises(EncoderMismatchError, match=f"protocol 1.{minor} but sent no ENCODER_REPORT"):
        check_encoder_report(None, protocol_minor=minor, **HOST)


def test_the_mismatch_is_a_version_mismatch_so_existing_handlers_refuse_it():
    assert issubclass(EncoderMismatchError, VersionMismatchError)
    assert issubclass(EncoderMismatchError, fp.ProtocolError)
