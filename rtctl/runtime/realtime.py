"""Real-time settings of the loop process, and waiting for absolute deadlines.

Each setting is applied only when configured, and only if the OS permits it; a
refusal is a warning that names what was refused and what it costs, never an
error (a lab PC without RT privileges still runs, with more jitter). One thing is
an error: a CPU the loop would be pinned to at SCHED_FIFO that another process's
real-time task can hold at that priority or above (another rig's loop): the two
would stall each other for tens of milliseconds, so :class:`CpuTaken` is raised
before anything is applied (docs/several-rigs.md).

``cpu_dma_latency_us = 0`` keeps the CPU out of deep idle states while the
process lives (what cyclictest does by default); it costs power, and on this
machine it halves the median wake-up lateness.

Waiting: ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` through libc, so a
late wake-up never accumulates into the next period; or, for the lowest
jitter at the price of 20-50% of a core, sleep until ``spin_us`` before the
deadline and spin on the clock (MEASURED.md: 66/104/294 us median/p99/p99.9
lateness for plain sleep, 14/30/113 with SCHED_FIFO + pinning + mlockall +
gc off, 0.2/10/15 sleep-then-spin).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time
import sys
from dataclasses import dataclass, field
from typing import Any, Callable

from ..config import RealtimeSection
from ..placement import RealtimeTask, realtime_holders, realtime_tasks

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
MCL_CURRENT, MCL_FUTURE = 1, 2

_libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc.clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.POINTER(_Timespec)]
_deadline = _Timespec()
_deadline_ref = ctypes.byref(_deadline)


def monotonic_ns() -> int:
    """The clock the deadlines are on (CLOCK_MONOTONIC, as time.monotonic_ns)."""
    return time.monotonic_ns()


def sleep_until_ns(deadline_ns: int) -> None:
    """Sleep until CLOCK_MONOTONIC reaches ``deadline_ns`` (absolute; EINTR retried)."""
    _deadline.tv_sec, _deadline.tv_nsec = divmod(deadline_ns, 1_000_000_000)
    while _libc.clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, _deadline_ref, None) == 4:  # EINTR
        pass


def spin_until_ns(deadline_ns: int, spin_ns: int, on_spin: Callable[[], None] | None = None) -> None:
    """Sleep until ``spin_ns`` before the deadline, then busy-wait on the clock;
    ``on_spin()`` runs once when the spinning starts (the loop rehearses its cycle there)."""
    early = deadline_ns - spin_ns
    if monotonic_ns() < early:
        sleep_until_ns(early)
    if on_spin is not None:
        on_spin()
    while monotonic_ns() < deadline_ns:
        pass


@dataclass
class RealtimeReport:
    """What was asked, what was granted, and the warnings for what was refused."""

    granted: dict[str, object] = field(default_factory=dict)
    refused: dict[str, str] = field(default_factory=dict)

    def warn(self, say: Callable[[str], None] | None = None) -> None:
        """One readable line per refused setting (stderr by default)."""
        say = say or (lambda text: print(text, file=sys.stderr, flush=True))
        for name, why in self.refused.items():
            say(f"rtctl: warning: real-time setting {name} refused: {why}")


_COSTS = {
    "sched_fifo": "without it other processes preempt the loop: expect p99 lateness ~100 us and ms-long outliers",
    "cpu_affinity": "without pinning the loop migrates between cores: more cache misses and jitter",
    "mlockall": "without it a page fault in the loop can stall a cycle for milliseconds",
    "timer_slack": "with the default 50 us slack the kernel coalesces wake-ups: ~50 us extra lateness",
    "cpu_dma_latency": "deep CPU idle states stay allowed: measured here, twice the median wake-up lateness "
                       "(55 us vs 28 us) and three times the p99",
}

_pm_qos_fd: int | None = None  # the request holds only while the file stays open


# What apply_realtime found before it changed anything, for restore_scheduler.
_before: dict[str, Any] = {}


class CpuTaken(RuntimeError):
    """A CPU of ``realtime.cpu_affinity`` is held by another process's real-time task at
    ``realtime.sched_fifo_priority`` or above; the message is one line naming the CPU, the
    task and what to do."""

    def __init__(self, cpu: int, priority: int, holder: RealtimeTask) -> None:
        self.cpu, self.priority, self.holder = cpu, priority, holder
        super().__init__(
            f"CPU {cpu} is taken: {holder.describe()} may run there at or above this loop's FIFO {priority} "
            f"and would stall it; choose another realtime.cpu_affinity, or stop pid {holder.pid}")


def refuse_taken_cpus(rt: RealtimeSection) -> None:
    """Raise CpuTaken if another process's real-time task can hold one of the loop's CPUs
    at its SCHED_FIFO priority or above (a spinning one would starve the loop). Only when
    both are configured: a loop that asks for no priority, or no CPU, claims none. A task
    below that priority (a HIL rig at FIFO 70 on the same CPU) is no holder: the loop
    preempts it."""
    if not (rt.cpu_affinity and rt.sched_fifo_priority):
        return
    tasks = realtime_tasks()
    for cpu in sorted(set(rt.cpu_affinity)):
        holders = realtime_holders(cpu, rt.sched_fifo_priority, tasks)
        if holders:
            raise CpuTaken(cpu, rt.sched_fifo_priority, holders[0])


def apply_realtime(rt: RealtimeSection) -> RealtimeReport:
    """Apply the configured settings to this process; never raises for a refusal.
    ``restore_scheduler`` undoes them (the daemon never needs to; a measurement does).
    CpuTaken (see :func:`refuse_taken_cpus`) is raised before any setting is applied."""
    refuse_taken_cpus(rt)
    if not _before:
        _before.update(affinity=os.sched_getaffinity(0), slack=_libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0),
                       policy=os.sched_getscheduler(0), param=os.sched_getparam(0))
    report = RealtimeReport()
    if rt.timer_slack_ns:
        libc_prctl = _libc.prctl
        if libc_prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(rt.timer_slack_ns), 0, 0, 0) == 0:
            report.granted["timer_slack_ns"] = rt.timer_slack_ns
        else:
            report.refused["timer_slack"] = f"prctl: {os.strerror(ctypes.get_errno())}; {_COSTS['timer_slack']}"
    if rt.cpu_affinity:
        try:
            os.sched_setaffinity(0, set(rt.cpu_affinity))
            report.granted["cpu_affinity"] = sorted(rt.cpu_affinity)
        except OSError as exc:
            report.refused["cpu_affinity"] = f"{exc.strerror} for CPUs {list(rt.cpu_affinity)}; {_COSTS['cpu_affinity']}"
    if rt.mlockall:
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            report.granted["mlockall"] = True
        else:
            report.refused["mlockall"] = (f"{os.strerror(ctypes.get_errno())} (raise LimitMEMLOCK); "
                                          f"{_COSTS['mlockall']}")
    if rt.cpu_dma_latency_us >= 0:
        global _pm_qos_fd
        try:
            if _pm_qos_fd is None:
                _pm_qos_fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(_pm_qos_fd, int(rt.cpu_dma_latency_us).to_bytes(4, "little", signed=True))
            report.granted["cpu_dma_latency_us"] = rt.cpu_dma_latency_us
        except OSError as exc:
            report.refused["cpu_dma_latency"] = f"/dev/cpu_dma_latency: {exc.strerror}; {_COSTS['cpu_dma_latency']}"
    if rt.sched_fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.sched_fifo_priority))
            report.granted["sched_fifo_priority"] = rt.sched_fifo_priority
        except (OSError, PermissionError) as exc:
            report.refused["sched_fifo"] = f"{exc.strerror or exc} (raise LimitRTPRIO); {_COSTS['sched_fifo']}"
    report.granted["gc"] = rt.gc
    return report


def collect_as_ordinary() -> None:
    """``gc.collect()`` with the calling thread at SCHED_OTHER for its duration, then back.

    A full collection of the daemon's heap takes tens of milliseconds: at the loop's
    SCHED_FIFO it would hold the loop's CPU against every lower real-time task there (a
    HIL rig at FIFO 70, another rig's) for all that time (docs/several-rigs.md)."""
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except OSError:
        policy, param = os.SCHED_OTHER, None
    demoted = False
    if policy in (os.SCHED_FIFO, os.SCHED_RR):
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            demoted = True
        except OSError:
            pass
    try:
        gc.collect()
    finally:
        if demoted:
            try:
                os.sched_setscheduler(0, policy, param)
            except OSError as exc:  # RLIMIT_RTPRIO lowered from outside meanwhile: never run on unnoticed
                raise RuntimeError(f"could not restore SCHED_FIFO {param.sched_priority} after the garbage "
                                   f"collection: {exc.strerror}") from None


class GcGuard:
    """While the loop runs: collector frozen (existing objects never scanned) or disabled.
    The collection before the freeze runs at SCHED_OTHER (:func:`collect_as_ordinary`)."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self._was_enabled = gc.isenabled()

    def __enter__(self) -> "GcGuard":
        if self.mode in ("freeze", "disable"):
            collect_as_ordinary()
            gc.freeze()
        if self.mode == "disable":
            gc.disable()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.mode in ("freeze", "disable"):
            gc.unfreeze()
        if self._was_enabled:
            gc.enable()


def demote_current_thread(loop_cpus: tuple[int, ...] | list[int] | set[int] = ()) -> None:
    """Make the calling thread an ordinary one, off the loop's CPUs: SCHED_OTHER, and
    every allowed CPU but ``loop_cpus`` (all of them if that leaves none).

    Every thread a SCHED_FIFO, pinned process starts inherits its class, priority and
    CPUs: the daemon's helper threads (telemetry writer, control socket) call this first
    so that nothing they do can preempt the loop or share its CPU."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    try:
        everything = set(range(os.cpu_count() or 1))
        others = everything - set(loop_cpus)
        os.sched_setaffinity(0, others or everything)
    except OSError:
        pass


def restore_scheduler() -> None:
    """Undo apply_realtime (after a measurement inside a long-lived process): the scheduling
    class, the CPU affinity and the timer slack it found, memory unlocked, the PM QoS
    request withdrawn. The affinity matters most: children inherit it, and a process
    left pinned to one CPU put every later subprocess of the test run (the HIL rig and
    the daemon) on that CPU too."""
    try:
        os.sched_setscheduler(0, _before.get("policy", os.SCHED_OTHER), _before.get("param", os.sched_param(0)))
    except OSError:
        pass
    if "affinity" in _before:
        try:
            os.sched_setaffinity(0, _before["affinity"])
        except OSError:
            pass
    if "slack" in _before and _before["slack"] > 0:
        _libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(_before["slack"]), 0, 0, 0)
    _before.clear()
    _libc.munlockall()
    global _pm_qos_fd
    if _pm_qos_fd is not None:
        os.close(_pm_qos_fd)  # closing withdraws the PM QoS request
        _pm_qos_fd = None
