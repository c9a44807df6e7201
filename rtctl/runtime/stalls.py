"""The longest stalls of a run, and the verdict that names their cause.

Two stalls can outlast the driver's watchdog (which stops the motor when no COMMAND came
for its timeout): the loop's own, the longest time between two cycles' wake-ups (another
real-time task on its CPU, the machine's stalls, an unprivileged loop), and the rig's, the
longest time between two SENSORs while the loop cycled (the driver or its link). The loop
notes both for a few nanoseconds a cycle; the verdict is worded outside the cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable

from ..placement import RealtimeTask, realtime_holders


@dataclass
class StallRecord:
    """The longest gaps so far, in ns, and the cycle each ended at."""

    loop_ns: int = 0
    loop_cycle: int = 0
    sensor_gap_ns: int = 0
    sensor_gap_cycle: int = 0

    def clear(self) -> None:
        self.loop_ns = self.loop_cycle = self.sensor_gap_ns = self.sensor_gap_cycle = 0


def stall_text(record: StallRecord, watchdog_ms: float, loop_cpus: Iterable[int], priority: int,
               holders: Callable[[int, int], list[RealtimeTask]] = realtime_holders) -> str | None:
    """One sentence when a stall outlasted the watchdog, naming what can cause it; else None.
    ``holders(cpu, priority)`` lists the other real-time tasks that can keep the loop off
    ``cpu`` (read from /proc when the sentence is made)."""
    loop_ms, gap_ms = record.loop_ns * 1e-6, record.sensor_gap_ns * 1e-6
    if loop_ms > watchdog_ms:
        text = (f"the loop stalled {loop_ms:.0f} ms (cycle {record.loop_cycle}), more than the "
                f"{watchdog_ms:g} ms watchdog")
        if priority <= 0:
            return text + ": it does not run SCHED_FIFO (realtime.sched_fifo_priority = 0), so ordinary work delays it"
        for cpu in sorted(loop_cpus):
            found = holders(cpu, priority)
            if found:
                return text + f": another real-time task ran on CPU {cpu}, " + ", ".join(t.describe() for t in found)
        return text + ": no other real-time task holds its CPU now (the machine stalled, or one that has exited)"
    if gap_ms > watchdog_ms:
        return (f"no SENSOR came for {gap_ms:.0f} ms (cycle {record.sensor_gap_cycle}) while the loop cycled, more "
                f"than the {watchdog_ms:g} ms watchdog: the driver or its link stalled")
    return None


def stall_report(record: StallRecord, watchdog_ms: float, loop_cpus: Iterable[int], priority: int,
                 holders: Callable[[int, int], list[RealtimeTask]] = realtime_holders) -> dict[str, Any]:
    """The record in ms with its verdict (the daemon's status and summary, key ``stall``)."""
    return {"loop_ms": round(record.loop_ns * 1e-6, 3), "loop_cycle": record.loop_cycle,
            "sensor_gap_ms": round(record.sensor_gap_ns * 1e-6, 3), "sensor_gap_cycle": record.sensor_gap_cycle,
            "watchdog_ms": watchdog_ms, "text": stall_text(record, watchdog_ms, loop_cpus, priority, holders)}
