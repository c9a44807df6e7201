"""Encoder quantisation and the steady-state Kalman filter."""

import numpy as np

import plants
from rtctl.controller.cycle_estimator import CycleEstimator
from rtctl.controller.estimate import design_kalman, quantise
from rtctl.controller.numeric_linear import zoh as discretise
from rtctl.controller.linear import linearise


def test_quantise_rounds_to_the_nearest_count_and_zero_resolution_is_exact():
    res = np.array([2 * np.pi / 2048, 0.0])
    out = np.zeros(2)
    quantise(np.array([0.0016, 0.123456789]), res, out)  # 0.0016 rad = 0.52 counts -> 1 count
    assert out[0] == res[0] and out[1] == 0.123456789
    quantise(np.array([-0.0015, 0.0]), res, out)          # -0.49 counts -> 0
    assert out[0] == 0.0


def test_discretisation_matches_the_matrix_exponential_of_a_double_integrator():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    Ad, Bd = discretise(A, B, 0.01)
    assert np.allclose(Ad, [[1, 0.01], [0, 1]]) and np.allclose(Bd, [[0.5e-4], [0.01]])


def test_filter_tracks_the_linear_plant_from_quantised_positions():
    """On the linearised cart-pole (open loop, small input), the loop's estimator (the one
    the digital simulations run too) converges on the velocity although only quantised
    positions are measured."""
    plant = plants.get("cartpole")
    dt = 1e-3
    res = np.array([1 / 51200, 2 * np.pi / 2048])
    kf = design_kalman(plant, dt, res, accel_noise=1.0)
    lin = linearise(plant)
    Ad, Bd = discretise(lin.A, lin.B, dt)
    est = CycleEstimator(kf, 2, diff_alpha=1.0, rate_hz=1 / dt, use_kalman=True, history=16, encoders=())
    x = np.array([0.0, 0.01, 0.05, 0.0])
    y = np.zeros(2)
    errs = []
    for k in range(1500):
        quantise(x[:2], res, y)
        est.y[:] = y
        assert est.fold_y(k) and est.predict_to(k) == 0
        errs.append(abs(est.xctl[3] - x[3]))
        force = 0.3 * np.sin(0.01 * k)
        est.record_force(k, force)
        x = Ad @ x + Bd @ np.array([force])
    assert np.mean(errs[-300:]) < 0.02  # rad/s; one count per ms would be 3 rad/s


def test_the_matrices_are_packed_by_their_table_and_the_compiled_estimator_reads_it_there():
    import pytest

    from rtctl.controller import cycle_estimator as ce
    from rtctl.controller.estimate import MatsLayout, estimator_mats

    kf = design_kalman(plants.get("cartpole"), 1e-3, np.array([0.5 / 25600, 2 * np.pi / 2048]), accel_noise=0.05)
    layout, mats = MatsLayout.of(kf), estimator_mats(kf)
    assert layout.size == len(mats)
    np.testing.assert_array_equal(mats[layout.slice("L")], kf.L.ravel())
    np.testing.assert_array_equal(mats[layout.slice("schedule")], kf.gain_schedule().ravel())
    est = CycleEstimator(kf, 2, diff_alpha=1.0, rate_hz=1000.0, use_kalman=True, history=8)
    for slot, name in ((ce.M_BD, "Bd"), (ce.M_L, "L"), (ce.M_TAU, "tau_eq"), (ce.M_PUSH, "push"),
                       (ce.M_SCHED, "schedule")):
        assert est.state[slot] == layout.offset(name)
    with pytest.raises(KeyError, match="MatsLayout has no block 'C'"):
        layout.offset("C")
