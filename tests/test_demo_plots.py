"""The demo's figures (`rtctl.demo.run_figure`) on a synthetic run: a FAULT with its reason,
the impulse and the square wave's start labelled, the loop's estimate over the rig's truth."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import pytest
import numpy as np

from rtctl.demo import EXPERIMENTS, RunResult, run_figure

RATE = 1000.0


def _run(fault_row: int | None):
    """28 s caught at row 500 (cycle 500; the truth's SYNC clock the same), FAULT from ``fault_row``."""
    n = 28_500
    k = np.arange(n, dtype=float)
    theta = 0.01 * np.sin(k / 900.0)
    x = 0.05 * np.sin(k / 4000.0)
    mode = np.where(k < 500, 2, 3).astype(float)
    if fault_row is not None:
        mode[fault_row:] = 5
    log = {"cycle": k, "mode": mode, "est_theta": theta + 1e-4, "est_x": x - 1e-4, "ref": np.zeros(n),
           "force_cmd": np.zeros(n), "sync_to_command_us": np.full(n, 30.0), "lateness_us": np.full(n, 5.0)}
    truth = {"sync_cycle": k % 65536, "sync_t": k / RATE, "sync_x": np.stack([x, theta, 0 * k, 0 * k], axis=1),
             "release_t": np.array(0.0)}
    return truth, log


def test_a_fault_its_reason_the_impulse_the_square_wave_and_the_estimate_over_the_truth():
    exp = EXPERIMENTS["cartpole"]
    truth, log = _run(fault_row=20_500)
    result = RunResult("tuned", verdict="FAULT", fault="x outside the soft limit 0.42 m")
    fig = run_figure(exp, result, truth, log, RATE)
    try:
        texts = [t.get_text().replace("\n", " ") for ax in fig.axes for t in ax.texts]
        assert any(t.startswith("FAULT at 20.00 s") and "x outside the soft limit 0.42 m" in t for t in texts)
        assert any(t.startswith("impulse +0.3 rad/s") for t in texts)
        assert any(t.startswith("square wave +-0.1 m starts") for t in texts)
        for ax, at in ((ax, at) for ax in fig.axes for at in (8.0, 12.0, 20.0)):  # on every panel
            assert any(list(line.get_xdata()) == [at, at] for line in ax.lines), (ax.get_ylabel(), at)
        labels = {line.get_label(): line for line in fig.axes[0].lines}
        assert "theta (rig's truth)" in labels and "theta (the loop's estimate)" in labels
        est = labels["theta (the loop's estimate)"]
        t_log = (log["cycle"] - 500) / RATE
        shown = (t_log >= -0.5) & (t_log <= exp.duration_s)
        assert np.array_equal(est.get_ydata(), log["est_theta"][shown])  # the telemetry's, not the truth's
    finally:
        plt.close(fig)


def test_no_fault_no_fault_mark():
    truth, log = _run(fault_row=None)
    fig = run_figure(EXPERIMENTS["cartpole"], RunResult("tuned", verdict="balanced"), truth, log, RATE)
    try:
        assert not [t for ax in fig.axes for t in ax.texts if t.get_text().startswith("FAULT")]
    finally:
        plt.close(fig)


def _swing_run():
    """A swing from hanging over the top to a turn round (the rig's truth unwrapped, 3 pi to
    2 pi... as the loop reads it a turn lower), caught at row 6000 of 24 000, every row
    at its deadline."""
    from rtctl.demo import FROM_HANGING

    exp = FROM_HANGING["cartpole"]
    n, catch = 24_000, 6_000
    k = np.arange(n, dtype=float)
    swing = k < catch
    up = np.clip((k - 500) / (catch - 500), 0.0, 1.0)  # hanging at rest while armed, then over the top
    theta = math.pi + math.pi * up * (1 + 0.1 * np.sin(up * 20.0) * (1 - up))
    w = np.gradient(theta) * RATE
    mode = np.where(k < 500, 1, np.where(swing, 7, 3)).astype(float)
    log = {"cycle": k, "deadline_ns": k * 1e6, "mode": mode, "est_theta": theta - 2 * math.pi, "est_x": 0 * k,
           "ref": 0 * k, "force_cmd": 0 * k, "sync_to_command_us": np.full(n, 30.0), "lateness_us": np.full(n, 5.0)}
    truth = {"sync_cycle": k % 65536, "sync_t": k / RATE, "sync_x": np.stack([0 * k, theta, 0 * k, w], axis=1),
             "release_t": np.array(0.5)}
    return exp, truth, log


def test_a_swing_up_is_drawn_whole_with_its_energy_and_the_estimate_on_the_truth():
    exp, truth, log = _swing_run()
    fig = run_figure(exp, RunResult("tuned", verdict="balanced"), truth, log, RATE)
    try:
        theta_ax, x_ax, _, energy_ax, _ = fig.axes
        lines = {line.get_label(): line for line in theta_ax.lines}
        t_truth = np.asarray(lines["theta (rig's truth)"].get_xdata())
        assert t_truth[0] < -5.4  # from before the swing began (5.5 s before the catch)
        rig = np.asarray(lines["theta (rig's truth)"].get_ydata())
        assert abs(rig[-1]) < 1e-9 and abs(rig[0] + math.pi) < 1e-9  # ends upright: counted from there
        est = np.asarray(lines["theta (the loop's estimate)"].get_ydata())
        assert np.max(np.abs(est - rig)) < 0.05  # a turn apart in the telemetry, drawn on the truth
        levels = {round(float(line.get_ydata()[0]), 3) for line in x_ax.lines  # the horizontal lines
                  if len(line.get_ydata()) == 2 and line.get_ydata()[0] == line.get_ydata()[1]}
        assert {-0.5, -0.42, 0.42, 0.5} <= levels  # the rail and the soft limit
        energy = {line.get_label(): line for line in energy_ax.lines}
        e = np.asarray(energy["pendulum energy E (rig's truth)"].get_ydata())
        assert e[0] == pytest.approx(-2 * 0.095 * 9.81 * 0.402, rel=1e-3)  # hanging at rest: 2 m g l below
        assert "the swing's target" in energy
        assert energy_ax.get_ylabel() == "E [J]"
    finally:
        plt.close(fig)
