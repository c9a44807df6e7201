"""Rebuild unbounded values from the narrow wrapping fields of SENSOR.

The driver accumulates both encoders in 32-bit counters but SENSOR carries
only their low 16 bits, and only the low 12 bits of its microsecond clock
(field widths come from rig.dbc). Between two received samples the true
change is far smaller than half the field range, so the shortest signed
difference recovers it exactly:

* encoders: unambiguous while an encoder moves less than 32768 counts between
  two *received* SENSORs (16 pendulum revolutions; 0.64 m of cart at the
  default 51200 counts/m), however many frames were lost in between;
* driver clock: the 12-bit field wraps every 4.096 ms, so it is unwrapped
  relative to the *expected* elapsed time (cycles elapsed x nominal period);
  unambiguous while the real interval differs from that by less than 2.048 ms.

The runtime unwraps the counts in compiled code (``rtctl.controller.cycle_estimator``);
the plain-Python reference it is tested against is tests/protocol_reference.py.
"""

from __future__ import annotations

from .dbc import dbc_message

_SENSOR = dbc_message("SENSOR")
CART_COUNT_BITS: int = _SENSOR.get_signal_by_name("cart_counts").length
PEND_COUNT_BITS: int = _SENSOR.get_signal_by_name("pend_counts").length
DRIVER_TIME_BITS: int = _SENSOR.get_signal_by_name("driver_time_us").length


def wrapped_delta(new: int, old: int, bits: int) -> int:
    """Shortest signed difference ``new - old`` of two ``bits``-wide wrapping values."""
    modulus = 1 << bits
    half = modulus >> 1
    return (new - old + half) % modulus - half
