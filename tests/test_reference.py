"""The cart reference: peeking does not move it, committing does, every step rate-limited."""

import pytest

from rtctl.config import ReferenceSection
from rtctl.runtime.reference import Reference


def test_peek_is_rate_limited_and_moves_nothing_until_committed():
    ref = Reference(ReferenceSection(kind="step", setpoint=0.0, amplitude=0.1, start_s=1.0,
                                     rate_limit=0.05), dt=0.01)
    assert ref.peek(0.5) == 0.0  # before the step
    first = ref.peek(2.0)
    assert first == pytest.approx(0.0005)  # 0.05 m/s x 10 ms toward the 0.1 m step
    assert ref.peek(2.0) == first and ref.current == 0.0  # peeking twice: still not moved
    ref.commit(first)
    assert ref.peek(2.0) == pytest.approx(0.001)
    for _ in range(1000):
        ref.commit(ref.peek(2.0))
    assert ref.current == pytest.approx(0.1)  # arrives, and stays


def test_a_new_set_point_is_approached_at_the_rate_limit():
    ref = Reference(ReferenceSection(kind="setpoint", setpoint=0.0, rate_limit=0.1), dt=0.001)
    ref.set_point(-0.2)
    assert ref.peek(0.0) == pytest.approx(-0.0001)
