"""``rtctl plot`` on run directories: a real run of the daemon with a fault, a reset and two
re-armings; a rotated run; a run long enough to be decimated. Everything is judged from
the figure's own artists (lines, patches, texts), never from its pixels.

The real run is the daemon in this process against the minimal responder on python-can's
``virtual`` bus (as tests/test_daemon_signal_modes.py runs it), commanded through its own
request handler from a thread: arm, start (caught), e-stop (FAULT), reset, arm, stop, arm,
start, SIGTERM. Its loop is paced slowly with wide limits; nothing asserted depends on
how fast the machine ran it, only on the order of the rows and the events.
"""

from __future__ import annotations

import asyncio
import os
import signal
import threading
import time
import tracemalloc
import uuid
from pathlib import Path

import can
import matplotlib.pyplot as plt
import numpy as np
import pytest

import plants
from rtctl.cli import main
from rtctl.config import config_from_mapping
from rtctl.plot import log_figure
from rtctl.plot_decimate import BINS, decimate
from rtctl.plot_layout import scan
from rtctl.responder import MinimalResponder
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.daemon_signals import StopSignals
from rtctl.runtime.link import CanLink
from rtctl.runtime.modes import Mode
from rtctl.runtime.telemetry import STEM, TelemetryRing, TelemetryWriter, columns_for, load, load_meta, segment_stems

PLANT = plants.get("cartpole")
COLUMNS = columns_for(PLANT.state_names, PLANT.n2)


def _operate(daemon: Daemon, problems: list[str]) -> None:
    """The operator: arm, start, e-stop, reset, arm, stop, arm, start, then SIGTERM."""
    def cmd(name: str) -> None:
        reply = asyncio.run(daemon.handle_request({"cmd": name}))
        assert reply["ok"], (name, reply)

    deadline = time.monotonic() + 60.0

    def until(condition, what: str) -> None:
        while not condition():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            time.sleep(0.005)

    def cycles(n: int) -> None:
        start = daemon.loop.k
        until(lambda: daemon.loop.k >= start + n, f"{n} cycles")

    try:
        until(lambda: any(e["text"].startswith("ready:") for e in daemon.events), "ready")
        cmd("arm"), cycles(30), cmd("start")
        until(lambda: daemon.loop.mode == Mode.RUNNING, "the catch")
        cycles(60), cmd("estop")
        until(lambda: daemon.loop.mode == Mode.FAULT, "FAULT")
        cmd("reset"), cmd("arm"), cycles(40), cmd("stop")
        until(lambda: daemon.loop.mode == Mode.STOPPED, "STOPPED")
        cmd("arm"), cycles(20), cmd("start")
        until(lambda: daemon.loop.mode == Mode.RUNNING, "the second catch")
        cycles(50)
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        problems.append(f"{type(exc).__name__}: {exc}")
    finally:
        os.kill(os.getpid(), signal.SIGTERM)


@pytest.fixture(scope="module")
def rearmed_run(tmp_path_factory) -> Path:
    """A real run directory with three armings, a FAULT between the first two."""
    tmp = tmp_path_factory.mktemp("rearmed")
    channel = f"test-{uuid.uuid4().hex}"
    responder = MinimalResponder(can.Bus(interface="virtual", channel=channel))
    responder.pend_counts = 3  # a few counts off upright: caught at once
    serving = responder.start_thread()
    cfg = config_from_mapping({
        "transport": {"interface": "virtual", "channel": channel}, "controller": {"gains": "tuned"},
        "loop": {"rate_hz": 200.0, "max_missed_sensors": 1000, "overrun_bucket_capacity": 1e6},
        "safety": {"catch_timeout_s": 120.0},
        "telemetry": {"path": str(tmp / "runs"), "ring_rows": 4096},
        "daemon": {"socket": str(tmp / "ctl" / "rtctl.sock")}})
    signals = StopSignals().install()
    try:
        daemon = Daemon(cfg, signals=signals, say=lambda text: None,
                        link_factory=lambda transport, node: CanLink(
                            transport, node, bus=can.Bus(interface="virtual", channel=channel)))
        problems: list[str] = []
        operator = threading.Thread(target=_operate, args=(daemon, problems), name="operator")
        operator.start()
        summary = daemon.serve(duration_s=120.0)
        operator.join(10.0)
    finally:
        signals.restore()
        responder.stop()
        serving.join(2.0)
        responder.bus.shutdown()
    assert not problems, problems
    return Path(summary["run_dir"]).parent / "latest"


def _data_lines(fig):
    """Every trace drawn over time (not the limit lines, not the vertical marks)."""
    return [line for ax in fig.axes for line in ax.lines if len(line.get_xdata()) > 2]


def _texts(fig) -> list[str]:
    return [t.get_text() for ax in fig.axes for t in ax.texts]


def _line(fig, label: str):
    found = [line for ax in fig.axes for line in ax.lines if line.get_label() == label]
    assert found, f"no line {label!r}"
    return found[0]


def _bands(fig) -> list[tuple[float, float, str]]:
    ax = fig.axes[0]
    return [(p.get_x(), p.get_x() + p.get_width(), p.get_gid()[5:]) for p in ax.patches
            if (p.get_gid() or "").startswith("mode:")]


def test_a_rearmed_run_is_drawn_forwards_with_its_fault_modes_and_clamp(rearmed_run):
    log = load(rearmed_run)
    # the run as the loop wrote it: the cycle runs on across the armings; the deadline clock
    # restarts exactly where the sidecar says a clock started (where the loop left cycling
    # between two commands; a loaded loop thread can take e-stop, reset and arm, or stop
    # and arm, at one cycle boundary: no restart then, and only the events say so)
    assert np.all(np.diff(log["cycle"]) == 1)
    restarts = log["cycle"][1:][np.diff(log["deadline_ns"]) <= 0].astype(int).tolist()
    starts = [int(s["cycle"]) for s in load_meta(rearmed_run)["clock_starts"]]
    assert starts[0] == int(log["cycle"][0]) and restarts == starts[1:]
    assert [e["text"] for e in load_meta(rearmed_run)["events"]].count("armed") == 3
    fig = log_figure(str(rearmed_run))
    try:
        for line in _data_lines(fig):  # the time axis never goes backwards
            x = np.asarray(line.get_xdata(), dtype=float)
            assert np.all(np.diff(x[np.isfinite(x)]) >= 0), line.get_label()
        force = _line(fig, "commanded force F")
        x = np.asarray(force.get_xdata(), dtype=float)
        assert int(np.sum(np.isnan(x))) == 2  # three parts, the line broken between them
        rows_x = x[np.isfinite(x)]
        assert len(rows_x) == len(log["cycle"])  # short: every row drawn
        # the FAULT (an operator's e-stop while idle between cycles: no FAULT row) with its reason
        faults = [t for t in _texts(fig) if t.startswith("FAULT")]
        assert len(faults) == 1 and "e-stop from the operator" in faults[0].replace("\n", " ")
        texts = " ".join(_texts(fig))
        for event in ("armed", "reset", "stopped", "caught at cycle", "SIGTERM"):
            assert event in texts, event
        # the bands: every row inside a band of its own mode, and the idle modes in the gaps
        bands = _bands(fig)
        for xi, mode in zip(rows_x, log["mode"]):
            covering = {m for lo, hi, m in bands if lo <= xi < hi}
            assert covering == {Mode(int(mode)).name}, (xi, covering)
        between = {m for lo, hi, m in bands if lo >= rows_x[0] and not np.any((rows_x >= lo) & (rows_x < hi))}
        assert {"FAULT", "IDLE", "STOPPED"} <= between
        assert {p.get_label() for p in fig.legends[0].get_patches()} >= {m.name for m in Mode}
        # the clamp and the soft limit as the daemon's sidecar gives them, the rail as the plant declares it
        meta = load_meta(rearmed_run)
        limit = float(meta["input_limit"])
        clamp = [line.get_ydata()[0] for line in fig.axes[2].lines if (line.get_gid() or "").startswith("limit:")]
        assert sorted(clamp) == [-limit, limit]
        rail, soft = PLANT.state_limits["x"], float(meta["travel_soft_limit"])
        lines = [line.get_ydata()[0] for line in fig.axes[0].lines if (line.get_gid() or "").startswith("limit:")]
        assert sorted(lines) == [-rail, -soft, soft, rail]
        assert "cartpole, backstepping controller at 200 Hz" in fig._suptitle.get_text()
        assert "3 armings" in fig._suptitle.get_text()
    finally:
        plt.close(fig)


def test_the_cli_plots_the_latest_link(rearmed_run, tmp_path):
    out = tmp_path / "run.png"
    assert main(["plot", str(rearmed_run), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _synthetic_rows(total: int, first_cycle: int = 0) -> np.ndarray:
    """Rows of a balancing run: x a slow sine, a one-cycle force spike at row total // 3 + 7,
    a SENSOR missing every 1000th cycle, one overrun."""
    col = {c: i for i, c in enumerate(COLUMNS)}
    k = np.arange(total, dtype=np.float64)
    table = np.zeros((total, len(COLUMNS)))
    table[:, col["cycle"]] = first_cycle + k
    table[:, col["deadline_ns"]] = k * 1e6
    table[:, col["lateness_us"]] = 15.0
    table[:, col["est_x"]] = 0.05 * np.sin(k / 5000.0)
    table[:, col["est_theta"]] = 0.01 * np.cos(k / 3000.0)
    table[:, col["force_cmd"]] = 0.2 * np.sin(k / 700.0)
    table[total // 3 + 7, col["force_cmd"]] = 5.5
    table[:, col["mode"]] = int(Mode.RUNNING)
    table[:, col["sensor_ok"]] = (k % 1000 != 0).astype(float)
    table[total // 2, col["overrun"]] = 1.0
    return table


def _written_run(directory: Path, rows: np.ndarray, *, events: list[dict], meta: dict | None = None,
                 rotate_bytes: int | None = None) -> Path:
    """``rows`` written as a run by the daemon's writer (rotated at ``rotate_bytes``)."""
    directory.mkdir(parents=True, exist_ok=True)
    ring = TelemetryRing(COLUMNS, len(rows) + 16)
    writer = TelemetryWriter(ring, directory / STEM, flush_s=0.005,
                             meta={"plant": "cartpole", "rate_hz": 1000.0, "controller": "backstepping", **(meta or {})},
                             **({} if rotate_bytes is None else {"rotate_bytes": rotate_bytes}))
    writer.start()
    for values in rows:
        ring.row()[:] = values
        ring.commit()
    writer.stop({"events": events, "fault": None, "faults": []})
    assert writer.error is None
    return directory


def _rotated_run(directory: Path, total: int, segment_rows: int) -> Path:
    """A run of ``total`` rows written by the daemon's writer, rotated every ``segment_rows``."""
    return _written_run(directory, _synthetic_rows(total),
                        events=[{"cycle": 0, "text": "armed"}, {"cycle": total, "text": "stopped"}],
                        rotate_bytes=segment_rows * 8 * len(COLUMNS))


def test_a_rotated_run_plots_as_one_and_decimation_keeps_the_spike(tmp_path):
    total = 30_000  # more than 4 * BINS rows: decimated
    run = _rotated_run(tmp_path / "run", total, segment_rows=7_000)
    assert len(segment_stems(run)) == 5
    fig = log_figure(str(run))
    try:
        force = _line(fig, "commanded force F")
        x, y = np.asarray(force.get_xdata(), float), np.asarray(force.get_ydata(), float)
        assert len(x) <= 2 * BINS
        assert np.nanmax(y) == 5.5  # the one-cycle spike survives
        assert x[np.isfinite(y)][0] < 0.05 and x[np.isfinite(y)][-1] > total / 1000.0 - 0.05  # every segment
        assert np.all(np.diff(x) >= 0)
        assert not np.isnan(y[x < total / 1000.0]).any()  # one part: no break at the segment boundaries
        counts = [line for ax in fig.axes for line in ax.lines if line.get_gid() == "count:missing_sensors"]
        assert counts and np.nanmax(counts[0].get_ydata()) == total // 1000  # carried across segments
        overruns = [line for ax in fig.axes for line in ax.lines if line.get_gid() == "count:overruns"]
        assert np.nanmax(overruns[0].get_ydata()) == 1
    finally:
        plt.close(fig)
    one = log_figure(str(segment_stems(run)[1]) + ".npz")  # one segment alone
    try:
        force = _line(one, "commanded force F")
        assert np.nanmax(force.get_ydata()) == 5.5  # row 10007 is in segment 1 (rows 7000-13999)
        assert "7000 cycles in 1 arming" in one._suptitle.get_text()
    finally:
        plt.close(one)


def test_decimation_reads_a_segment_at_a_time(tmp_path):
    total, segment_rows = 60_000, 6_000
    run = _rotated_run(tmp_path / "run", total, segment_rows)
    stems = segment_stems(run)
    layout = scan(stems, {"rate_hz": 1000.0})
    columns = ["est_x", "est_theta", "force_cmd", "lateness_us", "missing_sensors", "overruns"]
    tracemalloc.start()
    try:
        traces = decimate(stems, layout, columns)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    whole = total * 8 * (len(columns) + 1)  # what loading these columns of the run would hold
    assert peak < 5 * segment_rows * 8 + 64 * BINS * 8  # a few columns of one segment, and the bins
    assert peak < whole / 4
    assert np.nanmax(traces["force_cmd"].y) == 5.5


def test_limits_from_the_sidecar_when_the_daemon_gives_them(tmp_path):
    run = _rotated_run(tmp_path / "run", 3_000, segment_rows=3_000)
    import json

    for sidecar in run.glob("*.json"):
        meta = json.loads(sidecar.read_text())
        meta.update(input_limit=4.5, travel_soft_limit=0.42, angle_window_rad=0.6)
        sidecar.write_text(json.dumps(meta))
    fig = log_figure(str(run))
    try:
        def limits(ax):
            return sorted(round(float(line.get_ydata()[0]), 6) for line in ax.lines
                          if (line.get_gid() or "").startswith("limit:"))
        assert limits(fig.axes[2]) == [-4.5, 4.5]
        assert limits(fig.axes[0]) == [-0.5, -0.42, 0.42, 0.5]  # the rail and the soft limit
        assert limits(fig.axes[1]) == [-0.6, 0.6]
    finally:
        plt.close(fig)


def test_a_restarted_deadline_clock_starts_a_new_part_drawn_after_the_first(tmp_path):
    # the rows of two armings whose deadline clock restarts at row 1200, as when the loop left
    # cycling between them (the rearmed run shows it only when its commands were taken apart)
    rows = _synthetic_rows(2_000)
    col = {c: i for i, c in enumerate(COLUMNS)}
    rows[1200:, col["deadline_ns"]] -= rows[1200, col["deadline_ns"]]
    assert np.sum(np.diff(rows[:, col["deadline_ns"]]) <= 0) == 1
    run = _written_run(tmp_path / "run", rows, events=[{"cycle": 0, "text": "armed"}])
    fig = log_figure(str(run))
    try:
        x = np.asarray(_line(fig, "commanded force F").get_xdata(), dtype=float)
        assert int(np.sum(np.isnan(x))) == 1  # two parts, the line broken once between them
        assert np.all(np.diff(x[np.isfinite(x)]) > 0)  # the second part after the first
        assert "2 armings" in fig._suptitle.get_text()
    finally:
        plt.close(fig)


def test_a_law_force_far_beyond_the_clamp_leaves_the_commanded_force_readable(tmp_path):
    rows = _synthetic_rows(3_000)
    col = {c: i for i, c in enumerate(COLUMNS)}
    rows[:, col["force_raw"]] = rows[:, col["force_cmd"]]
    rows[1500, col["force_raw"]] = -662.0  # a catch with a large rate estimate, before the clamp
    run = _written_run(tmp_path / "run", rows, events=[{"cycle": 0, "text": "armed"}], meta={"input_limit": 6.0})
    fig = log_figure(str(run))
    try:
        force = fig.axes[2]
        assert force.get_ylim() == (-12.0, 12.0)
        notes = [t.get_text() for t in force.texts if t.get_gid() == "note:raw-off-axis"]
        assert notes == ["the law's force before the clamp reaches 662 N (off the axis)"]
    finally:
        plt.close(fig)
    calm = log_figure(str(_rotated_run(tmp_path / "calm", 3_000, segment_rows=3_000)))
    try:
        assert not [t for t in calm.axes[2].texts if t.get_gid() == "note:raw-off-axis"]
    finally:
        plt.close(calm)
