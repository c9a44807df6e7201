"""The demo's figures (`rtctl.demo.run_figure`) on a synthetic run: a FAULT with its reason,
the impulse and the square wave's start labelled, the loop's estimate over the rig's truth."""

from __future__ import annotations

import matplotlib.pyplot as plt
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
