"""Encoder counts <-> physical units. Config, not wire format.

The wire carries raw counts only; how many counts make a metre is a property
of the rig's mechanics and belongs in the rig config. These are the defaults
for the lab rig, for the runtime's config and the HIL simulator to share:

* pendulum: 2048-count encoder on the pivot, 2048 counts per revolution,
  0 = the pose at power-up / ZERO_ENCODERS (hanging down);
* cart: 2048-count encoder on the motor shaft driving a 20-tooth GT2 pulley
  (2 mm pitch, 40 mm of belt per revolution): 2048 / 0.040 m = 51200 counts/m,
  so the +-0.5 m travel is +-25600 counts and fits the 16-bit wire field
  absolutely (+-32767 counts = +-0.64 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .unwrap import CART_COUNT_BITS

DEFAULT_PEND_COUNTS_PER_REV = 2048
DEFAULT_CART_COUNTS_PER_REV = 2048
DEFAULT_CART_METRES_PER_REV = 20 * 0.002  # 20-tooth GT2 pulley
DEFAULT_CART_COUNTS_PER_METRE = DEFAULT_CART_COUNTS_PER_REV / DEFAULT_CART_METRES_PER_REV


def counts_per_unit(unit: str, *, cart_counts_per_m: float, pend_counts_per_rev: int) -> float:
    """Counts per metre or per radian of a coordinate, by its unit: a linear axis is counted
    like the cart, an angle like the pendulum (2048 per revolution on the lab rig)."""
    if unit == "m":
        return float(cart_counts_per_m)
    if unit == "rad":
        return pend_counts_per_rev / (2.0 * math.pi)
    raise ValueError(f"no encoder reads a coordinate in {unit!r}")


def units_per_count(unit: str, *, cart_counts_per_m: float, pend_counts_per_rev: int) -> float:
    """The inverse scale (metres or radians per count), written as the host scales a count."""
    if unit == "m":
        return 1.0 / cart_counts_per_m
    if unit == "rad":
        return 2.0 * math.pi / pend_counts_per_rev
    raise ValueError(f"no encoder reads a coordinate in {unit!r}")


@dataclass(frozen=True, slots=True)
class EncoderScales:
    """Counts-per-unit of both encoders; the defaults are the lab rig's."""

    cart_counts_per_metre: float = DEFAULT_CART_COUNTS_PER_METRE
    pend_counts_per_rev: int = DEFAULT_PEND_COUNTS_PER_REV

    def cart_position_m(self, counts: int) -> float:
        """Cart position in metres for an (unwrapped) cart count."""
        return counts / self.cart_counts_per_metre

    def pend_angle_rad(self, counts: int) -> float:
        """Pendulum angle in radians from the zero pose for an (unwrapped) count."""
        return counts * (2.0 * math.pi / self.pend_counts_per_rev)

    def cart_counts(self, position_m: float) -> int:
        """Nearest cart count for a position (what an ideal encoder reports)."""
        return round(position_m * self.cart_counts_per_metre)

    def pend_counts(self, angle_rad: float) -> int:
        """Nearest pendulum count for an angle."""
        return round(angle_rad * self.pend_counts_per_rev / (2.0 * math.pi))

    @property
    def cart_absolute_range_m(self) -> float:
        """Cart positions within +- this are exact in a single SENSOR (no unwrapping history needed)."""
        return ((1 << (CART_COUNT_BITS - 1)) - 1) / self.cart_counts_per_metre
