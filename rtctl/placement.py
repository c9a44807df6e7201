"""Where the loop and the simulated rig run on this machine, and what the loop may ask for.

One CPU per rig: the loop on a CPU no other real-time loop holds, at SCHED_FIFO 80 with
the spinning wait, and its HIL rig (when one is simulated) on the same CPU at SCHED_FIFO
70, below it. Left to the scheduler at SCHED_OTHER the rig was starved by the spinning
loop on that CPU (../shared/MEASURED.md); under it at FIFO 70 it runs whenever the loop
waits, as well as on a CPU of its own, and a second rig's pair on another CPU then shares
nothing with this one: a neighbour's start-up or shutdown, which runs at its loop's
priority, can only delay what is on its own CPU (docs/several-rigs.md has the figures).
Without real-time rights the rig goes on the other CPUs, as the scheduler shares them.

:func:`realtime_tasks` reads every real-time task on the machine, and
:func:`machine_plan` puts the loop where none of them can hold it. ``rtctl demo``
applies the plan; docs/rig-bring-up.md and docs/several-rigs.md give the same placement
for starting rigs by hand (``rtctl hil --cpu --fifo``).
"""

from __future__ import annotations

import os
import resource
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

LOOP_PRIORITY = 80
RIG_PRIORITY = 70

PF_KTHREAD = 0x00200000  # /proc/<pid>/stat flags: a kernel thread
_POLICIES = {1: "FIFO", 2: "RR", 6: "DEADLINE"}  # SCHED_OTHER (0), BATCH (3), IDLE (5) never hold a CPU


def realtime_permitted() -> bool:
    """Whether this process may use SCHED_FIFO (root, or an RLIMIT_RTPRIO that allows it)."""
    if os.geteuid() == 0:
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return soft == resource.RLIM_INFINITY or soft >= LOOP_PRIORITY


def parse_cpu_list(text: str) -> frozenset[int]:
    """CPUs in the kernel's list format (``"1"``, ``"0,2-3"``), as in ``Cpus_allowed_list``
    and ``taskset -c``; ValueError for anything else."""
    cpus: set[int] = set()
    for part in text.strip().split(","):
        low, dash, high = part.strip().partition("-")
        if not low.isdigit() or (dash and not high.isdigit()):
            raise ValueError(f"not a CPU list: {text!r} (e.g. 1 or 0,2-3)")
        first, last = int(low), int(high) if dash else int(low)
        if last < first:
            raise ValueError(f"not a CPU list: {text!r} ({part} runs backwards)")
        cpus.update(range(first, last + 1))
    return frozenset(cpus)


@dataclass(frozen=True)
class RealtimeTask:
    """One real-time thread of another process: who it is and where it may run."""

    pid: int
    tid: int
    comm: str          # the thread's name (/proc/<pid>/task/<tid>/comm)
    policy: str        # "FIFO", "RR" or "DEADLINE"
    priority: int      # rt_priority, 1-99 (0 for DEADLINE)
    cpus: frozenset[int]

    def can_hold(self, cpu: int, priority: int) -> bool:
        """Whether this task can keep a task of ``priority`` off ``cpu``: it may run there and
        is not below it (FIFO and RR do not preempt an equal priority; DEADLINE is above all)."""
        return cpu in self.cpus and (self.policy == "DEADLINE" or self.priority >= priority)

    def describe(self) -> str:
        """``pid 4242 (python3, FIFO 80)``, with the thread when it is not the main one."""
        thread = "" if self.tid == self.pid else f", thread {self.tid}"
        return f"pid {self.pid} ({self.comm}, {self.policy} {self.priority}{thread})"


def _read_task(pid: int, task_dir: Path) -> RealtimeTask | None:
    """The task at ``task_dir`` if it is a real-time user thread; None otherwise or if it is gone."""
    try:
        stat = (task_dir / "stat").read_text()
    except OSError:
        return None
    # "tid (comm) state ppid ...": comm may hold spaces and parentheses; it ends at the last ')'
    comm = stat[stat.find("(") + 1:stat.rfind(")")]
    fields = stat[stat.rfind(")") + 2:].split()  # fields[0] is field 3 (state) of proc(5)
    try:
        flags, rt_priority, policy = int(fields[6]), int(fields[37]), int(fields[38])
    except (IndexError, ValueError):
        return None
    if policy not in _POLICIES or flags & PF_KTHREAD:
        return None
    try:
        status = (task_dir / "status").read_text()
    except OSError:
        return None
    lines = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    if "VmSize" not in lines or "Cpus_allowed_list" not in lines:  # no mm: a kernel thread or a zombie
        return None
    return RealtimeTask(pid=pid, tid=int(task_dir.name), comm=comm, policy=_POLICIES[policy],
                        priority=rt_priority, cpus=parse_cpu_list(lines["Cpus_allowed_list"]))


def realtime_tasks(exclude_pid: int | None = None, proc: str | Path = "/proc") -> list[RealtimeTask]:
    """Every SCHED_FIFO, SCHED_RR or SCHED_DEADLINE thread of every process but
    ``exclude_pid`` (default: this process, all its threads), highest priority first.

    Kernel threads are skipped (PF_KTHREAD, or no mm): the per-CPU ones (migration/N at
    FIFO 99 on every CPU, irq threads at 50) are on every machine, run for microseconds,
    and no placement could avoid them. A task that exits while it is read is left out."""
    own = os.getpid() if exclude_pid is None else exclude_pid
    found: list[RealtimeTask] = []
    for entry in Path(proc).iterdir():
        if not entry.name.isdigit() or int(entry.name) == own:
            continue
        try:
            threads = sorted((entry / "task").iterdir(), key=lambda p: int(p.name))
        except (OSError, ValueError):
            continue
        for task_dir in threads:
            task = _read_task(int(entry.name), task_dir)
            if task is not None:
                found.append(task)
    return sorted(found, key=lambda t: (-t.priority, t.pid, t.tid))


def realtime_holders(cpu: int, min_priority: int,
                     tasks: Iterable[RealtimeTask] | None = None) -> list[RealtimeTask]:
    """The real-time tasks of other processes that can hold ``cpu`` against a task at
    ``min_priority``: allowed on it, at that priority or above (``tasks``: a reading of
    :func:`realtime_tasks`, taken now if not given)."""
    tasks = realtime_tasks() if tasks is None else tasks
    return [task for task in tasks if task.can_hold(cpu, min_priority)]


@dataclass(frozen=True)
class MachinePlan:
    """CPUs and real-time settings for the loop and the rig, and the loop keys they imply.

    ``refused`` says why no loop should start here (every CPU held by another loop at the
    loop's priority or above); the other fields then describe the best that was found."""

    cpus: tuple[int, ...]
    loop_cpus: tuple[int, ...]
    rig_cpus: tuple[int, ...]
    realtime: bool
    notes: tuple[str, ...] = field(default_factory=tuple)
    loop_priority: int = LOOP_PRIORITY
    rig_priority: int = RIG_PRIORITY
    wake: str = ""          # "spin" or "sleep"; "" = spin when real-time on 2+ CPUs
    refused: str | None = None

    @property
    def loop_wake(self) -> str:
        if self.wake:
            return self.wake
        return "spin" if self.realtime and len(self.cpus) >= 2 else "sleep"

    def loop_sections(self) -> dict[str, dict[str, Any]]:
        """The rig config's [loop] and [realtime] keys for this machine."""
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
            "wake": self.loop_wake,
            "spin_us": 150.0,
        }
        rt: dict[str, Any] = {"gc": "freeze"}
        if self.realtime:
            rt.update(sched_fifo_priority=self.loop_priority, mlockall=True, timer_slack_ns=1,
                      cpu_affinity=list(self.loop_cpus))
        return {"loop": loop, "realtime": rt}

    def rig_preexec(self) -> Callable[[], None]:
        """A ``preexec_fn`` that puts a child process (the HIL rig) on the rig's CPUs, under
        SCHED_FIFO when permitted (it inherits both)."""
        cpus, realtime, priority = set(self.rig_cpus), self.realtime, self.rig_priority

        def place() -> None:
            try:
                os.sched_setaffinity(0, cpus)
                if realtime:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except OSError:
                pass  # the plan said what it would try; the rig runs anyway

        return place

    def rig_args(self) -> tuple[str, ...]:
        """The HIL rig's own options for this placement (``--cpu``, and ``--fifo`` when
        permitted): it pins itself at once and goes real-time only once built, so its second
        of start-up never holds a CPU against a running loop or rig."""
        args = ("--cpu", ",".join(map(str, self.rig_cpus)))
        return args + (("--fifo", str(self.rig_priority)) if self.realtime else ())

    def describe(self) -> str:
        rt = (f"SCHED_FIFO {self.loop_priority} (loop, {self.loop_wake} wait) / {self.rig_priority} (rig)"
              if self.realtime else "no real-time rights")
        head = "REFUSED: " + self.refused + "; " if self.refused else ""
        return (f"{head}{len(self.cpus)} CPUs: loop on {list(self.loop_cpus)}, rig on {list(self.rig_cpus)}; {rt}"
                + "".join(f"; {note}" for note in self.notes))


def _held_note(cpu: int, holders: Sequence[RealtimeTask]) -> str:
    shown = ", ".join(task.describe() for task in holders[:3]) + (" ..." if len(holders) > 3 else "")
    return f"CPU {cpu} is held by {shown}"


def machine_plan(loop_cpu: int | None = None, tasks: Sequence[RealtimeTask] | None = None,
                 loop_priority: int = LOOP_PRIORITY) -> MachinePlan:
    """The placement for this machine: the loop on a CPU no other process's real-time task
    can hold at ``loop_priority`` (the last such CPU, one with no real-time task at all
    first) and the HIL rig beside it, below it (on the other CPUs without real-time rights).

    ``loop_cpu`` chooses the loop's CPU instead (``rtctl demo --cpu``; ValueError if this
    process may not use it). ``tasks``: a reading of :func:`realtime_tasks` (taken now if
    not given). When every CPU is held the plan is ``refused`` with the holders named: the
    daemon would refuse such a CPU too (``CpuTaken``), and docs/several-rigs.md has what a
    loop beside or below another real-time loop costs."""
    cpus = tuple(sorted(os.sched_getaffinity(0)))
    realtime = realtime_permitted()
    tasks = realtime_tasks() if tasks is None else list(tasks)
    notes: list[str] = []
    held = {cpu: realtime_holders(cpu, loop_priority, tasks) for cpu in cpus}
    refused = None
    if loop_cpu is not None:
        if loop_cpu not in cpus:
            raise ValueError(f"CPU {loop_cpu} is not one this process may use ({list(cpus)})")
        chosen = loop_cpu
        notes.append(f"loop on CPU {loop_cpu} as asked")
        if held[chosen]:
            notes.append(_held_note(chosen, held[chosen]) + ": the daemon will refuse it (CpuTaken)")
    else:
        free = [cpu for cpu in cpus if not held[cpu]]
        # a CPU with no real-time task at all first (a rig at a lower priority there would be
        # preempted by our loop's spinning), then the last one
        quiet = [cpu for cpu in free if not realtime_holders(cpu, 1, tasks)]
        if quiet or free:
            chosen = (quiet or free)[-1]
            if len(free) < len(cpus):
                notes.append("; ".join(_held_note(cpu, held[cpu]) for cpu in cpus if held[cpu])
                             + f": loop on CPU {chosen}")
        else:
            chosen = cpus[-1]
            refused = ("every CPU is held by another real-time task at FIFO "
                       f"{loop_priority} or above (" + "; ".join(_held_note(cpu, held[cpu]) for cpu in cpus)
                       + "): beside one the loop can be stalled past the driver's watchdog "
                         "(docs/several-rigs.md); stop one, or run this rig from another PC")
    if len(cpus) >= 2:
        loop_cpus = (chosen,)
        rig_cpus = loop_cpus if realtime else tuple(cpu for cpu in cpus if cpu != chosen)
    else:
        loop_cpus = rig_cpus = cpus
        notes.append("one CPU: loop and rig share it (the loop sleeps rather than spins)")
    if not realtime:
        notes.append("without SCHED_FIFO other work can delay the loop by milliseconds")
    return MachinePlan(cpus=cpus, loop_cpus=loop_cpus, rig_cpus=rig_cpus, realtime=realtime,
                       notes=tuple(notes), loop_priority=loop_priority,
                       rig_priority=min(RIG_PRIORITY, max(1, loop_priority - 10)), refused=refused)
