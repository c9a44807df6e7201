"""Seeing the other real-time tasks on the machine, placing the loop where none of them can
hold it, and refusing a CPU another process's real-time task holds (issue 33).

The tasks are real: a child process (``sleep``) put under SCHED_FIFO on a CPU in its
``preexec_fn``. Other work on the machine (another engineer's test, a running daemon) may
hold CPUs too, so each test judges a reading it took itself, never "the machine is quiet";
and the children sit at low priorities (at most 42), below the loops (80) and rigs (70) that
may be running beside the tests, which they must never refuse or delay.
"""

from __future__ import annotations

import gc
import os
import subprocess
import time
from contextlib import contextmanager
from typing import Iterator

import pytest

from rtctl.config import RealtimeSection
from rtctl.placement import (LOOP_PRIORITY, RealtimeTask, machine_plan, parse_cpu_list, realtime_holders,
                             realtime_tasks)
from rtctl.runtime.realtime import CpuTaken, apply_realtime, collect_as_ordinary, refuse_taken_cpus

CPUS = sorted(os.sched_getaffinity(0))


def _fifo_permitted() -> tuple[bool, str]:
    probe = subprocess.run(["chrt", "-f", "1", "true"], capture_output=True, text=True)
    return probe.returncode == 0, probe.stderr.strip() or "chrt -f refused"


def _need_fifo() -> None:
    ok, why = _fifo_permitted()
    if not ok:
        pytest.skip(f"SCHED_FIFO is not permitted here ({why})")


@contextmanager
def fifo_child(cpu: int, priority: int, policy: int = os.SCHED_FIFO) -> Iterator[subprocess.Popen]:
    """A sleeping child pinned to ``cpu`` under ``policy`` at ``priority``, there until the block ends."""
    _need_fifo()

    def place() -> None:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, policy, os.sched_param(priority))

    child = subprocess.Popen(["sleep", "60"], preexec_fn=place)
    try:
        deadline = time.monotonic() + 10
        while os.sched_getscheduler(child.pid) != policy:  # placed before exec; wait for the exec
            assert time.monotonic() < deadline, "the child never became real-time"
            time.sleep(0.01)
        yield child
    finally:
        child.kill()
        child.wait()


def mine(tasks: list[RealtimeTask], child: subprocess.Popen) -> list[RealtimeTask]:
    return [task for task in tasks if task.pid == child.pid]


# -- reading the tasks -------------------------------------------------------------------------
def test_a_fifo_child_is_read_with_its_pid_comm_priority_and_cpu():
    with fifo_child(CPUS[-1], 42) as child:
        found = mine(realtime_tasks(), child)
    assert found == [RealtimeTask(pid=child.pid, tid=child.pid, comm="sleep", policy="FIFO", priority=42,
                                  cpus=frozenset({CPUS[-1]}))]
    assert found[0].describe() == f"pid {child.pid} (sleep, FIFO 42)"


def test_a_round_robin_child_is_read_too():
    with fifo_child(CPUS[0], 5, os.SCHED_RR) as child:
        found = mine(realtime_tasks(), child)
    assert [(t.policy, t.priority) for t in found] == [("RR", 5)]


def test_the_child_is_left_out_when_its_pid_is_excluded():
    with fifo_child(CPUS[0], 30) as child:
        assert mine(realtime_tasks(), child)
        assert not mine(realtime_tasks(exclude_pid=child.pid), child)


def test_this_process_is_never_among_them_even_when_real_time():
    _need_fifo()
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(3))
    try:
        assert os.getpid() not in {task.pid for task in realtime_tasks()}
    finally:
        os.sched_setscheduler(0, *before)


def test_kernel_threads_are_skipped():
    """Every Linux has per-CPU migration/N threads at FIFO 99: present in /proc, not in the list."""
    kthreads = []
    for entry in os.listdir("/proc"):
        try:
            if entry.isdigit() and open(f"/proc/{entry}/comm").read().startswith("migration/"):
                kthreads.append(int(entry))
        except OSError:
            continue
    if not kthreads:
        pytest.skip("no migration/N kernel thread to be seen here")
    assert os.sched_getscheduler(kthreads[0]) == os.SCHED_FIFO  # they are real-time ...
    assert not {task.pid for task in realtime_tasks()} & set(kthreads)  # ... and left out


PRIO = 20  # the tests' "loop" priority: low, see above


def test_a_holder_is_a_task_allowed_on_the_cpu_at_the_priority_or_above():
    with fifo_child(CPUS[-1], PRIO) as child:
        tasks = realtime_tasks()
        held = lambda cpu, prio: bool(mine(realtime_holders(cpu, prio, tasks), child))  # noqa: E731
        assert held(CPUS[-1], PRIO) and held(CPUS[-1], PRIO - 10)  # equal priority holds: FIFO never preempts it
        assert not held(CPUS[-1], PRIO + 1)  # a loop above it preempts it
        if len(CPUS) > 1:
            assert not held(CPUS[0], 1)  # not allowed there


def test_a_rig_below_the_loop_on_its_cpu_is_no_holder():
    with fifo_child(CPUS[-1], PRIO - 10) as child:
        assert not mine(realtime_holders(CPUS[-1], PRIO), child)


def test_cpu_lists_in_the_kernels_format():
    assert parse_cpu_list("1") == {1}
    assert parse_cpu_list("0,2-3") == {0, 2, 3}
    assert parse_cpu_list("0-1\n") == {0, 1}
    for bad in ("", "a", "3-1", "1-", "-1"):
        with pytest.raises(ValueError):
            parse_cpu_list(bad)


# -- the plan ----------------------------------------------------------------------------------
def task(pid: int, cpus: set[int], priority: int = 80, comm: str = "python3") -> RealtimeTask:
    return RealtimeTask(pid=pid, tid=pid, comm=comm, policy="FIFO", priority=priority, cpus=frozenset(cpus))


two_cpus = pytest.mark.skipif(len(CPUS) < 2, reason="placement needs a second CPU to show")


def beside(plan) -> tuple[int, ...]:
    """Where the plan's HIL rig goes: on the loop's CPU under it when real-time (one CPU per
    rig), else on the others, which the scheduler shares."""
    return plan.loop_cpus if plan.realtime else tuple(cpu for cpu in plan.cpus if cpu not in plan.loop_cpus)


@two_cpus
def test_the_plan_avoids_a_cpu_a_real_fifo_child_holds():
    with fifo_child(CPUS[-1], PRIO) as child:
        tasks = realtime_tasks()
        plan = machine_plan(tasks=tasks, loop_priority=PRIO)
    if all(realtime_holders(cpu, PRIO, tasks) for cpu in CPUS):
        assert plan.refused  # other work holds the rest: nothing is free, and the plan says so
        return
    assert CPUS[-1] not in plan.loop_cpus and plan.rig_cpus == beside(plan)
    assert f"pid {child.pid} (sleep, FIFO {PRIO})" in plan.describe() and plan.refused is None
    assert plan.loop_sections()["realtime"].get("sched_fifo_priority", PRIO) == PRIO


@two_cpus
def test_on_a_quiet_machine_the_loop_takes_the_last_cpu():
    plan = machine_plan(tasks=[])
    assert plan.loop_cpus == (CPUS[-1],) and plan.rig_cpus == beside(plan)
    assert plan.refused is None


@two_cpus
def test_node_1_beside_node_0_takes_the_other_cpu_for_its_loop_and_rig():
    tasks = [task(100, {CPUS[-1]}, 80), task(101, {CPUS[-1]}, 70)]  # node 0: loop and rig on the last CPU
    plan = machine_plan(tasks=tasks)
    assert plan.loop_cpus == (CPUS[-2],) and plan.rig_cpus == beside(plan) and plan.refused is None
    assert "CPU %d is held by pid 100 (python3, FIFO 80)" % CPUS[-1] in plan.describe()


@two_cpus
def test_a_cpu_without_any_real_time_task_comes_before_one_with_a_task_below():
    """A rig below the loop's priority does not hold a CPU, but the loop would preempt it:
    a CPU without any real-time task comes first, and the one with it still before none."""
    tasks = [task(100, {CPUS[-1]}, 80), task(101, {CPUS[0]}, 70)]
    plan = machine_plan(tasks=tasks)
    assert plan.loop_cpus == ((CPUS[0],) if len(CPUS) == 2 else (CPUS[-2],)) and plan.refused is None


@two_cpus
def test_every_cpu_held_refuses_with_the_holders_named():
    tasks = [task(200 + cpu, {cpu}, 80 + cpu % 2) for cpu in CPUS]
    plan = machine_plan(tasks=tasks)
    assert plan.refused and all(f"pid {200 + cpu}" in plan.refused for cpu in CPUS)
    assert plan.describe().startswith("REFUSED: ")


@two_cpus
def test_a_task_allowed_everywhere_holds_every_cpu():
    plan = machine_plan(tasks=[task(300, set(CPUS), 90)])
    assert plan.refused and "pid 300" in plan.refused


@two_cpus
def test_the_loop_cpu_asked_for_is_taken_and_a_holder_there_is_named():
    plan = machine_plan(loop_cpu=CPUS[0], tasks=[task(400, {CPUS[0]})])
    assert plan.loop_cpus == (CPUS[0],) and plan.rig_cpus == beside(plan)
    assert "as asked" in plan.describe() and "pid 400" in plan.describe() and "CpuTaken" in plan.describe()
    with pytest.raises(ValueError):
        machine_plan(loop_cpu=max(CPUS) + 1, tasks=[])


@two_cpus
def test_the_plans_sections_and_rig_options_follow_its_choice():
    plan = machine_plan(tasks=[task(500, {CPUS[-1]})])
    sections = plan.loop_sections()
    if plan.realtime:
        assert sections["realtime"]["cpu_affinity"] == list(plan.loop_cpus) != [CPUS[-1]]
        assert sections["realtime"]["sched_fifo_priority"] == LOOP_PRIORITY and sections["loop"]["wake"] == "spin"
        assert plan.rig_args() == ("--cpu", ",".join(map(str, plan.rig_cpus)), "--fifo", "70")


# -- refusing a taken CPU ----------------------------------------------------------------------
def _now() -> tuple:
    return os.sched_getaffinity(0), os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def test_cpu_taken_names_the_pid_and_nothing_is_applied():
    with fifo_child(CPUS[-1], PRIO) as child:
        before = _now()
        with pytest.raises(CpuTaken) as caught:
            apply_realtime(RealtimeSection(cpu_affinity=(CPUS[-1],), sched_fifo_priority=PRIO,
                                           mlockall=True, timer_slack_ns=1, cpu_dma_latency_us=-1))
        assert _now() == before  # refused before any setting
    message = str(caught.value)
    if caught.value.holder.pid == child.pid:  # another process may hold it first: then that one is named
        assert f"pid {child.pid} (sleep, FIFO {PRIO})" in message and f"stop pid {child.pid}" in message
    assert f"CPU {CPUS[-1]}" in message and "choose another realtime.cpu_affinity" in message
    assert "\n" not in message


def test_a_lower_priority_task_on_the_cpu_is_not_refused():
    with fifo_child(CPUS[-1], PRIO - 10) as child:
        try:
            refuse_taken_cpus(RealtimeSection(cpu_affinity=(CPUS[-1],), sched_fifo_priority=PRIO))
        except CpuTaken as exc:  # another process's task may hold it; never the rig below
            assert exc.holder.pid != child.pid


def test_a_loop_that_claims_no_cpu_or_no_priority_is_never_refused():
    with fifo_child(CPUS[-1], 42):
        refuse_taken_cpus(RealtimeSection(cpu_affinity=(CPUS[-1],), sched_fifo_priority=0))
        refuse_taken_cpus(RealtimeSection(cpu_affinity=(), sched_fifo_priority=PRIO))


def test_the_collection_before_the_freeze_runs_at_sched_other_and_fifo_comes_back():
    """A full collection of the daemon's heap (50-95 ms) at SCHED_FIFO held the loop's CPU
    against a HIL rig at FIFO 70 there; seen from inside the collection itself."""
    _need_fifo()
    seen: list[int] = []

    def watch(phase: str, info: dict) -> None:
        if phase == "start":
            seen.append(os.sched_getscheduler(0))

    before = os.sched_getscheduler(0), os.sched_getparam(0)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(7))
    gc.callbacks.append(watch)
    try:
        collect_as_ordinary()
        after = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    finally:
        gc.callbacks.remove(watch)
        os.sched_setscheduler(0, *before)
    assert seen and all(policy == os.SCHED_OTHER for policy in seen)
    assert after == (os.SCHED_FIFO, 7)


def test_a_lower_loop_priority_puts_the_rig_below_it():
    plan = machine_plan(tasks=[], loop_priority=PRIO)
    assert plan.loop_priority == PRIO and plan.rig_priority == PRIO - 10
    assert machine_plan(tasks=[]).rig_priority == 70
