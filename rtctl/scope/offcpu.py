"""Where the scope runs: never on the loop's CPU, below everything there is.

The run to follow and the loop's CPUs come from the rig's TOML read with ``tomllib``
alone (``telemetry.path`` and ``realtime.cpu_affinity``, resolved as
:func:`rtctl.config.load_config` resolves them), as :mod:`rtctl.runtime.ctl` reads
``daemon.socket``: the validated configuration would import pydantic and the codecs
for two keys. Without ``cpu_affinity`` the loop's CPU is where a running daemon's loop
thread is pinned (a real-time task at the loop's priority on fewer CPUs than all), else
the one :func:`rtctl.placement.machine_plan` gives a loop started now.

:func:`place_off_loop` puts every thread of this process on the other CPUs, at
SCHED_OTHER and nice 10, before the scope starts its servers (new threads inherit it):
a browser asking for more than the PC has then waits for the scope, never the loop.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from ..rig_toml import RigTomlError, read_rig_toml, resolve_rig_path, rig_table

DEFAULT_RUN = Path("runs") / "latest"
DEFAULT_TELEMETRY = "telemetry"  # rtctl.config.TelemetrySection's default path, restated
NICE = 10


ScopeConfigError = RigTomlError  # what the scope raises for a config it cannot use


def run_from_config(path: str | Path) -> Path:
    """``<telemetry.path>/latest`` of the rig configuration at ``path`` (a relative
    ``telemetry.path`` against the config file's directory)."""
    p = Path(path)
    text = rig_table(read_rig_toml(p), "telemetry", p).get("path", DEFAULT_TELEMETRY)
    if not isinstance(text, str) or not text:
        raise ScopeConfigError(f"{p}: telemetry.path must be a directory (a non-empty string), got {text!r}")
    return resolve_rig_path(text, p) / "latest"


def plant_from_config(path: str | Path) -> str | None:
    """``rig.plant`` of the rig configuration, if it names one."""
    p = Path(path)
    plant = rig_table(read_rig_toml(p), "rig", p).get("plant")
    return plant if isinstance(plant, str) and plant else None


def cpus_from_config(path: str | Path) -> frozenset[int]:
    """``realtime.cpu_affinity`` of the rig configuration (empty when not set)."""
    p = Path(path)
    cpus = rig_table(read_rig_toml(p), "realtime", p).get("cpu_affinity", [])
    if isinstance(cpus, int) and not isinstance(cpus, bool):
        cpus = [cpus]
    if not isinstance(cpus, list) or not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0
                                             for c in cpus):
        raise ScopeConfigError(f"{p}: realtime.cpu_affinity must be a list of CPU numbers, got {cpus!r}")
    return frozenset(cpus)


def loop_cpus(config: str | Path | None) -> tuple[frozenset[int], str]:
    """The loop's CPUs and where that came from."""
    if config is not None:
        cpus = cpus_from_config(config)
        if cpus:
            return cpus, f"realtime.cpu_affinity of {config}"
    from ..placement import LOOP_PRIORITY, machine_plan, realtime_tasks

    allowed = frozenset(os.sched_getaffinity(0))
    running = [t for t in realtime_tasks() if t.priority >= LOOP_PRIORITY and t.cpus < allowed]
    if running:
        return frozenset().union(*(t.cpus for t in running)), f"a running loop ({running[0].describe()})"
    return frozenset(machine_plan().loop_cpus), "rtctl.placement.machine_plan()"


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def place_off_loop(cpus_of_loop: frozenset[int]) -> str:
    """Every thread of this process at SCHED_OTHER, nice 10, on the CPUs but the loop's
    (all of them on a one-CPU machine); what was done, in a few words."""
    allowed = frozenset(os.sched_getaffinity(0))
    others = allowed - cpus_of_loop
    said = []
    for tid in _threads():
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:  # a real-time parent's child inherits its policy
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            if others:
                os.sched_setaffinity(tid, others)
            if os.getpriority(os.PRIO_PROCESS, tid) < NICE:
                os.setpriority(os.PRIO_PROCESS, tid, NICE)
        except OSError:
            continue  # a thread that ended meanwhile
    said.append(f"CPUs {sorted(others)}" if others else f"CPUs {sorted(allowed)} (no CPU but the loop's)")
    said.append(f"nice {os.getpriority(os.PRIO_PROCESS, 0)}")
    return ", ".join(said)
