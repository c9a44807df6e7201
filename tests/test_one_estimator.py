"""The digital simulation runs the rig's own estimator: the estimate the simulated controller
saw at every step equals, bit for bit, what the loop's estimator (built as the loop builds
it, fed the same SENSOR counts as raw 16-bit wire values) gives for that step."""

from __future__ import annotations

import numpy as np
import pytest

import plants
from rtctl.config import config_from_mapping
from rtctl.controller.cycle_estimator import CycleEstimator, history_length, settle
from rtctl.controller.estimate import design_kalman
from rtctl.controller.gains import load_controller
from rtctl.controller.kernel import load_kernel
from rtctl.runtime.rig_model import rig_model
from rtctl.sim.rollout import simulate


def _wire(count: int) -> int:
    """A 32-bit accumulated count as the SENSOR carries it: its low 16 bits, signed."""
    low = count & 0xFFFF
    return low - 0x10000 if low & 0x8000 else low


@pytest.mark.parametrize("delay", [1, 3])
def test_the_simulated_controller_sees_exactly_the_loops_estimate(delay):
    cfg = config_from_mapping({"loop": {"sensor_delay_cycles": delay}, "estimator": {"accel_noise": 0.03}})
    rig = rig_model(cfg)
    plant = plants.get("cartpole")
    kf = design_kalman(plant, cfg.dt, np.array(rig.resolution), accel_noise=0.03)
    kind, gains = load_controller("tuned", plant)
    kernel = load_kernel(plant, kind=kind)
    buf = kernel.new_buffer(gains, input_limit=(rig.input_limit,))
    run = simulate(kernel, buf, np.array([0.0, 0.1, 0.0, 0.0]), duration_s=1.5, rate_hz=cfg.loop.rate_hz,
                   delay_steps=delay, estimator=kf)
    states, seen, tau = run.states, run.estimates, run.tau[:, 0]

    loop_estimator = CycleEstimator(kf, plant.n, diff_alpha=1.0, rate_hz=cfg.loop.rate_hz, use_kalman=True,
                                    history=history_length(delay + 1),
                                    encoders=tuple((ch.coordinate, ch.per_count, ch.offset, ch.bits)
                                                   for ch in (rig.actuated, rig.unactuated)))
    compared = 0
    for k in range(len(tau)):
        if k >= delay:
            j = k - delay
            counts = [int(np.floor(states[j, ch.coordinate] / ch.per_count + 0.5)) + ch.offset
                      for ch in (rig.actuated, rig.unactuated)]
            assert loop_estimator.fold_counts(_wire(counts[0]), _wire(counts[1]), j)
            if j == 0:
                settle(loop_estimator.state)  # the simulation's filter had been running (an unseen push)
            assert loop_estimator.predict_to(k) == delay
            np.testing.assert_array_equal(loop_estimator.xctl, seen[k], err_msg=f"step {k}")
            compared += 1
        loop_estimator.record_force(k, tau[k])
    assert compared > 1000
    assert np.max(np.abs(seen[delay:, 3])) > 0.1  # the velocities are estimated, not copied
    assert not np.array_equal(seen[delay:], states[delay:])
