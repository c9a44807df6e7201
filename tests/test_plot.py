"""``rtctl plot``: a synthetic telemetry log (the format of rtctl/runtime/telemetry.py, sidecar written here).

Runs of the daemon itself (re-armed, rotated, decimated) are in tests/test_plot_run.py."""

import json

import numpy as np
import pytest

import plants
from rtctl.cli import main
from rtctl.runtime.modes import Mode
from rtctl.plot import log_figure
from rtctl.runtime.telemetry import columns_for, export

RATE_HZ = 1000.0
FAULT_ROW = 1500


def write_log(tmp_path, *, fault=True, sidecar_fault=True, events=True, rows=2000):
    """A cart-pole run of ``rows`` cycles starting at cycle 100; FAULT from FAULT_ROW on."""
    plant = plants.get("cartpole")
    columns = columns_for(plant.state_names, plant.n2)
    table = np.zeros((rows, len(columns)))
    col = {c: i for i, c in enumerate(columns)}
    k = np.arange(rows)
    t = k / RATE_HZ
    table[:, col["cycle"]] = 100 + k
    table[:, col["deadline_ns"]] = 5e12 + k * 1e6  # monotonic clock: far from zero
    table[:, col["lateness_us"]] = 20 + 5 * np.sin(k)
    table[:, col["est_x"]] = 0.05 * np.tanh(t)
    table[:, col["est_theta"]] = 0.1 * np.exp(-3 * t)
    table[:, col["ref"]] = np.where(t > 0.5, 0.05, 0.0)
    table[:, col["force_cmd"]] = np.clip(3 * np.exp(-2 * t), -6, 6)
    table[:, col["force_raw"]] = 4 * np.exp(-2 * t)
    table[:, col["mode"]] = int(Mode.RUNNING)
    if fault:
        table[FAULT_ROW:, col["mode"]] = int(Mode.FAULT)
        table[FAULT_ROW:, col["force_cmd"]] = 0.0
    stem = tmp_path / "run"
    table.astype("<f8").tofile(stem.with_suffix(".f64"))
    meta = {"columns": list(columns), "plant": "cartpole", "rate_hz": RATE_HZ}
    if sidecar_fault:
        meta["fault"] = {"reason": "theta outside the soft limit 0.35 rad", "cycle": 100 + FAULT_ROW} if fault else None
    if events:
        meta["events"] = [{"cycle": 400, "text": "caught: RUNNING"}, {"cycle": 700, "text": "setpoint x=0.05"}]
    stem.with_suffix(".json").write_text(json.dumps(meta))
    export(stem)
    return stem


def texts(fig):
    return [t.get_text() for ax in fig.axes for t in ax.texts]


def test_every_axis_has_its_unit_and_time_starts_at_zero(tmp_path):
    fig = log_figure(str(write_log(tmp_path).with_suffix(".npz")))
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == ["x [m]", "theta [rad]", "F [N]", "[us]", "count"]  # the counts on the timing panel's twin
    assert "cycling time [s]" in fig.axes[-2].get_xlabel()
    x_line = [line for line in fig.axes[0].lines if line.get_label() == "x (estimate) [m]"][0]
    assert x_line.get_xdata()[0] == 0.0 and x_line.get_xdata()[-1] == pytest.approx(1.999)


def test_reference_is_drawn_under_x(tmp_path):
    fig = log_figure(str(write_log(tmp_path).with_suffix(".npz")))
    by_label = {line.get_label(): line for line in fig.axes[0].lines}
    ref, x = by_label["reference [m]"], by_label["x (estimate) [m]"]
    assert ref.get_zorder() < x.get_zorder()
    assert np.max(ref.get_ydata()) == pytest.approx(0.05)


def test_fault_is_marked_with_its_reason_where_the_mode_turns_fault(tmp_path):
    fig = log_figure(str(write_log(tmp_path).with_suffix(".npz")))
    t_fault = FAULT_ROW / RATE_HZ
    for ax in fig.axes[:-1]:  # a red vertical line through every panel at the FAULT (not the counts twin)
        assert any(line.get_color() == "tab:red" and list(line.get_xdata()) == [t_fault, t_fault]
                   for line in ax.lines)
    label = [t for t in texts(fig) if t.startswith("FAULT")]
    assert label and "theta outside the soft limit 0.35 rad" in label[0].replace("\n", " ")
    assert any("setpoint x=0.05" in t for t in texts(fig))  # the sidecar's events


def test_fault_without_a_reason_in_the_sidecar_says_fault(tmp_path):
    stem = write_log(tmp_path, sidecar_fault=False, events=False)
    fig = log_figure(str(stem.with_suffix(".f64")))  # an unfinished run: the raw stream
    assert [t for t in texts(fig) if t.startswith("FAULT")] == [f"FAULT (cycle {100 + FAULT_ROW}, "
                                                                 f"{FAULT_ROW / RATE_HZ:.3f} s)"]


def test_no_fault_no_mark(tmp_path):
    stem = write_log(tmp_path, fault=False)
    fig = log_figure(str(stem.with_suffix(".npz")))
    assert not [t for t in texts(fig) if t.startswith("FAULT")]


def test_cli_writes_the_png(tmp_path, capsys):
    stem = write_log(tmp_path)
    out = tmp_path / "run.png"
    assert main(["plot", str(stem.with_suffix(".npz")), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("out,needle", [
    ("{tmp}/no-such-dir/run.png", "does not exist"),
    ("{tmp}", "is a directory"),
    ("{tmp}/run.txt", "image file name"),
])
def test_bad_output_is_refused_before_reading_the_log(tmp_path, capsys, out, needle):
    # the log does not exist either: the output is checked first
    assert main(["plot", str(tmp_path / "missing.npz"), "--out", out.format(tmp=tmp_path)]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1 and "Traceback" not in err


def test_missing_log_is_one_line(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "no telemetry" in err and err.count("\n") == 1
