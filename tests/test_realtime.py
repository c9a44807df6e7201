"""apply_realtime and restore_scheduler: a measurement inside a long-lived process (rtctl
profile from the CLI entry point, or in a test run) leaves the process as it found it."""

import os

import pytest

from rtctl.config import RealtimeSection
from rtctl.runtime.realtime import PR_GET_TIMERSLACK, _libc, apply_realtime, restore_scheduler


def _state():
    return (os.sched_getaffinity(0), _libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0), os.sched_getscheduler(0))


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="pinning needs a second CPU to show")
def test_restore_undoes_the_affinity_the_timer_slack_and_the_scheduling_class():
    from rtctl.placement import realtime_holders, realtime_tasks

    tasks = realtime_tasks()
    free = [cpu for cpu in sorted(os.sched_getaffinity(0)) if not realtime_holders(cpu, 10, tasks)]
    if not free:  # apply_realtime would refuse every CPU, rightly (CpuTaken): nothing to restore
        pytest.skip(f"every CPU is held at FIFO 10 or above by another process: {tasks[:3]}")
    before = _state()
    report = apply_realtime(RealtimeSection(cpu_affinity=(free[0],), timer_slack_ns=1, sched_fifo_priority=10,
                                            mlockall=False, cpu_dma_latency_us=-1))
    try:
        assert os.sched_getaffinity(0) == {free[0]}
        if "sched_fifo_priority" in report.granted:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
            # Linux gives real-time tasks no timer slack at all, whatever was asked
            assert _libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) in (0, 1)
        else:
            assert _libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0) == 1
    finally:
        restore_scheduler()
    assert _state() == before


def test_restore_without_apply_changes_nothing_it_did_not_set():
    before = _state()
    restore_scheduler()
    assert _state() == before


def test_the_spin_wait_calls_its_hook_once_when_the_spinning_starts():
    from rtctl.runtime.realtime import monotonic_ns, spin_until_ns

    calls = []
    start = monotonic_ns()
    deadline = start + 3_000_000
    spin_until_ns(deadline, 1_000_000, lambda: calls.append(monotonic_ns()))
    returned = monotonic_ns()
    # once, after the sleep (not at once) and before the return, which is at the deadline or
    # later; whether the hook ran before the deadline is the machine's business (a stall of
    # more than 2 ms here made it run after, in a CI run)
    assert len(calls) == 1 and start + 1_000_000 < calls[0] <= returned and deadline <= returned
    spin_until_ns(monotonic_ns() - 1, 1_000_000, lambda: calls.append(0))  # already late: still once, no wait
    assert len(calls) == 2
