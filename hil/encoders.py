"""The rig's two incremental encoders: plant coordinates -> accumulated counts -> wire counts.

Count rule (exact, documented in docs/hil.md): for a coordinate ``q`` in the
plant's own convention and units,

    accumulated = floor(q * counts_per_unit + 0.5) + offset - zero     (wrapped to int32)

i.e. the nearest count, ties up, where ``counts_per_unit`` is
``cart_counts_per_m`` for a coordinate in metres and ``counts_per_rev / (2 pi)``
for one in radians, ``offset`` the configured counts at the plant's zero and
``zero`` what ZERO_ENCODERS subtracted. SENSOR carries the low 16 bits
(two's complement) of ``accumulated``. Channel mapping: SENSOR.cart_counts is
the plant's actuated coordinate (the cart), SENSOR.pend_counts the unactuated
one (the pendulum). For the cart-pole, theta = 0 is upright, so by default the
HIL reports 0 counts upright; a real rig that powers up hanging reports +-1024
there: emulate it with ``pend_offset_counts = 1024``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_protocol import encoder_scales
from plants.base import Plant

from .config import EncoderSection

_INT32 = 1 << 32
_INT16 = 1 << 16


def wrap_int32(count: int) -> int:
    """A count as the driver's signed 32-bit accumulator holds it."""
    return (count + (1 << 31)) % _INT32 - (1 << 31)


def wire_counts(accumulated: int) -> int:
    """Low 16 bits of an accumulated count, two's complement (what SENSOR carries)."""
    return (accumulated + (1 << 15)) % _INT16 - (1 << 15)


@dataclass
class Channel:
    """One encoder: which coordinate, counts per unit, and the offsets."""

    coordinate: int  # index into q
    counts_per_unit: float
    offset: int
    zero: int = 0

    def accumulated(self, q: float) -> int:
        return wrap_int32(math.floor(q * self.counts_per_unit + 0.5) + self.offset - self.zero)

    def raw(self, q: float) -> int:
        """The count before ZERO_ENCODERS is subtracted."""
        return math.floor(q * self.counts_per_unit + 0.5) + self.offset


def counts_per_unit(unit: str, section: EncoderSection) -> float:
    """Counts per metre or per radian, by the coordinate's unit."""
    return encoder_scales.counts_per_unit(unit, cart_counts_per_m=section.cart_counts_per_m,
                                          pend_counts_per_rev=section.pend_counts_per_rev)


class Encoders:
    """Both encoders of the rig: cart = the actuated coordinate, pendulum = the unactuated one."""

    def __init__(self, plant: Plant, section: EncoderSection) -> None:
        (actuated, a_unit), (unactuated, u_unit) = plant.encoder_channels
        self.cart = Channel(actuated, counts_per_unit(a_unit, section), section.cart_offset_counts)
        self.pend = Channel(unactuated, counts_per_unit(u_unit, section), section.pend_offset_counts)

    def read(self, x) -> tuple[int, int]:
        """Accumulated (cart, pendulum) counts of state ``x``."""
        return self.cart.accumulated(x[self.cart.coordinate]), self.pend.accumulated(x[self.pend.coordinate])

    def zero_here(self, x) -> None:
        """ZERO_ENCODERS: both accumulators read 0 at the present pose."""
        self.cart.zero = self.cart.raw(x[self.cart.coordinate])
        self.pend.zero = self.pend.raw(x[self.pend.coordinate])

    @property
    def cart_shift(self) -> int:
        """offset - zero of the cart channel (the compiled window check uses it)."""
        return self.cart.offset - self.cart.zero
