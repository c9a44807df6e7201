"""Reference implementations of the protocol's sequence and unwrapping rules
(docs/protocol.md, "Encoders and the driver clock" and "Cycle counters"), in plain
Python: the compiled runtime (``rtctl.controller.cycle_estimator``'s count unwrapping,
the decision's cycle checks) and the HIL rig are tested against them. They are test
code: nothing the rig PC or the rig runs uses them, so the package does not ship them.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

from firmware_protocol.sequence import CYCLE_MODULUS, cycle_delta
from firmware_protocol.unwrap import CART_COUNT_BITS, DRIVER_TIME_BITS, wrapped_delta


class SequenceKind(enum.Enum):
    """How one received counter relates to the ones before it."""

    FIRST = "first"  # first counter since construction or reset
    IN_ORDER = "in_order"  # exactly one after the newest
    GAP = "gap"  # ahead of the newest by more than one: ``missing`` counters skipped
    DUPLICATE = "duplicate"  # already received
    LATE = "late"  # older than the newest, not received before: reordered, fills a gap
    STALE = "stale"  # older than the window (or than the first counter): cannot tell late from duplicate
    RESYNC = "resync"  # more than max_gap away: the peer restarted its counter


class SequenceEvent(NamedTuple):
    """Classification of one counter; ``missing`` is non-zero only for GAP."""

    kind: SequenceKind
    missing: int = 0


_FIRST = SequenceEvent(SequenceKind.FIRST)
_IN_ORDER = SequenceEvent(SequenceKind.IN_ORDER)
_DUPLICATE = SequenceEvent(SequenceKind.DUPLICATE)
_LATE = SequenceEvent(SequenceKind.LATE)
_STALE = SequenceEvent(SequenceKind.STALE)
_RESYNC = SequenceEvent(SequenceKind.RESYNC)


class SequenceTracker:
    """Classify each received cycle counter and keep running totals.

    ``lost`` counts counters skipped by gaps that have not (yet) arrived late;
    a LATE arrival moves one from ``lost`` to ``late``. The last ``window``
    counters are remembered so a late frame is told apart from a duplicate.
    """

    __slots__ = ("modulus", "window", "max_gap", "newest", "_seen", "_span", "_window_mask",
                 "received", "in_order", "lost", "duplicates", "late", "stale", "resyncs")

    def __init__(self, modulus: int = CYCLE_MODULUS, window: int = 64, max_gap: int = 1000) -> None:
        if not 1 <= window <= max_gap < modulus // 2:
            raise ValueError("need 1 <= window <= max_gap < modulus / 2")
        self.modulus = modulus
        self.window = window
        self.max_gap = max_gap
        self._window_mask = (1 << window) - 1
        self.reset()

    def reset(self) -> None:
        """Forget all history and totals (e.g. after re-enabling the driver)."""
        self.newest: int | None = None
        self._seen = 0  # bit i set: counter (newest - i) has been received
        self._span = 0  # how far back the history reaches (counters before the first are unknown)
        self.received = self.in_order = self.lost = self.duplicates = 0
        self.late = self.stale = self.resyncs = 0

    def observe(self, counter: int) -> SequenceEvent:
        """Classify ``counter`` (0 <= counter < modulus) and update the totals."""
        if not 0 <= counter < self.modulus:
            raise ValueError(f"counter {counter} outside 0..{self.modulus - 1}")
        self.received += 1
        if self.newest is None:
            self._restart(counter)
            return _FIRST
        delta = cycle_delta(counter, self.newest, self.modulus)
        if delta == 1:
            self._advance(counter, 1)
            self.in_order += 1
            return _IN_ORDER
        if abs(delta) > self.max_gap:
            self._restart(counter)
            self.resyncs += 1
            return _RESYNC
        if delta > 1:
            self._advance(counter, delta)
            self.lost += delta - 1
            return SequenceEvent(SequenceKind.GAP, delta - 1)
        back = -delta  # 0 <= back <= max_gap
        if back >= self.window or back > self._span:
            self.stale += 1
            return _STALE
        bit = 1 << back
        if self._seen & bit:
            self.duplicates += 1
            return _DUPLICATE
        self._seen |= bit
        self.lost -= 1
        self.late += 1
        return _LATE

    def _restart(self, counter: int) -> None:
        self.newest = counter
        self._seen = 1
        self._span = 0

    def _advance(self, counter: int, steps: int) -> None:
        self.newest = counter
        self._seen = ((self._seen << steps) | 1) & self._window_mask
        self._span = min(self._span + steps, self.window)


class CountUnwrapper:
    """Accumulate wrapped encoder counts into an unbounded count.

    The first sample is taken at face value (the wire field is signed, so a
    first sample within +-32767 counts of the driver's zero is exact); every
    later sample adds the shortest difference to the previous one.
    """

    __slots__ = ("bits", "value", "_last_raw")

    def __init__(self, bits: int = CART_COUNT_BITS) -> None:
        self.bits = bits
        self.value: int | None = None
        self._last_raw = 0

    def update(self, raw: int) -> int:
        """Feed the next received wire value; return the unbounded count."""
        if self.value is None:
            self.value = raw
        else:
            self.value += wrapped_delta(raw, self._last_raw, self.bits)
        self._last_raw = raw
        return self.value


class DriverClockUnwrapper:
    """Unwrap SENSOR.driver_time_us into microseconds since the first sample.

    Feed samples in cycle order with the number of cycles since the previous
    one (from the cycle counters: 1 normally, more after lost frames).
    """

    __slots__ = ("nominal_period_us", "bits", "elapsed_us", "_last_raw")

    def __init__(self, nominal_period_us: float, bits: int = DRIVER_TIME_BITS) -> None:
        if nominal_period_us <= 0:
            raise ValueError("nominal_period_us must be positive")
        self.nominal_period_us = nominal_period_us
        self.bits = bits
        self.elapsed_us: int | None = None
        self._last_raw = 0

    def update(self, raw: int, cycles_elapsed: int = 1) -> int:
        """Feed the next received ``driver_time_us``; return microseconds since the first."""
        if self.elapsed_us is None:
            self.elapsed_us = 0
        else:
            expected = round(cycles_elapsed * self.nominal_period_us)
            mask = (1 << self.bits) - 1
            self.elapsed_us += expected + wrapped_delta(raw, (self._last_raw + expected) & mask, self.bits)
        self._last_raw = raw
        return self.elapsed_us
