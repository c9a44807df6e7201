"""Where the loop and the simulated rig run on this machine, and what the loop may ask for.

Measured on the 2-CPU machines this project runs on (../shared/MEASURED.md): with the
loop pinned to CPU 1 under SCHED_FIFO with a spinning wait and the HIL rig left to the
scheduler, the rig landed on the loop's CPU and its SYNC -> SENSOR p99 was 951 us;
with the rig under SCHED_FIFO 70 on the other CPU the faults of a fault-free run went
away. So: the loop on the last CPU it may use, the rig on the others, both real-time
when the OS grants it, and the loop's settings chosen for what was granted.

``rtctl demo`` applies :func:`machine_plan`; docs/rig-bring-up.md gives the same
placement for starting the two by hand (``taskset``/``chrt``).
"""

from __future__ import annotations

import os
import resource
from dataclasses import dataclass, field
from typing import Any

LOOP_PRIORITY = 80
RIG_PRIORITY = 70


def realtime_permitted() -> bool:
    """Whether this process may use SCHED_FIFO (root, or an RLIMIT_RTPRIO that allows it)."""
    if os.geteuid() == 0:
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return soft == resource.RLIM_INFINITY or soft >= LOOP_PRIORITY


@dataclass(frozen=True)
class MachinePlan:
    """CPUs and real-time settings for the loop and the rig, and the loop keys they imply."""

    cpus: tuple[int, ...]
    loop_cpus: tuple[int, ...]
    rig_cpus: tuple[int, ...]
    realtime: bool
    notes: tuple[str, ...] = field(default_factory=tuple)

    def loop_sections(self) -> dict[str, dict[str, Any]]:
        """The rig config's [loop] and [realtime] keys for this machine."""
        spin = self.realtime and len(self.cpus) >= 2
        loop = {
            # A SENSOR one period old: the reply's latency (~60-170 us on a pty, ms-long
            # on a busy machine) is then never on the SYNC -> COMMAND path; the
            # estimator predicts the period on with the force applied.
            "sensor_delay_cycles": 1,
            # SENSOR(k-1) has had a period already: waiting longer than half of this one
            # buys little (a later one is still folded in the next cycle) and brings the
            # cycle's end close to the next deadline (overruns)
            "sensor_timeout_fraction": 0.5,
            "max_missed_sensors": 50,
            "overrun_bucket_capacity": 500.0,
            "wake": "spin" if spin else "sleep",
            "spin_us": 150.0,
        }
        rt: dict[str, Any] = {"gc": "freeze"}
        if self.realtime:
            rt.update(sched_fifo_priority=LOOP_PRIORITY, mlockall=True, timer_slack_ns=1,
                      cpu_affinity=list(self.loop_cpus))
        return {"loop": loop, "realtime": rt}

    def rig_preexec(self):
        """A ``preexec_fn`` that puts a child process (the HIL rig) on the rig's CPUs, under
        SCHED_FIFO when permitted (it inherits both)."""
        cpus, realtime = set(self.rig_cpus), self.realtime

        def place() -> None:
            try:
                os.sched_setaffinity(0, cpus)
                if realtime:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RIG_PRIORITY))
            except OSError:
                pass  # the plan said what it would try; the rig runs anyway

        return place

    def describe(self) -> str:
        rt = f"SCHED_FIFO {LOOP_PRIORITY} (loop) / {RIG_PRIORITY} (rig)" if self.realtime else "no real-time rights"
        return (f"{len(self.cpus)} CPUs: loop on {list(self.loop_cpus)}, rig on {list(self.rig_cpus)}; {rt}"
                + "".join(f"; {note}" for note in self.notes))


def machine_plan() -> MachinePlan:
    """The placement for this machine: the loop on the last allowed CPU, the rig on the rest."""
    cpus = tuple(sorted(os.sched_getaffinity(0)))
    realtime = realtime_permitted()
    notes: list[str] = []
    if len(cpus) >= 2:
        loop_cpus, rig_cpus = cpus[-1:], cpus[:-1]
    else:
        loop_cpus = rig_cpus = cpus
        notes.append("one CPU: loop and rig share it (the loop sleeps rather than spins)")
    if not realtime:
        notes.append("without SCHED_FIFO other work can delay the loop by milliseconds")
    return MachinePlan(cpus=cpus, loop_cpus=loop_cpus, rig_cpus=rig_cpus, realtime=realtime, notes=tuple(notes))
