"""Acceptance of the control logic on the lockstep HIL bench: real processes on a real pty,
rig time advancing one control period per SYNC, the daemon cycling back to back
(``loop.pacing = "lockstep"``). Nothing here depends on the machine's load: a run is a
function of the seed and the frames, and two runs with the same seed are bit-identical.

What is judged: catch, balance, the impulse, square-wave tracking, the crane's move,
saturation, frame loss / delay / corruption, and the state limits' trips."""

from __future__ import annotations

import numpy as np
import pytest

from tests.rig_runs import batch_run, control_columns, daemon_sections, rig_doc, since_release

RATE = 1000.0


def _window(truth, t0, t1):
    t = since_release(truth)
    return (t >= t0) & (t < t1)


def test_cartpole_catches_balances_rides_the_impulse_and_tracks_the_square_wave(tmp_path):
    doc = rig_doc(lockstep=True, initial={"theta": 0.1},
                  scenario=[{"kind": "impulse", "at_s": 8.0, "delta_rate": 0.3}])
    sections = daemon_sections(lockstep=True,
                               reference={"kind": "square", "amplitude": 0.1, "period_s": 8.0, "start_s": 12.0})
    summary, log, truth = batch_run(tmp_path, doc, sections, 28.0)
    assert summary["fault"] is None and summary["mode"] == "STOPPED"
    theta = truth["sync_x"][:, 1]
    steady = _window(truth, 4.0, 8.0)
    assert float(np.percentile(np.abs(theta[steady]), 99)) < 0.005
    assert float(np.max(np.abs(theta[_window(truth, 12.0, 28.0)]))) < 0.05  # tracking, still upright
    assert float(np.max(np.abs(theta[_window(truth, 8.0, 9.0)]))) > 0.02  # the impulse did hit
    assert float(np.max(np.abs(theta[_window(truth, 11.0, 12.0)]))) < 0.01  # and it recovered
    running = log["mode"] == 3
    t_run = (log["cycle"] - log["cycle"][np.flatnonzero(running)[0]]) / RATE
    for switch in (16.0, 20.0, 24.0):
        window = running & (t_run > switch - 1.0) & (t_run < switch - 0.05)
        assert float(np.max(np.abs(log["est_x"][window] - log["ref"][window]))) < 0.03
    # what the law saw against the truth, balancing: the Kalman filter beats differences
    rows = np.flatnonzero(running & (t_run > 2.0) & (t_run < 8.0))
    true_rate = truth["sync_x"][rows, 3]  # row k: SYNC(k); the estimate in row k is for cycle k
    kalman = float(np.sqrt(np.mean((log["est_theta_dot"][rows] - true_rate) ** 2)))
    difference = float(np.sqrt(np.mean((log["diff_theta_dot"][rows] - true_rate) ** 2)))
    assert kalman < difference and kalman < 0.05


@pytest.mark.heavy
def test_crane_moves_the_cart_and_damps_the_swing(tmp_path):
    doc = rig_doc("crane", lockstep=True, initial={"theta": 0.0}, hold="none")
    sections = daemon_sections(lockstep=True,
                               safety={"angle_window_rad": 1.2, "catch_angle_rad": 0.05, "catch_rate_rad_s": 0.1},
                               reference={"kind": "step", "amplitude": 0.3, "start_s": 1.0, "rate_limit": 0.3})
    summary, log, truth = batch_run(tmp_path, doc, sections, 12.0)
    assert summary["fault"] is None
    last = _window(truth, 9.0, 12.1)
    assert abs(float(np.mean(truth["sync_x"][last, 0])) - 0.3) < 0.02
    assert float(np.max(np.abs(truth["sync_x"][last, 1]))) < 0.01


# The runtime is generic in the plant (rtctl.runtime.rig_model): the rotary rigs run through the same
# daemon, wire and HIL with their tuned controllers, nothing in rtctl naming them. The
# inertia wheel is not among them: its wheel spins tens of revolutions while balancing and
# the driver's SET_LIMITS window (16-bit counts, compared with the 32-bit accumulated count)
# latches CART_LIMIT after 16 (docs/rig-bring-up.md).
@pytest.mark.heavy
@pytest.mark.parametrize("plant, start, impulse", [
    ("furuta", {"phi": 0.0, "theta": 0.1}, 0.3),        # arm phi actuated, pendulum theta
    ("pendubot", {"theta1": 0.0, "theta2": 0.05}, 0.2),  # shoulder actuated, elbow free
])
def test_a_rotary_rig_is_caught_balanced_and_rides_an_impulse(tmp_path, plant, start, impulse):
    doc = rig_doc(plant, lockstep=True, initial=start,
                  scenario=[{"kind": "impulse", "at_s": 5.0, "delta_rate": impulse}])
    # the plant's own input limit (none: the motor's 16.5 N m)
    sections = daemon_sections(lockstep=True, controller={"force_limit_n": 0.0})
    summary, log, truth = batch_run(tmp_path, doc, sections, 10.0)
    assert summary["fault"] is None and summary["mode"] == "STOPPED"
    assert (log["mode"] == 3).any()  # caught: RUNNING
    unactuated = truth["sync_x"][:, 1]
    assert float(np.max(np.abs(unactuated[_window(truth, 3.0, 5.0)]))) < 0.02   # balanced
    # the impulse hit (the rate jumped) and the estimator found it in its innovations
    assert float(np.max(np.abs(truth["sync_x"][_window(truth, 5.0, 6.0), 3]))) > 0.5 * impulse
    assert summary["counters"]["estimator_pushes"] >= 1
    assert float(np.max(np.abs(unactuated[_window(truth, 8.5, 10.0)]))) < 0.05  # and it recovered
    assert float(np.max(np.abs(log["force_cmd"]))) <= 16.5


def test_saturation_at_the_force_limit_still_recovers(tmp_path):
    # upright at rest, no hand needed: in lockstep rig time starts with the first SYNC
    doc = rig_doc(lockstep=True, initial={"theta": 0.0}, hold="none",
                  scenario=[{"kind": "impulse", "at_s": 2.0, "delta_rate": 0.3}])
    sections = daemon_sections(lockstep=True, controller={"force_limit_n": 2.5})
    summary, log, truth = batch_run(tmp_path, doc, sections, 8.0)
    assert summary["fault"] is None
    force = log["force_cmd"]
    assert float(np.max(np.abs(force))) == pytest.approx(2.5)  # the clamp was reached
    assert np.sum(np.abs(force) >= 2.5 - 1e-9) > 20
    assert float(np.max(np.abs(truth["sync_x"][_window(truth, 7.0, 8.0), 1]))) < 0.01


@pytest.mark.heavy
def test_rides_through_frame_loss_and_corruption(tmp_path):
    """5% of the rig's frames lost, 1% corrupted (serial: a flipped byte): the loop acts on
    what it has, the estimate carried over the gaps."""
    faults = {"seed": 11, "tx_loss_rate": 0.05, "corrupt_rate": 0.01}
    doc = rig_doc(lockstep=True, initial={"theta": 0.05}, faults=faults)
    # A frame that never comes is waited for until loop.lockstep_timeout_s (0.5 s): some of the
    # ~500 losses are, ~15 s of a 25 s test. 0.1 s is still far beyond the rig's reply (~1 ms)
    # and decides the same: the loop goes on without that SENSOR.
    sections = daemon_sections(lockstep=True, loop={"lockstep_timeout_s": 0.1})
    summary, log, truth = batch_run(tmp_path, doc, sections, 10.0)
    assert summary["fault"] is None
    c = summary["counters"]
    assert c["crc_errors"] > 20 and c["malformed_frames"] >= c["crc_errors"]  # counted, by kind
    assert float(np.percentile(np.abs(truth["sync_x"][_window(truth, 4.0, 10.0), 1]), 99)) < 0.01


@pytest.mark.heavy
def test_rides_through_a_sensor_delay_of_three_periods(tmp_path):
    """3 ms of added reply latency at 1 kHz, and the loop told so (sensor_delay_cycles = 3):
    it acts on SENSOR(k-3), predicted three periods on with the forces applied since."""
    doc = rig_doc(lockstep=True, initial={"theta": 0.05}, faults={"latency_fixed_us": 3000.0})
    summary, log, truth = batch_run(tmp_path, doc, daemon_sections(lockstep=True, delay=3), 10.0)
    assert summary["fault"] is None
    assert float(np.percentile(np.abs(truth["sync_x"][_window(truth, 4.0, 10.0), 1]), 99)) < 0.01
    running = log["mode"] == 3
    assert np.all(log["sensor_age"][running] == 3)


def test_the_state_limits_trip_and_the_motor_is_off_after(tmp_path):
    """An impulse no 6 N can catch: the pendulum leaves the window, the loop trips and
    disables the driver; the rig's truth shows the motor off from then on."""
    doc = rig_doc(lockstep=True, initial={"theta": 0.0}, hold="none",
                  scenario=[{"kind": "impulse", "at_s": 1.0, "delta_rate": 4.0}])
    summary, log, truth = batch_run(tmp_path, doc, daemon_sections(lockstep=True), 4.0)
    assert summary["fault"] is not None and "outside the window" in summary["fault"]["reason"]
    reasons = list(truth["transition_reason"])
    assert "disable" in reasons
    off = float(truth["transition_t"][reasons.index("disable")])
    assert np.all(truth["sync_setpoint"][truth["sync_t"] > off] == 0.0)
    faulted = log["mode"] == 5
    assert faulted.any() and np.all(np.isnan(log["est_theta"][faulted]))  # never an estimate past the trip


@pytest.mark.heavy
def test_the_same_seed_gives_bit_identical_runs(tmp_path):
    faults = {"seed": 5, "tx_loss_rate": 0.02, "latency_jitter": "uniform", "latency_jitter_us": 1000.0,
              "corrupt_rate": 0.005, "duplicate_rate": 0.01, "reorder_rate": 0.01}
    doc = rig_doc(lockstep=True, initial={"theta": 0.08}, faults=faults,
                  scenario=[{"kind": "impulse", "at_s": 2.0, "delta_rate": 0.3}])
    runs = [batch_run(tmp_path / f"run{i}", doc, daemon_sections(lockstep=True, delay=2), 4.0) for i in range(2)]
    (s1, log1, truth1), (s2, log2, truth2) = runs
    # (which read path took a SENSOR, the frame's fast one or the stream decoder's, depends
    # on how the bytes were split between reads: the only counter that may differ)
    differ = {k: (v, s2["counters"][k]) for k, v in s1["counters"].items()
              if s2["counters"][k] != v and k != "decided_on_read"}
    assert not differ, differ
    c = s1["counters"]
    assert c["sensors_missing"] > 10 and c["sensors_stale"] > 0 and c["crc_errors"] > 0, c  # the faults were there
    for key, column in control_columns(log1).items():
        np.testing.assert_array_equal(column, log2[key], err_msg=key)
    np.testing.assert_array_equal(truth1["sync_x"], truth2["sync_x"])
    np.testing.assert_array_equal(truth1["cmd_force"], truth2["cmd_force"])


@pytest.mark.heavy
def test_a_motor_dead_zone_stepped_over_balances_as_the_rig_without_one(tmp_path):
    """The driver gives nothing for |F| < 0.05 N (the faults example's dead zone): the law's
    quiet forces at rest go missing. With ``controller.deadband_n`` the COMMAND steps over
    it, and the run is the clean rig's again (measured over 45 s: largest |x| 0.178 ->
    0.115 m, the clean rig's 0.116; RMS theta 0.0201 -> 0.0111 rad, clean 0.0112). Judged
    over one period of the square wave, 5-15 s (over 5-25 s: 0.0203 -> 0.0103, clean 0.0106;
    over 5-15 s: 0.0189 -> 0.0087, clean 0.0094)."""
    square = {"kind": "square", "amplitude": 0.1, "period_s": 10.0, "start_s": 5.0}
    figures = {}
    for name, driver_deadband, compensated in (("clean", 0.0, 0.0), ("dead zone", 0.05, 0.0),
                                               ("stepped over", 0.05, 0.05)):
        doc = rig_doc(lockstep=True, initial={"theta": 0.05},
                      driver={"force_limit_n": 6.0, "deadband_n": driver_deadband})
        sections = daemon_sections(lockstep=True, reference=square,
                                   controller={"gains": "tuned", "deadband_n": compensated})
        summary, log, truth = batch_run(tmp_path / name.replace(" ", "-"), doc, sections, 15.0)
        assert summary["fault"] is None, name
        moving = _window(truth, 5.0, 15.0)
        figures[name] = (float(np.sqrt(np.mean(truth["sync_x"][moving, 1] ** 2))),
                         float(np.max(np.abs(truth["sync_x"][moving, 0]))))
    (clean_rms, clean_x), (dead_rms, dead_x), (comp_rms, comp_x) = figures.values()
    assert dead_rms > 1.4 * clean_rms  # the dead zone costs the law (else this test shows nothing)
    assert comp_rms < 1.1 * clean_rms and comp_x < clean_x + 0.01, figures
