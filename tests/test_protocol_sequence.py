"""Cycle-counter tracking across the 16-bit wrap, and unwrapping of SENSOR's narrow fields."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol import CYCLE_MODULUS, cycle_delta, wire_cycle
from firmware_protocol.unwrap import CART_COUNT_BITS, DRIVER_TIME_BITS, PEND_COUNT_BITS, wrapped_delta
from tests.protocol_reference import CountUnwrapper, DriverClockUnwrapper, SequenceKind, SequenceTracker

K = SequenceKind


def _kinds(tracker: SequenceTracker, counters) -> list[SequenceKind]:
    return [tracker.observe(wire_cycle(c)).kind for c in counters]


def test_counter_is_16_bit_from_the_dbc():
    assert CYCLE_MODULUS == 1 << 16
    assert wire_cycle(65536 + 5) == 5


def test_cycle_delta_is_signed_across_the_wrap():
    assert cycle_delta(0, 65535) == 1
    assert cycle_delta(65535, 0) == -1
    assert cycle_delta(3, 3) == 0
    assert cycle_delta(32767, 0) == 32767
    assert cycle_delta(32768, 0) == -32768


def test_in_order_stream_through_the_wrap_is_all_in_order():
    tracker = SequenceTracker()
    kinds = _kinds(tracker, range(65530, 65545))
    assert kinds[0] is K.FIRST and set(kinds[1:]) == {K.IN_ORDER}
    assert (tracker.lost, tracker.duplicates, tracker.late, tracker.resyncs) == (0, 0, 0, 0)


def test_gap_reports_how_many_are_missing_even_across_the_wrap():
    tracker = SequenceTracker()
    tracker.observe(65534)
    event = tracker.observe(2)  # 65535, 0, 1 missing
    assert event.kind is K.GAP and event.missing == 3
    assert tracker.lost == 3


def test_late_frame_fills_its_gap_and_a_repeat_is_a_duplicate():
    tracker = SequenceTracker()
    assert _kinds(tracker, [10, 12, 11, 11, 12, 13]) == [K.FIRST, K.GAP, K.LATE, K.DUPLICATE, K.DUPLICATE, K.IN_ORDER]
    assert (tracker.lost, tracker.late, tracker.duplicates) == (0, 1, 2)


def test_counter_before_the_first_is_stale_not_late():
    tracker = SequenceTracker()
    assert _kinds(tracker, [100, 99]) == [K.FIRST, K.STALE]
    assert tracker.lost == 0


def test_older_than_the_window_is_stale():
    tracker = SequenceTracker(window=8, max_gap=100)
    _kinds(tracker, range(0, 20))
    assert tracker.observe(19 - 8).kind is K.STALE
    assert tracker.observe(19 - 7).kind is K.DUPLICATE


def test_big_jump_is_a_restart_not_thousands_lost():
    tracker = SequenceTracker(max_gap=1000)
    assert _kinds(tracker, [5, 6, 30000, 30001]) == [K.FIRST, K.IN_ORDER, K.RESYNC, K.IN_ORDER]
    assert tracker.lost == 0 and tracker.resyncs == 1
    assert tracker.observe(29000).kind is K.RESYNC  # backwards too


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError):
        SequenceTracker(window=0)
    with pytest.raises(ValueError):
        SequenceTracker(max_gap=40000)
    with pytest.raises(ValueError):
        SequenceTracker().observe(CYCLE_MODULUS)


@settings(max_examples=300, deadline=None, database=None)
@given(start=st.integers(0, 3 * CYCLE_MODULUS), length=st.integers(2, 400), seed=st.integers(0, 2**32))
def test_tracker_totals_match_a_simulated_lossy_reordering_channel(start, length, seed):
    rng = random.Random(seed)
    sent = list(range(start, start + length))
    delivered = [k for k in sent[1:] if rng.random() > 0.1]  # 10 % lost (never the first)
    for i in range(len(delivered) - 1):  # neighbours swapped: reordered
        if rng.random() < 0.05:
            delivered[i], delivered[i + 1] = delivered[i + 1], delivered[i]
    duplicates = sum(rng.random() < 0.05 for _ in delivered)
    stream = [sent[0]] + delivered
    for _ in range(duplicates):
        position = rng.randrange(1, len(stream))
        stream.insert(position + 1, stream[position])  # duplicate right after the original

    tracker = SequenceTracker()
    _kinds(tracker, stream)
    newest = max(stream)
    never_arrived = len(set(range(start, newest + 1)) - set(stream))
    assert tracker.lost == never_arrived
    assert tracker.duplicates == len(stream) - len(set(stream))
    assert tracker.received == len(stream)
    assert tracker.resyncs == 0 and tracker.stale == 0


@pytest.mark.parametrize("bits", [CART_COUNT_BITS, PEND_COUNT_BITS])
def test_encoder_counts_unwrap_through_many_wraps(bits):
    half = 1 << (bits - 1)
    true_counts = [0]
    rng = random.Random(bits)
    for _ in range(5000):
        true_counts.append(true_counts[-1] + rng.randint(-3000, 9000))  # net drift: many wraps
    unwrapper = CountUnwrapper(bits)
    for count in true_counts:
        wire = (count + half) % (1 << bits) - half  # low bits, two's complement, as the driver sends
        assert unwrapper.update(wire) == count


def test_first_encoder_sample_is_taken_at_face_value():
    assert CountUnwrapper().update(-25600) == -25600


def test_wrapped_delta_is_shortest_signed_difference():
    assert wrapped_delta(-32768, 32767, 16) == 1
    assert wrapped_delta(5, 4090, 12) == 11


def test_driver_clock_unwraps_with_lost_cycles_and_jitter():
    period = 1000.0
    rng = random.Random(7)
    true_time = 123_456
    clock = DriverClockUnwrapper(period)
    assert clock.update(true_time % (1 << DRIVER_TIME_BITS)) == 0
    start = true_time
    for _ in range(3000):
        cycles = rng.choice([1, 1, 1, 2, 5])  # lost SENSORs: 4 ms and 5 ms gaps exceed the 4.096 ms wrap
        true_time += round(cycles * period) + rng.randint(-300, 300)  # latch jitter
        assert clock.update(true_time % (1 << DRIVER_TIME_BITS), cycles) == true_time - start


def test_driver_clock_rejects_a_nonsense_period():
    with pytest.raises(ValueError):
        DriverClockUnwrapper(0)
