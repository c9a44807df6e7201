"""The scope's follower on runs being written by the daemon's own telemetry writer: every row
and every event, in order, across rotations and a restart; the decimation; the config keys."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from rtctl.runtime.telemetry import STEM, TelemetryRing, TelemetryWriter, columns_for, new_run_dir, segment_stems
from rtctl.scope.follower import Event, RunEnded, RunFollower, RunStarted, Rows
from rtctl.scope.offcpu import ScopeConfigError, cpus_from_config, run_from_config
from rtctl.scope.samples import Decimator, RunView

STATES = ("x", "theta", "x_dot", "theta_dot")
COLUMNS = columns_for(STATES, 1)
META = {"plant": "cartpole", "rate_hz": 1000.0, "controller": "backstepping", "input_limit": 6.0}


def _fill(ring: TelemetryRing, k: int) -> np.ndarray:
    row = ring.row()
    row[:] = np.arange(len(COLUMNS)) + k * 0.001  # a value per column, distinct per cycle
    row[ring.index["cycle"]] = k
    row[ring.index["mode"]] = 3.0
    ring.commit()
    return row.copy()


def _writer(run: Path, rotate_rows: int = 0) -> TelemetryWriter:
    ring = TelemetryRing(COLUMNS, 8192)
    writer = TelemetryWriter(ring, run / STEM, flush_s=0.005, meta=META, rotate_bytes=rotate_rows * 8 * len(COLUMNS))
    writer.start()
    return writer


class Collector:
    """Everything a follower gave, by kind, in order."""

    def __init__(self, follower: RunFollower) -> None:
        self.follower = follower
        self.updates: list = []

    def poll(self) -> None:
        self.updates.extend(self.follower.poll())

    def rows(self, run: Path | None = None) -> np.ndarray:
        out, current = [], None
        for u in self.updates:
            if isinstance(u, RunStarted):
                current = u.run
            elif isinstance(u, Rows) and (run is None or current == run):
                out.append(u.data)
        return np.concatenate(out) if out else np.empty((0, len(COLUMNS)))

    def events(self) -> list[dict]:
        return [u.record for u in self.updates if isinstance(u, Event)]

    def poll_until(self, done, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.poll()
            if done():
                return
            time.sleep(0.005)
        raise AssertionError(f"not done within {timeout_s} s: {[type(u).__name__ for u in self.updates][-10:]}")


def _event(cycle: int, kind: str = "note", **fields) -> dict:
    return {"t_unix": 1.7e9 + cycle * 1e-3, "cycle": cycle, "kind": kind, "text": f"{kind} at {cycle}", **fields}


def test_every_row_and_event_in_order_across_rotations_and_a_restart(tmp_path):
    root = tmp_path / "runs"
    collect = Collector(RunFollower(root / "latest"))
    collect.poll()
    assert collect.updates == []  # no run yet: waiting, nothing made up

    run1 = new_run_dir(root)
    writer = _writer(run1, rotate_rows=700)  # rotates several times, the first one a rename
    written, events = [], []
    log = open(run1 / "events.jsonl", "wb")
    k = 0
    for chunk in range(40):
        for _ in range(97):
            written.append(_fill(writer.ring, k))
            k += 1
        if chunk % 5 == 0:  # an event, written in two parts: the follower takes whole lines only
            kind = ("mode", {"from": "ARMED", "to": "RUNNING"}) if chunk == 5 else ("note", {})
            events.append(_event(k, kind[0], **kind[1]))
            line = json.dumps(events[-1]).encode() + b"\n"
            log.write(line[:10]); log.flush()
            collect.poll()
            log.write(line[10:]); log.flush()
        collect.poll()
        time.sleep(0.003)
    events.append(_event(k, "fault", reason="theta outside the window"))
    log.write(json.dumps(events[-1]).encode() + b"\n"); log.flush()
    writer.stop({"fault": {"reason": "theta outside the window", "cycle": k}})
    (run1 / "summary.json").write_text("{}")
    assert len(segment_stems(run1)) >= 5
    collect.poll_until(lambda: any(isinstance(u, RunEnded) for u in collect.updates))
    got = collect.rows(run1)
    assert got.shape == (len(written), len(COLUMNS))
    assert np.array_equal(got, np.array(written))  # every row, once, in cycle order, as written
    assert collect.events() == events
    ended = [u for u in collect.updates if isinstance(u, RunEnded)][0]
    assert ended.fault == {"reason": "theta outside the window", "cycle": k}
    assert isinstance(collect.updates[-1], RunEnded)  # after its last row

    # the daemon restarts: latest points at a new run, followed from its first row
    run2 = new_run_dir(root)
    writer2 = _writer(run2)
    second = [_fill(writer2.ring, i) for i in range(250)]
    (run2 / "events.jsonl").write_bytes(json.dumps(_event(3)).encode() + b"\n")
    collect.poll_until(lambda: len(collect.rows(run2)) == 250)
    writer2.stop()
    starts = [u.run for u in collect.updates if isinstance(u, RunStarted)]
    assert starts == [run1.resolve(), run2.resolve()]
    assert np.array_equal(collect.rows(run2), np.array(second))
    assert collect.events()[-1] == _event(3)


def test_a_half_written_row_waits_for_the_rest(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "telemetry.json").write_text(json.dumps({"columns": list(COLUMNS), **META}))
    rows = np.arange(3 * len(COLUMNS), dtype="<f8").reshape(3, -1)
    raw = rows.tobytes()
    with open(run / "telemetry.f64", "wb") as f:
        f.write(raw[:len(raw) - 13]); f.flush()
        follower = RunFollower(run)
        first = [u for u in follower.poll() if isinstance(u, Rows)]
        assert sum(len(u.data) for u in first) == 2
        f.write(raw[len(raw) - 13:]); f.flush()
    rest = [u for u in follower.poll() if isinstance(u, Rows)]
    assert np.array_equal(np.concatenate([u.data for u in first + rest]), rows)


def test_attaching_to_a_long_run_starts_its_last_rows_and_skips_bad_event_lines(tmp_path):
    run = new_run_dir(tmp_path / "runs")
    writer = _writer(run, rotate_rows=300)
    written = [_fill(writer.ring, k) for k in range(1000)]
    writer.stop()
    (run / "events.jsonl").write_bytes(b'{"cycle": 1, "kind": "note", "text": "a"}\nnot json\n[1, 2]\n'
                                       b'{"cycle": 2, "kind": "note", "text": "b"}\n')
    follower = RunFollower(tmp_path / "runs", backfill_rows=450)  # the root: its latest run
    updates = follower.poll()
    rows = np.concatenate([u.data for u in updates if isinstance(u, Rows)])
    assert np.array_equal(rows, np.array(written[-450:]))  # across the segments it spans
    assert [u.record["text"] for u in updates if isinstance(u, Event)] == ["a", "b"]
    assert follower.malformed_events == 2


def _view() -> RunView:
    return RunView.from_meta(Path("run"), {"columns": list(COLUMNS), **META, "units": {"est_x": "m"}})


def test_decimation_keeps_every_tenth_cycle_and_what_the_others_hide():
    view = _view()
    assert (view.actuated, view.unactuated) == ("x", "theta")
    index = {c: i for i, c in enumerate(COLUMNS)}
    data = np.zeros((35, len(COLUMNS)))
    data[:, index["cycle"]] = np.arange(5, 40)
    data[:, index["est_x"]] = np.arange(5, 40) * 0.01
    data[:, index["lateness_us"]] = 3.0
    data[:, index["sensor_ok"]] = 1.0
    data[7, index["lateness_us"]] = 400.0   # cycle 12: between the samples of 10 and 20
    data[8, index["overrun"]] = 1.0         # cycle 13
    data[9, index["sensor_ok"]] = 0.0       # cycle 14
    data[:, index["mode"]] = 3.0
    data[28:, index["mode"]] = 5.0          # cycle 33: the trip, between two samples
    data[-1, index["overrun"]] = 1.0        # cycle 39, the run's last
    decimator = Decimator(view, list(COLUMNS), rate=100.0)
    fields = view.fields()
    first, second = decimator.feed(data[:12]), decimator.feed(data[12:])  # split mid-interval
    samples = np.concatenate([first, second, decimator.final(), decimator.final()])
    at = {f: i for i, f in enumerate(fields)}
    # the first row, every 10th cycle, the change of mode, and (the run ended) its last row
    assert list(samples[:, at["cycle"]]) == [5, 10, 20, 30, 33, 39]
    assert list(samples[:, at["mode"]]) == [3, 3, 3, 3, 5, 5]
    assert np.allclose(samples[:, at["x"]], [0.05, 0.10, 0.20, 0.30, 0.33, 0.39])
    assert np.allclose(samples[:, at["t"]], [0.005, 0.010, 0.020, 0.030, 0.033, 0.039])
    assert list(samples[:, at["lateness_max_us"]]) == [3.0, 3.0, 400.0, 3.0, 3.0, 3.0]
    assert list(samples[:, at["overruns"]]) == [0, 0, 1, 0, 0, 1]
    assert list(samples[:, at["missed_sensors"]]) == [0, 0, 1, 0, 0, 0]


def test_the_run_and_the_loop_cpus_come_from_the_rig_config(tmp_path):
    config = tmp_path / "lab" / "rig.toml"
    config.parent.mkdir()
    config.write_text('[telemetry]\npath = "logs"\n[realtime]\ncpu_affinity = [1]\n')
    assert run_from_config(config) == (tmp_path / "lab" / "logs" / "latest").resolve()
    assert cpus_from_config(config) == {1}
    config.write_text("[daemon]\n")
    assert run_from_config(config) == (tmp_path / "lab" / "telemetry" / "latest").resolve()
    assert cpus_from_config(config) == frozenset()
    config.write_text('[realtime]\ncpu_affinity = "one"\n')
    with pytest.raises(ScopeConfigError, match="rig.toml: realtime.cpu_affinity"):
        cpus_from_config(config)
    with pytest.raises(ScopeConfigError, match="not found"):
        run_from_config(tmp_path / "missing.toml")
    config.write_text("[telemetry\n")
    with pytest.raises(ScopeConfigError, match="not valid TOML"):
        run_from_config(config)
