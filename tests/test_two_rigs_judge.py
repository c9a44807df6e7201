"""The two-rig bench's verdict counts the time a loop ran by its deadline clock, not its rows."""

import numpy as np

from tests.two_rigs import running_seconds


def test_skipped_deadlines_count_as_time_run():
    k = np.arange(60_000.0)
    kept = np.ones(len(k), dtype=bool)
    kept[1000:2102] = False  # 1102 deadlines skipped after overruns: no rows for them
    log = {"deadline_ns": (k * 1e6)[kept], "mode": np.full(int(kept.sum()), 3.0)}
    assert running_seconds(log, log["mode"] == 3) == 60.0
    assert np.count_nonzero(kept) / 1000.0 < 59.0  # what counting rows said


def test_a_restarted_clock_falls_back_to_the_rows():
    deadlines = np.concatenate([np.arange(1000.0), np.arange(500.0)]) * 1e6  # two armings
    log = {"deadline_ns": deadlines, "mode": np.full(len(deadlines), 3.0)}
    assert running_seconds(log, log["mode"] == 3) == 1.5
