"""Version handshake: HELLO (host -> driver), VERSION_REPORT and ENCODER_REPORT (driver -> host).

The protocol version is the ``VERSION "major.minor"`` line of rig.dbc. Both
sides accept any minor version (minor bumps only add messages, value-table
entries or use reserved bits, which older peers ignore); a different major
version means the frames mean different things, so neither side may run.

From protocol 1.2 the driver follows every VERSION_REPORT with ENCODER_REPORT,
the resolution it counts with; the host compares it with its rig config
(:func:`check_encoder_report`), since a wrong scale on either side makes the
loop drive on positions and angles that are not the rig's.
"""

from __future__ import annotations

from .dbc import PROTOCOL_VERSION, dbc_message
from .errors import EncoderMismatchError, VersionMismatchError
from .messages import EncoderReport, Hello, VersionReport

ENCODER_REPORT_SINCE_MINOR: int = 2
"""The first protocol minor (of this major) whose drivers send ENCODER_REPORT."""

_CART_SCALE = dbc_message("ENCODER_REPORT").get_signal_by_name("cart_counts_per_m").conversion
_CART_STEP: float = float(_CART_SCALE.scale)


def host_hello() -> Hello:
    """The HELLO this host sends before ENABLE."""
    return Hello(protocol_major=PROTOCOL_VERSION[0], protocol_minor=PROTOCOL_VERSION[1])


def is_compatible(protocol_major: int) -> bool:
    """True if a peer speaking ``protocol_major`` can interoperate with this side."""
    return protocol_major == PROTOCOL_VERSION[0]


def check_driver_version(report: VersionReport) -> None:
    """Raise VersionMismatchError unless the driver's protocol major matches ours."""
    if not is_compatible(report.protocol_major):
        raise VersionMismatchError(
            f"driver speaks protocol {report.protocol_major}.{report.protocol_minor}, "
            f"host speaks {PROTOCOL_VERSION[0]}.{PROTOCOL_VERSION[1]}"
        )


def encoder_report(cart_counts_per_m: float, pend_counts_per_rev: int) -> EncoderReport:
    """The ENCODER_REPORT of a driver counting with these scales, the cart's on the wire's
    0.01 counts/m grid (so the message equals what the host decodes)."""
    raw = _CART_SCALE.numeric_scaled_to_raw(cart_counts_per_m)
    return EncoderReport(cart_counts_per_m=float(_CART_SCALE.raw_to_scaled(raw, False)),
                         pend_counts_per_rev=int(pend_counts_per_rev))


def _counts(value: float) -> str:
    """A counts-per-metre figure as the wire carries it: up to two decimals, no trailing zeros."""
    return f"{value:.2f}".rstrip("0").rstrip(".")


def check_encoder_report(report: EncoderReport | None, *, protocol_minor: int, cart_counts_per_m: float,
                         pend_counts_per_rev: int) -> str | None:
    """Compare the driver's ENCODER_REPORT with the host's rig config (``encoders.*``).

    None when they agree (the cart scale within half the wire's 0.01 counts/m step, the
    pendulum's exactly). A one-line warning when the driver's ``protocol_minor`` predates
    ENCODER_REPORT and it sent none: nothing on the wire can check the scales, the operator
    must. Raises :class:`EncoderMismatchError`, naming both sides' values and the config
    key, when they disagree, or when a driver that must report sent no report.
    """
    if report is None:
        version = f"{PROTOCOL_VERSION[0]}.{protocol_minor}"
        if protocol_minor < ENCODER_REPORT_SINCE_MINOR:
            return (f"the driver speaks protocol {version}, which does not report its encoders: check by hand that "
                    f"it counts {_counts(cart_counts_per_m)} per metre (encoders.cart_counts_per_m) and "
                    f"{pend_counts_per_rev} per pendulum revolution (encoders.pend_counts_per_rev)")
        raise EncoderMismatchError(f"the driver speaks protocol {version} but sent no ENCODER_REPORT after its "
                                   f"VERSION_REPORT: its encoder resolution is unknown, so it must not be driven")
    problems = []
    slack = 0.5 * _CART_STEP + 1e-12 * max(abs(cart_counts_per_m), 1.0)  # half a wire step, float noise
    if not abs(report.cart_counts_per_m - cart_counts_per_m) <= slack:
        problems.append(f"the driver counts {_counts(report.cart_counts_per_m)} per metre on the cart, the rig config "
                        f"says {_counts(cart_counts_per_m)} (encoders.cart_counts_per_m)")
    if report.pend_counts_per_rev != pend_counts_per_rev:
        problems.append(f"the driver counts {report.pend_counts_per_rev} per pendulum revolution, the rig config "
                        f"says {pend_counts_per_rev} (encoders.pend_counts_per_rev)")
    if problems:
        raise EncoderMismatchError("; ".join(problems))
    return None
