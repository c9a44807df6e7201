"""The stall verdict: which stall outlasted the driver's watchdog, and what can cause it."""

from __future__ import annotations

from rtctl.placement import RealtimeTask
from rtctl.runtime.stalls import StallRecord, stall_report, stall_text

SPINNER = RealtimeTask(pid=4242, tid=4242, comm="python3", policy="FIFO", priority=80, cpus=frozenset({1}))


def _holders_from(tasks):
    return lambda cpu, priority: [t for t in tasks if t.can_hold(cpu, priority)]


def test_a_loop_stall_longer_than_the_watchdog_names_the_real_time_task_on_its_cpu():
    record = StallRecord(loop_ns=190_000_000, loop_cycle=5120)
    text = stall_text(record, 60.0, [1], 80, holders=_holders_from([SPINNER]))
    assert text == ("the loop stalled 190 ms (cycle 5120), more than the 60 ms watchdog: another real-time task "
                    "ran on CPU 1, pid 4242 (python3, FIFO 80)")


def test_a_task_below_the_loop_s_priority_or_on_another_cpu_is_not_named():
    record = StallRecord(loop_ns=190_000_000, loop_cycle=7)
    lower = RealtimeTask(pid=7, tid=7, comm="hil", policy="FIFO", priority=70, cpus=frozenset({1}))
    elsewhere = RealtimeTask(pid=8, tid=8, comm="other", policy="FIFO", priority=90, cpus=frozenset({0}))
    text = stall_text(record, 60.0, [1], 80, holders=_holders_from([lower, elsewhere]))
    assert text.endswith("no other real-time task holds its CPU now (the machine stalled, or one that has exited)")


def test_an_unprivileged_loop_s_stall_says_so():
    text = stall_text(StallRecord(loop_ns=80_000_000, loop_cycle=3), 60.0, [0, 1], 0, holders=_holders_from([SPINNER]))
    assert "does not run SCHED_FIFO" in text


def test_a_sensor_gap_with_a_punctual_loop_blames_the_driver_or_its_link():
    record = StallRecord(loop_ns=2_000_000, loop_cycle=3, sensor_gap_ns=150_000_000, sensor_gap_cycle=900)
    text = stall_text(record, 60.0, [1], 80, holders=_holders_from([SPINNER]))
    assert text.startswith("no SENSOR came for 150 ms (cycle 900) while the loop cycled")
    assert "the driver or its link stalled" in text


def test_stalls_within_the_watchdog_are_figures_without_a_verdict():
    record = StallRecord(loop_ns=40_000_000, loop_cycle=3, sensor_gap_ns=55_000_000, sensor_gap_cycle=4)
    report = stall_report(record, 60.0, [1], 80, holders=_holders_from([SPINNER]))
    assert report == {"loop_ms": 40.0, "loop_cycle": 3, "sensor_gap_ms": 55.0, "sensor_gap_cycle": 4,
                      "watchdog_ms": 60.0, "text": None}
