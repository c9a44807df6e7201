"""The first SENSOR's counts are reduced as every later one is: modulo the wire's 16 bits,
and for an angle modulo a turn. Taken at face value, a 65536-count encoder zeroed hanging
(its upright at 32768 counts) read a pendulum held at +0.1 rad as -6.18 rad, and the catch
never came; at -0.1 rad it balanced."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtctl.config import config_from_mapping
from rtctl.controller.cycle_estimator import CycleEstimator, first_count, unwrap_counts
from rtctl.controller.estimate import design_kalman
from rtctl.runtime.rig_model import rig_model

import plants

WIRE = 1 << 16


def _wire(count: int) -> int:
    """The wire's field: the low 16 bits of the driver's accumulator, two's complement."""
    return (count + WIRE // 2) % WIRE - WIRE // 2


def _reduced(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@pytest.mark.parametrize("per_rev", [2048, 4096, 65536])
def test_the_first_angle_read_is_the_true_angle_modulo_a_turn_at_every_offset(per_rev):
    """Every residue of the wire's 16 bits as the encoder's zero, a pendulum held either side
    of upright and one swung some turns before the daemon started."""
    rng = np.random.default_rng(per_rev)
    offsets = np.arange(-WIRE // 2, WIRE // 2)
    turns = rng.integers(-3, 4, size=offsets.size)
    for angle in (0.1, -0.1, 0.6, -2.5, 3.0):
        counts = int(math.floor(angle * per_rev / (2 * math.pi) + 0.5))
        for offset, k in zip(offsets.tolist(), turns.tolist()):
            raw = _wire(offset + counts + k * per_rev)
            read = (first_count(raw, offset, WIRE, per_rev) - offset) * 2 * math.pi / per_rev
            assert abs(read - _reduced(angle)) <= math.pi / per_rev + 1e-12, (offset, k, angle, read)


def test_the_first_length_read_is_the_nearest_to_the_offset_modulo_the_wire():
    for offset in range(-WIRE, WIRE, 7):
        for counts in (-20000, -3, 0, 5, 20000):
            assert first_count(_wire(offset + counts), offset, WIRE, 0) == offset + counts


def test_the_loop_s_estimator_reads_the_issue_s_encoder_right_on_either_side_of_upright():
    """Through the loop's own channel model and unwrapper: pend_counts_per_rev = 65536 with
    its zero at the wrap (zeroed hanging: upright at 32768), the pendulum at +-0.1 rad."""
    cfg = config_from_mapping({"transport": {"interface": "virtual"},
                               "encoders": {"pend_counts_per_rev": 65536, "pend_offset_counts": 32768}})
    rig = rig_model(cfg)
    plant = plants.get("cartpole")
    kf = design_kalman(plant, cfg.dt, np.array(rig.resolution), accel_noise=0.03)
    for theta in (0.1, -0.1):
        est = CycleEstimator(kf, plant.n, diff_alpha=1.0, rate_hz=cfg.loop.rate_hz, use_kalman=True, history=16,
                             encoders=(rig.actuated.estimator_channel, rig.unactuated.estimator_channel))
        pend = _wire(32768 + int(round(theta * 65536 / (2 * math.pi))))
        unwrap_counts(est.state, 0, pend)
        assert est.y[rig.unactuated.coordinate] == pytest.approx(theta, abs=1e-4)
        # and later samples unwrap from there, through the wrap, as before
        unwrap_counts(est.state, 0, _wire(pend + 300))
        assert est.y[rig.unactuated.coordinate] == pytest.approx(theta + 300 * 2 * math.pi / 65536, abs=1e-4)
        est.forget_counts()  # a rebooted driver: the next one is a first sample again
        unwrap_counts(est.state, 0, pend)
        assert est.y[rig.unactuated.coordinate] == pytest.approx(theta, abs=1e-4)
