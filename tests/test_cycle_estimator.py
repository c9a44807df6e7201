"""The loop's packed, compiled estimator step equals the filter written out with kf_update."""

import numpy as np
import pytest

import plants
from rtctl.cycle_estimator import CycleEstimator
from rtctl.estimate import design_kalman, kf_update


def reference_run(kf, n, ys, measured, forces, *, alpha, rate, use_kalman, delay):
    """The estimate the loop computed before the packed step: kf_update and a Python loop."""
    xhat, xdiff, pred = np.zeros(2 * n), np.zeros(2 * n), np.zeros(2 * n)
    y_prev = np.zeros(n)
    applied, before = np.zeros(1), np.zeros(1)
    L0 = np.zeros_like(kf.L)
    started = False
    out = []
    for y, got, force in zip(ys, measured, forces):
        u_meas = applied if delay == 0 else before
        if got:
            if not started:
                xhat[:n], xhat[n:] = y, 0.0
                xdiff[:n], xdiff[n:] = y, 0.0
                y_prev[:] = y
                started = True
            kf_update(xhat, y, u_meas, kf.Ad, kf.Bd, kf.L, kf.tau_eq, pred)
            for i in range(n):
                xdiff[n + i] += alpha * ((y[i] - y_prev[i]) * rate - xdiff[n + i])
                xdiff[i] = y[i]
                y_prev[i] = y[i]
        elif started:
            kf_update(xhat, y, u_meas, kf.Ad, kf.Bd, L0, kf.tau_eq, pred)
        xctl = (xhat if use_kalman else xdiff).copy()
        if delay and started:
            kf_update(xctl, y, applied, kf.Ad, kf.Bd, L0, kf.tau_eq, pred)
        out.append(np.concatenate([xhat, xdiff, xctl]) if started else None)
        before[0], applied[0] = applied[0], force
    return out


@pytest.mark.parametrize("use_kalman", [True, False])
@pytest.mark.parametrize("delay", [0, 1])
def test_packed_step_matches_the_written_out_filter(use_kalman, delay):
    plant = plants.get("cartpole")
    n, dt = plant.n, 1e-3
    kf = design_kalman(plant, dt, np.array([1 / 51200, 2 * np.pi / 2048]), accel_noise=0.03)
    rng = np.random.default_rng(3)
    steps = 400
    ys = np.cumsum(rng.normal(0, 1e-3, (steps, n)), axis=0)
    measured = rng.random(steps) > 0.1
    measured[0] = False  # nothing yet: the estimate must not start
    forces = rng.normal(0, 2.0, steps)
    alpha = dt / (0.01 + dt)
    ref = reference_run(kf, n, ys, measured, forces, alpha=alpha, rate=1 / dt, use_kalman=use_kalman, delay=delay)

    est = CycleEstimator(kf, n, diff_alpha=alpha, rate_hz=1 / dt, use_kalman=use_kalman, delay_cycles=delay)
    started = False
    for k in range(steps):
        if measured[k]:
            est.y[:] = ys[k]
            if not started:
                est.start()
                started = True
            est.update(measured=True)
        elif started:
            est.update(measured=False)
        if ref[k] is None:
            assert not started
        else:
            got = np.concatenate([est.xhat, est.xdiff, est.xctl])
            np.testing.assert_allclose(got, ref[k], rtol=1e-12, atol=1e-12)
        est.applied_before[0], est.applied[0] = est.applied[0], forces[k]
    assert started and np.any(est.xhat[n:] != 0.0)


def test_counts_step_unwraps_scales_and_restarts_like_the_python_path():
    """update_counts(raw cart, raw pend, restart) equals CountUnwrapper on each channel, the
    scaling into y, start() when restarting, and update(measured=True); across wraps of
    the 16-bit fields and a restart in the middle (the unwrappers carry on through it)."""
    import firmware_protocol as fp

    plant = plants.get("cartpole")
    n, dt = plant.n, 1e-3
    kf = design_kalman(plant, dt, np.array([1 / 51200, 2 * np.pi / 2048]), accel_noise=0.03)
    scales, offset = (1 / 51200, -2 * np.pi / 2048), 1024
    kwargs = dict(diff_alpha=0.1, rate_hz=1 / dt, use_kalman=True, delay_cycles=0)
    fast = CycleEstimator(kf, n, encoders=((0, scales[0], 0, 16), (1, scales[1], offset, 16)), **kwargs)
    slow = CycleEstimator(kf, n, **kwargs)
    cart_u, pend_u = fp.CountUnwrapper(16), fp.CountUnwrapper(16)
    rng = np.random.default_rng(7)
    true = np.cumsum(rng.integers(-9000, 9000, (600, 2)), axis=0) + [32000, -32000]  # wraps many times
    wire = (true + 32768) % 65536 - 32768
    assert np.ptp(true[:, 0]) > 65536 and np.ptp(true[:, 1]) > 65536
    for k, (cart, pend) in enumerate(wire):
        restart = k in (0, 300)
        fast.update_counts(int(cart), int(pend), restart)
        slow.y[0] = cart_u.update(int(cart)) * scales[0]
        slow.y[1] = (pend_u.update(int(pend)) - offset) * scales[1]
        if restart:
            slow.start()
        slow.update(measured=True)
        assert np.array_equal(fast.y, slow.y), k
        assert np.array_equal(fast.xhat, slow.xhat) and np.array_equal(fast.xctl, slow.xctl), k
    assert cart_u.value == true[-1, 0] - true[0, 0] + wire[0, 0]
