"""The demo's table figures from a run's telemetry (`rtctl.demo.run_figures`), on synthetic
runs whose answers are known in closed form: a cart that follows each reference change as
a first-order lag settles to 1 cm in tau ln(step / 1 cm)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtctl.demo import EXPERIMENTS, SETTLED_M, run_figures, settling_time

DT = 0.001


def test_settling_time_is_when_the_error_enters_the_band_for_good():
    t = np.arange(0.0, 10.0, DT)
    error = np.where(t < 1.0, 0.5, 0.5 * np.exp(-(t - 1.0)))
    assert settling_time(t, error, 1.0, 10.0, 0.01) == pytest.approx(math.log(50.0), abs=2 * DT)
    # a later excursion out of the band moves the answer past it
    error[(t > 7.0) & (t < 7.1)] = 0.02
    assert settling_time(t, error, 1.0, 10.0, 0.01) == pytest.approx(6.1, abs=2 * DT)


def test_settling_time_is_nan_when_it_never_settles_or_the_run_ended_and_zero_when_never_out():
    t = np.arange(0.0, 5.0, DT)
    assert math.isnan(settling_time(t, np.full_like(t, 0.5), 1.0, 5.0, 0.01))
    assert math.isnan(settling_time(t, np.zeros_like(t), 6.0, 8.0, 0.01))  # no samples there
    assert math.isnan(settling_time(t, np.zeros_like(t), 1.0, 8.0, 0.01))  # they stop at 5 s
    assert settling_time(t, np.full_like(t, 0.001), 1.0, 5.0, 0.01) == 0.0


def _cartpole_run(tau: float, rest_force: float):
    """The cart-pole experiment as a perfect first-order follower: the reference steps at
    its switches, the cart lags it with ``tau``; theta decays from 0.05 rad after the impulse
    with ``tau``; the force is +-``rest_force`` at rest and 1 N while a step moves the cart."""
    exp = EXPERIMENTS["cartpole"]
    t = np.arange(0.0, exp.duration_s, DT)
    ref = np.zeros_like(t)
    level = 0.0
    for k, (start, _) in enumerate(exp.steps):
        level = 0.1 if k % 2 == 0 else -0.1
        ref[t >= start] = level
    x = np.zeros_like(t)
    for i in range(1, len(t)):  # the exact discretisation of x' = (ref - x) / tau
        x[i] = ref[i - 1] + (x[i - 1] - ref[i - 1]) * math.exp(-DT / tau)
    theta = np.where(t >= exp.impulse_s, 0.05 * np.exp(-(t - exp.impulse_s) / tau), 0.0)
    force = np.where(np.arange(len(t)) % 2 == 0, rest_force, -rest_force)
    force[t >= exp.steps[0][0]] = 1.0
    return exp, t, {"est_x": x, "est_theta": theta, "ref": ref, "force_cmd": force}


def test_the_figures_of_a_first_order_follower_are_its_closed_form_ones():
    tau = 0.4
    exp, t, log = _cartpole_run(tau, rest_force=0.05)
    figures = run_figures(exp, t, log)
    assert figures["rms_force_at_rest"] == pytest.approx(0.05)
    # the first step is 0.1 m (from 0), the others 0.2 m (from -+0.1)
    expected = [tau * math.log(0.1 / SETTLED_M)] + [tau * math.log(0.2 / SETTLED_M)] * 3
    assert figures["step_settling_each_s"] == pytest.approx(expected, abs=2 * DT)
    assert figures["step_settling_s"] == pytest.approx(np.mean(expected), abs=2 * DT)
    # theta (0.05 rad, 0.01 rad band) is slower to settle than x (at rest): tau ln 5
    assert figures["recovery_s"] == pytest.approx(tau * math.log(5.0), abs=2 * DT)
    # a 0.2 m step has decayed to 0.2 e^{-3 s / tau} by the last second of its plateau
    largest = 0.2 * math.exp(-3.0 / tau)
    assert figures["tracking_error_m"] == pytest.approx(largest, rel=0.01)  # the window opens after 15 s
    assert 0 < figures["tracking_rms_m"] < largest
    whole = (t <= exp.duration_s)
    assert figures["rms_force"] == pytest.approx(math.sqrt(np.mean(log["force_cmd"][whole] ** 2)))


def test_a_slower_follower_settles_later_and_tracks_worse():
    fast = run_figures(*_cartpole_run(0.3, rest_force=0.05))
    slow = run_figures(*_cartpole_run(0.6, rest_force=0.05))
    assert slow["step_settling_s"] > fast["step_settling_s"] + 0.5
    assert slow["recovery_s"] > fast["recovery_s"]
    assert slow["tracking_rms_m"] > fast["tracking_rms_m"]


def test_a_step_that_never_settles_is_nan_not_a_number_that_looks_fine():
    exp, t, log = _cartpole_run(0.4, rest_force=0.05)
    last_step = t >= exp.steps[-1][0]
    log["est_x"][last_step] = log["ref"][last_step] + 0.05  # 5 cm off for good
    figures = run_figures(exp, t, log)
    assert math.isnan(figures["step_settling_each_s"][-1])
    assert math.isnan(figures["step_settling_s"])


def test_a_run_that_stopped_before_the_steps_has_no_step_or_tracking_figure():
    exp, t, log = _cartpole_run(0.4, rest_force=0.05)
    early = t < 10.0
    figures = run_figures(exp, t[early], {k: v[early] for k, v in log.items()})
    assert math.isnan(figures["step_settling_s"])
    assert math.isnan(figures["tracking_rms_m"]) and math.isnan(figures["tracking_error_m"])
    # settled 0.64 s after the impulse, but the run ended inside the window it must stay for
    assert math.isnan(figures["recovery_s"])


def test_the_table_shows_a_dash_where_a_run_has_no_figure():
    from rtctl.demo import RunResult, format_table
    stopped = RunResult("tuned", rms_theta=1.2e-3, rms_force_at_rest=0.0535, tracking_rms_m=0.0029,
                        verdict="stopped after 10.0 s of 28 s")  # no steps, no recovery: NaN
    table = format_table([stopped]).splitlines()
    row = {line[:38].strip(): line[38:].strip() for line in table[1:]}
    assert row["step settling, to 1 cm [s]"] == "-" and row["recovered from the impulse [s]"] == "-"
    assert row["tracking error, RMS / largest [mm]"] == "2.9 / -"
    assert row["RMS force at rest [N]"] == "0.0535" and row["RMS theta, steady [rad]"] == "1.20e-03"
    assert "nan" not in "\n".join(table)
