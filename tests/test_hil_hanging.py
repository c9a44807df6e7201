"""The HIL rig can start with the pendulum hanging (``rig.initial = "hanging"``), a small
random swing about it, and its encoders count through full revolutions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.config import ConfigError, config_from_mapping
from hil.rig import Rig


def _rig(**rig) -> Rig:
    return Rig(config_from_mapping({"rig": {"plant": "cartpole", "initial": "hanging", **rig}}))


def test_a_hanging_start_is_the_pendulum_down_with_a_small_seeded_swing():
    rig = _rig(hanging_swing_rad=0.05, hanging_rate_rad_s=0.1, initial_seed=7)
    x, theta, v, w = rig.stepper.x
    assert x == 0.0 and v == 0.0
    assert abs(theta - math.pi) <= 0.05 and abs(w) <= 0.1
    assert theta != math.pi  # a swing, not the exact bottom
    again = _rig(hanging_swing_rad=0.05, hanging_rate_rad_s=0.1, initial_seed=7)
    other = _rig(hanging_swing_rad=0.05, hanging_rate_rad_s=0.1, initial_seed=8)
    assert np.array_equal(again.stepper.x, rig.stepper.x) and not np.array_equal(other.stepper.x, rig.stepper.x)


def test_zero_swing_is_hanging_exactly_at_rest():
    rig = _rig(hanging_swing_rad=0.0, hanging_rate_rad_s=0.0)
    assert rig.stepper.x.tolist() == [0.0, math.pi, 0.0, 0.0]


def test_the_furuta_hangs_with_its_arm_at_zero_not_at_the_books_start():
    rig = Rig(config_from_mapping({"rig": {"plant": "furuta", "initial": "hanging", "hanging_swing_rad": 0.0,
                                           "hanging_rate_rad_s": 0.0}}))
    assert rig.stepper.x.tolist() == [0.0, math.pi, 0.0, 0.0]  # the book's start has the arm at pi/3


def test_a_plant_without_a_hanging_start_is_refused_naming_those_with_one():
    with pytest.raises(ConfigError, match="crane.*has no hanging start.*cartpole"):
        config_from_mapping({"rig": {"plant": "crane", "initial": "hanging"}})


def test_the_pendulum_encoder_counts_through_full_revolutions():
    """Half a turn from upright is 1024 counts, and a full turn and a half 3072: the count
    is not folded into one turn (the wire's 16 bits wrap later, and the host unwraps)."""
    rig = _rig(hanging_swing_rad=0.0, hanging_rate_rad_s=0.0)
    assert rig.encoders.read(rig.stepper.x)[1] == 1024
    x = rig.stepper.x.copy()
    x[1] = 3 * math.pi
    assert rig.encoders.read(x)[1] == 3072
