"""The loop's estimator (rtctl.controller.cycle_estimator): measurements folded when they come, the
estimate carried to now with the forces applied, equal to the filter written out with
numpy; late, lost and stale SENSORs; unwrapping of the 16-bit counts."""

import numpy as np
import pytest

import plants
from rtctl.controller.cycle_estimator import CycleEstimator, history_length, settle
from rtctl.controller.estimate import design_kalman

DT = 1e-3


@pytest.fixture(scope="module")
def kf():
    return design_kalman(plants.get("cartpole"), DT, np.array([1 / 51200, 2 * np.pi / 2048]), accel_noise=0.03)


def _estimator(kf, use_kalman=True, history=16, encoders=()):
    return CycleEstimator(kf, 2, diff_alpha=DT / (0.01 + DT), rate_hz=1 / DT, use_kalman=use_kalman,
                          history=history, encoders=encoders)


class Reference:
    """The filter written out with numpy: predict with the force of each period, update
    with a measurement when there is one (the i-th update after the start with the
    schedule's gain i, then the steady gain; a settled filter's innovation beyond the push
    threshold on any coordinate starts the schedule again; where the gate is open (settled
    for a schedule's length without a push, with every gated velocity and its change within
    the push threshold a period) an innovation that differs
    from the residual the last update let through left by more than the gate per period
    since the previous reading keeps the prediction, up to the hold's number of readings in
    a row, and then starts the schedule again from the reading's positions), carry to the
    cycle asked for."""

    def __init__(self, kf, forces):
        self.Ad, self.Bd, self.L, self.tau_eq = kf.Ad, kf.Bd, kf.L, kf.tau_eq
        self.schedule, self.push, self.gate, self.hold = kf.schedule, kf.push, kf.gate, kf.gate_hold
        self.dt = kf.dt
        self.forces = forces
        self.pushes = self.outliers = self.run = self.quiet = 0

    def update(self, at, pred, y, gap):
        """(x, next index) after the update number ``at`` since the schedule last started,
        for the reading ``y`` ``gap`` cycles after the previous one."""
        innovation = y - pred[:2]
        settled = at >= len(self.schedule)
        quiet = settled and self.quiet >= len(self.schedule)
        bound = self.push / self.dt
        calm = np.all((self.gate <= 0) | ((np.abs(pred[2:]) <= bound) & (np.abs(pred[2:] - self.x[2:]) <= bound)))
        if quiet and calm and np.any((self.gate > 0) & (np.abs(innovation - self.resid) > self.gate * gap)):
            if self.run < self.hold:  # held off: the prediction stands
                self.run += 1
                self.outliers += 1
                return pred, at
            self.run = self.quiet = 0  # believed: the gated positions jump to the reading
            self.pushes += 1
            at = 0
            pred = pred.copy()
            pred[:2] = np.where(self.gate > 0, y, pred[:2])
            innovation = y - pred[:2]
        else:
            self.run = 0
            self.quiet += settled
            if settled and np.any((self.push > 0) & (np.abs(innovation) > self.push)):
                at = 0
                self.pushes += 1
                self.quiet = 0
        gain, at = (self.schedule[at], at + 1) if at < len(self.schedule) else (self.L, at)
        x = pred + gain @ innovation
        self.resid = y - x[:2]
        return x, at

    def step(self, x, c):
        return self.Ad @ x + self.Bd @ (np.array([self.forces[c]]) - self.tau_eq)

    def filtered(self, ys, measured_at):
        """x at the last measured cycle, every measured cycle folded in order."""
        first = measured_at[0]
        x = np.concatenate([ys[first], np.zeros(2)])
        at = 0
        self.pushes = self.outliers = self.run = self.quiet = 0
        self.resid = np.zeros(2)
        for prev, j in zip(measured_at, measured_at[1:]):
            for c in range(prev, j - 1):
                x = self.step(x, c)
            self.x = x  # where the prediction started (the calm test's velocity change)
            pred = self.step(x, j - 1)
            x, at = self.update(at, pred, ys[j], j - prev)
        return x

    def carried(self, x, j, k):
        for c in range(j, k):
            x = self.step(x, c)
        return x


def test_folding_every_sensor_in_its_cycle_is_the_written_out_filter(kf):
    """Through the gain schedule, the steady gain after it, and the pushes that restart it
    (the random walk here moves far more than the model predicts)."""
    rng = np.random.default_rng(3)
    steps = 400
    ys = np.cumsum(rng.normal(0, 1e-3, (steps, 2)), axis=0)
    forces = rng.normal(0, 2.0, steps)
    ref = Reference(kf, forces)
    est = _estimator(kf)
    assert est.predict_to(0) == -1  # nothing yet: no estimate
    for k in range(steps):
        est.y[:] = ys[k]
        assert est.fold_y(k)
        assert est.predict_to(k) == 0
        expected = ref.filtered(ys, list(range(k + 1)))
        np.testing.assert_allclose(est.xm, expected, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(est.xctl, est.xm)
        est.record_force(k, forces[k])
    assert np.any(est.xm[2:] != 0.0)
    assert est.pushes == ref.pushes > 0


@pytest.mark.parametrize("delay", [1, 3])
def test_a_sensor_delay_of_several_periods_is_carried_to_now_with_the_forces_applied(kf, delay):
    rng = np.random.default_rng(5)
    steps = 200
    ys = np.cumsum(rng.normal(0, 1e-3, (steps, 2)), axis=0)
    forces = rng.normal(0, 2.0, steps)
    ref = Reference(kf, forces)
    est = _estimator(kf)
    for k in range(steps):
        j = k - delay
        if j >= 0:
            est.y[:] = ys[j]
            assert est.fold_y(j)
            assert est.predict_to(k) == delay
            expected = ref.carried(ref.filtered(ys, list(range(j + 1))), j, k)
            np.testing.assert_allclose(est.xctl, expected, rtol=1e-9, atol=1e-11)
        est.record_force(k, forces[k])


def test_lost_sensors_are_predicted_across_and_a_late_one_is_still_folded(kf):
    rng = np.random.default_rng(7)
    steps = 120
    ys = np.cumsum(rng.normal(0, 1e-3, (steps, 2)), axis=0)
    forces = rng.normal(0, 2.0, steps)
    ref = Reference(kf, forces)
    lost = {5, 6, 7, 30, 31, 60, 91}
    late = {40: 43, 80: 82, 90: 92}  # SENSOR(j) arrives in cycle k
    arrivals: dict[int, list[int]] = {}
    for j in range(steps):
        if j not in lost:
            arrivals.setdefault(late.get(j, j), []).append(j)
    est = _estimator(kf)
    folded = []
    for k in range(steps):
        for j in sorted(arrivals.get(k, [])):
            est.y[:] = ys[j]
            assert est.fold_y(j) == (not folded or j > folded[-1])
            if not folded or j > folded[-1]:
                folded.append(j)
        age = est.predict_to(k)
        assert age == k - folded[-1]
        expected = ref.carried(ref.filtered(ys, folded), folded[-1], k)
        np.testing.assert_allclose(est.xctl, expected, rtol=1e-9, atol=1e-11)
        est.record_force(k, forces[k])
    # SENSOR(40) came after SENSOR(41..42): it was stale by then and changed nothing
    assert 40 not in folded and 80 not in folded and 41 in folded
    assert 90 in folded and 92 in folded  # late, but the newest when it came: folded, then SENSOR(92)


def test_a_stale_sensor_changes_nothing(kf):
    est = _estimator(kf)
    for j, y in ((0, 0.0), (1, 1e-3), (2, 2e-3)):
        est.y[:] = y
        est.fold_y(j)
    before = est.state.copy()
    est.y[:] = 9.0
    assert not est.fold_y(2) and not est.fold_y(1)
    est.y[:] = before[est.layout.offset("y"):est.layout.offset("y") + 2]
    np.testing.assert_array_equal(est.state, before)


def test_a_gap_longer_than_the_history_restarts_at_the_measurement(kf):
    est = _estimator(kf, history=8)
    est.y[:] = (0.01, 0.02)
    est.fold_y(0)
    est.record_force(0, 3.0)
    est.y[:] = (0.05, -0.01)
    assert est.fold_y(20)
    np.testing.assert_array_equal(est.xm, [0.05, -0.01, 0.0, 0.0])


def test_the_filtered_difference_uses_the_gap_between_measurements(kf):
    est = _estimator(kf, use_kalman=False)
    est.y[:] = (0.0, 0.0)
    est.fold_y(0)
    est.y[:] = (0.004, 0.0)
    est.fold_y(4)  # 4 mm in 4 periods: 1 m/s, filtered
    alpha = DT / (0.01 + DT)
    assert est.xdiff[2] == pytest.approx(alpha * 1.0)
    est.predict_to(4)
    np.testing.assert_array_equal(est.xctl, est.xdiff)


def test_restart_starts_afresh_at_the_next_measurement(kf):
    est = _estimator(kf)
    est.y[:] = (0.1, 0.1)
    est.fold_y(0)
    est.restart()
    assert est.predict_to(1) == -1
    est.y[:] = (0.2, -0.1)
    assert est.fold_y(1)
    np.testing.assert_array_equal(est.xm, [0.2, -0.1, 0.0, 0.0])


def test_history_length_is_a_power_of_two_above_the_oldest_useful_sensor():
    assert history_length(1) == 8
    assert history_length(11) == 16 and history_length(15) == 16 and history_length(16) == 32


def test_counts_unwrap_and_scale_like_the_python_unwrapper(kf):
    """fold_counts(raw cart, raw pend, j) equals CountUnwrapper on each channel and the
    scaling into y, across many wraps of the 16-bit fields and a restart in the middle
    (the unwrappers carry on through it)."""
    scales, offset = (1 / 51200, -2 * np.pi / 2048), 1024
    fast = _estimator(kf, encoders=((0, scales[0], 0, 16), (1, scales[1], offset, 16)))
    from tests.protocol_reference import CountUnwrapper

    cart_u, pend_u = CountUnwrapper(16), CountUnwrapper(16)
    rng = np.random.default_rng(7)
    true = np.cumsum(rng.integers(-9000, 9000, (600, 2)), axis=0) + [32000, -32000]  # wraps many times
    wire = (true + 32768) % 65536 - 32768
    assert np.ptp(true[:, 0]) > 65536 and np.ptp(true[:, 1]) > 65536
    for k, (cart, pend) in enumerate(wire):
        if k == 300:
            fast.restart()
        assert fast.fold_counts(int(cart), int(pend), k)
        expected = (cart_u.update(int(cart)) * scales[0], (pend_u.update(int(pend)) - offset) * scales[1])
        assert tuple(fast.y) == expected, k
        if k == 300:
            np.testing.assert_array_equal(fast.xm[:2], fast.y)  # restarted there, at rest
            np.testing.assert_array_equal(fast.xm[2:], 0.0)
    assert cart_u.value == true[-1, 0] - true[0, 0] + wire[0, 0]


def _quantised(kf, q):
    return kf.resolution * np.floor(q / kf.resolution + 0.5)


def _track_a_push(kf, speed, steps=60):
    """A settled filter at rest; the pendulum is pushed to ``speed`` rad/s at cycle 0 and
    moves as the model says from there (no force). The velocity error at the end."""
    est = _estimator(kf)
    x = np.zeros(4)
    est.y[:] = 0.0
    est.fold_y(-1)
    settle(est.state)  # the filter has been running at rest
    x[3] = speed
    for k in range(steps):
        est.y[:] = _quantised(kf, x[:2])
        est.fold_y(k)
        est.record_force(k, 0.0)
        x = kf.Ad @ x + kf.Bd @ (np.zeros(1) - kf.tau_eq)
    return abs(est.xm[3] - x[3]), est.pushes


def test_a_push_the_filter_did_not_see_is_found_and_its_velocity_relearned_in_tens_of_ms():
    """The steady gain of a quiet filter takes ~130 ms for the velocities; after a push it
    finds in the innovations the schedule re-learns one within 60 ms."""
    plant, res = plants.get("cartpole"), np.array([1 / 51200, 2 * np.pi / 2048])
    with_push = design_kalman(plant, DT, res, accel_noise=0.03)
    without = design_kalman(plant, DT, res, accel_noise=0.03, push_counts=0.0, gate_counts=0.0)
    error, pushes = _track_a_push(with_push, 1.0)
    slow_error, slow_pushes = _track_a_push(without, 1.0)
    assert pushes == 1 and slow_pushes == 0
    assert error < 0.1 < 0.3 < slow_error


def test_at_rest_within_a_count_no_push_is_seen(kf):
    """A limit cycle of a count on the pendulum and a few on the cart, for 5 s: the quiet
    steady filter all along."""
    est = _estimator(kf)
    est.y[:] = 0.0
    est.fold_y(0)
    for k in range(1, 5000):
        t = k * DT
        q = np.array([4 * kf.resolution[0] * np.sin(2 * np.pi * 1.3 * t),
                      0.9 * kf.resolution[1] * np.sin(2 * np.pi * t)])
        est.y[:] = _quantised(kf, q)
        est.fold_y(k)
        est.record_force(k, 0.0)
    assert est.pushes == 0


def _settled_at_rest(kf):
    est = _estimator(kf)
    est.y[:] = 0.0
    est.fold_y(0)
    settle(est.state)  # the filter has been running at rest, long enough for the gate to open
    for k in range(1, 300):
        est.y[:] = 0.0
        est.fold_y(k)
        est.record_force(k, 0.0)
    return est


def _glitch(kf, counts, samples, start=300, steps=300):
    """A settled filter at rest; from cycle ``start`` the pendulum's reading is ``counts``
    off for ``samples`` SENSORs, then true again. The largest |theta| and |theta_dot| the
    filter saw, and the filter."""
    est = _settled_at_rest(kf)
    worst = np.zeros(2)
    for k in range(start, start + steps):
        est.y[:] = [0.0, counts * kf.resolution[1] if k < start + samples else 0.0]
        est.fold_y(k)
        est.predict_to(k + 1)
        worst = np.maximum(worst, np.abs(est.xctl[[1, 3]]))
        est.record_force(k, 0.0)
    return worst, est


def test_an_encoder_glitch_is_held_off_and_the_estimate_stays_where_the_pendulum_is(kf):
    """40 counts for 3 SENSORs (the HIL's glitch): the filter keeps its prediction. Taken
    as a push instead (no gate), the schedule's gains read it as a velocity of tens of rad/s."""
    worst, est = _glitch(kf, 40, 3)
    assert est.outliers == 3 and est.pushes == 0
    assert worst[0] < kf.resolution[1] and worst[1] < 0.01
    ungated = design_kalman(plants.get("cartpole"), DT, kf.resolution, accel_noise=0.03, gate_counts=0.0)
    worst_ungated, ungated_est = _glitch(ungated, 40, 3)
    assert ungated_est.outliers == 0 and ungated_est.pushes == 1
    assert worst_ungated[1] > 10.0


def test_a_reading_that_stays_off_is_believed_after_the_hold_and_relearned_as_a_push(kf):
    """The encoder really moved (the pendulum was knocked, a belt slipped): after the hold
    (8 ms at 1 kHz) the reading is the rig's, and the schedule takes the estimate there."""
    assert kf.gate_hold == 8
    worst, est = _glitch(kf, 40, 100, steps=100)
    assert est.outliers == kf.gate_hold and est.pushes == 1
    # within two counts 90 ms later (a pendulum held off upright is not the model's: it falls)
    assert abs(est.xm[1] - 40 * kf.resolution[1]) < 2 * kf.resolution[1] and abs(est.xm[3]) < 0.5


def test_the_gate_grows_with_the_gap_since_the_last_reading(kf):
    """After SENSORs were lost the model has had longer to miss: 10 counts after a gap of
    two periods is within the gate (6 a period), after one it is not."""
    for gap, held in ((1, 1), (2, 0)):
        est = _settled_at_rest(kf)
        est.y[:] = [0.0, 10 * kf.resolution[1]]
        est.fold_y(299 + gap)
        assert est.outliers == held, gap


@pytest.mark.heavy
def test_glitches_in_and_out_of_the_schedule_are_the_written_out_filter(kf):
    """Bursts of independent offsets (up to 40 counts) on the pendulum, one of them while
    the schedule runs after a restart (the gate is shut there), and a jump that stays:
    compiled and written out agree."""
    rng = np.random.default_rng(11)
    steps = 1200
    ys = np.cumsum(rng.normal(0, 2e-5, (steps, 2)), axis=0)
    count = kf.resolution[1]
    for start in (40, 700, 850):  # 40: in the schedule after the start; 700, 850: quiet
        for k in range(start, start + 3):
            ys[k, 1] += rng.integers(1, 41) * rng.choice((-1, 1)) * count
    ys[1000:, 1] += 30 * count  # stays: believed after the hold
    forces = rng.normal(0, 0.05, steps)
    ref = Reference(kf, forces)
    est = _estimator(kf)
    for k in range(steps):
        est.y[:] = ys[k]
        assert est.fold_y(k)
        if k % 20 == 0 or k >= 995:  # the written-out filter runs from the start each time
            np.testing.assert_allclose(est.xm, ref.filtered(ys, list(range(k + 1))), rtol=1e-9, atol=1e-11)
        est.record_force(k, forces[k])
        if k == 100:
            assert est.outliers == 0  # the burst at 40 came in the start's schedule
    ref.filtered(ys, list(range(steps)))
    assert est.outliers == ref.outliers >= 3 + kf.gate_hold
    assert est.pushes == ref.pushes >= 1
