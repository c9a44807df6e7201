"""Two HIL rigs (nodes 0 and 1) and their two daemons on one python-can udp_multicast bus
inside one private network namespace, balancing side by side on the wall clock.

The acceptance test (tests/test_two_rigs.py) and the by-hand measurements of
docs/several-rigs.md run this. Node 0 comes up first, placed by
:func:`rtctl.placement.machine_plan`; node 1 is planned once node 0's loop runs, so the
plan sees it. ``--second`` places node 1 otherwise, to measure what a placement costs:
its loop pinned by the process's own affinity (``taskset`` style) so that the daemon's
CpuTaken check, which only judges ``realtime.cpu_affinity``, lets it run.

    flock /tmp/rtctl-wallclock.lock .venv/bin/python -m tests.two_rigs --seconds 60
    flock /tmp/rtctl-wallclock.lock .venv/bin/python -m tests.two_rigs --second same-cpu

Nothing here imports ``hil``: the rigs are programs, their results files.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.harness import DaemonProcess, HarnessError, RigProcess, daemon_config, kill_leftovers
from rtctl.placement import MachinePlan, machine_plan
from rtctl.runtime.ctl import send_command
from rtctl.runtime.telemetry import load

ANGLE_WINDOW_RAD = 0.6  # the daemon's default safety.angle_window_rad: beyond it the pendulum fell


@dataclass
class Second:
    """How node 1's loop is placed: by the plan once node 0 runs, or on node 0's loop CPU
    at ``priority`` with ``wake`` (its rig then on node 0's rig CPUs too)."""

    name: str
    by_plan: bool = True
    priority: int = 80
    wake: str = "spin"


SECONDS = {
    "plan": Second("plan"),
    # what every shipped config did before the plan looked: both loops on the last CPU at FIFO 80
    "same-cpu": Second("same-cpu", by_plan=False, priority=80, wake="spin"),
    # a fallback for a held CPU: below the other loop, sleeping (no spinning to steal)
    "below-sleep": Second("below-sleep", by_plan=False, priority=79, wake="sleep"),
}


@dataclass
class Node:
    """One rig and its daemon, and what they said."""

    node_id: int
    plan: MachinePlan
    workdir: Path
    rig: RigProcess
    daemon: DaemonProcess | None = None
    socket: str = ""
    statuses: list[dict[str, Any]] = field(default_factory=list)


def rig_doc(node_id: int, *, own_namespace: bool) -> dict[str, Any]:
    """The cart-pole held at 0.1 rad until driven, on the shared bus as node ``node_id``."""
    return {"rig": {"plant": "cartpole", "node_id": node_id, "initial": {"theta": 0.1}, "hold": "until_driven"},
            "transport": {"kind": "can", "interface": "udp_multicast", "netns": own_namespace}}


def daemon_sections(node_id: int, plan: MachinePlan, second: Second | None = None) -> dict[str, dict]:
    sections = plan.loop_sections()
    if second is not None and not second.by_plan:
        sections["loop"]["wake"] = second.wake
        sections["realtime"].update(sched_fifo_priority=second.priority, cpu_affinity=[])  # pinned by preexec
    return {**sections, "rig": {"plant": "cartpole", "node_id": node_id},
            "controller": {"gains": "tuned", "force_limit_n": 6.0}, "daemon": {"driver_watchdog_ms": 60.0}}


def _pinned(cpu: int):
    def place() -> None:
        os.sched_setaffinity(0, {cpu})
    return place


def start_node(root: Path, node_id: int, plan: MachinePlan, *, netns_pid: int | None, run_s: float,
               second: Second | None = None) -> Node:
    """Rig and daemon of one node, up to the daemon's READY=1 (HarnessError if either fails)."""
    workdir = root / f"node{node_id}"
    workdir.mkdir(parents=True, exist_ok=True)
    rig = RigProcess(workdir, rig_doc(node_id, own_namespace=netns_pid is None), duration_s=run_s + 180,
                     netns=netns_pid is None, join_netns_pid=netns_pid, args=plan.rig_args())
    node = Node(node_id, plan, workdir, rig)
    info = rig.wait_ready()
    config = daemon_config(workdir, info, daemon_sections(node_id, plan, second))
    preexec = None if second is None or second.by_plan else _pinned(plan.loop_cpus[0])
    node.daemon = DaemonProcess(workdir, config, "--json", netns_pid=netns_pid or info.get("netns_pid"),
                                preexec=preexec)
    node.socket = str(workdir / "rig.sock")
    node.daemon.wait_ready()
    return node


REPO = Path(__file__).resolve().parent.parent
EXAMPLES = {  # node: (the HIL rig's example, the daemon's, the rig's options as the examples' headers give them)
    0: ("hil/examples/cartpole-udp.toml", "rtctl/examples/rig-cartpole.toml", ("--cpu", "1", "--fifo", "70")),
    1: ("hil/examples/cartpole-udp-node1.toml", "rtctl/examples/rig-cartpole-node1.toml",
        ("--cpu", "0", "--fifo", "70")),
}


def start_example_node(root: Path, node_id: int, *, netns_pid: int | None, run_s: float) -> Node:
    """A node from the shipped example files, started as their headers say; only the
    machine-local paths (telemetry, socket) are moved into ``root``."""
    import tomllib

    import tomli_w

    hil_example, rig_example, rig_args = EXAMPLES[node_id]
    workdir = root / f"node{node_id}"
    workdir.mkdir(parents=True, exist_ok=True)
    hil_doc = tomllib.loads((REPO / hil_example).read_text())
    rig_cfg = tomllib.loads((REPO / rig_example).read_text())
    rig_cfg["daemon"]["socket"] = str(workdir / "rig.sock")
    rig_cfg["telemetry"]["path"] = str(workdir / "runs")
    config = workdir / "rig.toml"
    config.write_text(tomli_w.dumps(rig_cfg))
    plan = MachinePlan(cpus=tuple(sorted(os.sched_getaffinity(0))), loop_cpus=tuple(rig_cfg["realtime"]["cpu_affinity"]),
                       rig_cpus=(int(rig_args[1]),), realtime=True, notes=("as shipped",))
    rig = RigProcess(workdir, hil_doc, duration_s=run_s + 180, join_netns_pid=netns_pid, args=rig_args)
    node = Node(node_id, plan, workdir, rig, socket=str(workdir / "rig.sock"))
    info = rig.wait_ready()
    node.daemon = DaemonProcess(workdir, config, "--json", netns_pid=netns_pid or info.get("netns_pid"))
    node.daemon.wait_ready()
    return node


def run_shipped_examples(root: Path, run_s: float, say=lambda text: None) -> list[dict[str, Any]]:
    """Both nodes from the shipped examples, up, armed and started together, ``run_s`` side by side."""
    root = Path(root).resolve()
    nodes: list[Node] = []
    try:
        nodes.append(start_example_node(root, 0, netns_pid=None, run_s=run_s))
        nodes.append(start_example_node(root, 1, netns_pid=nodes[0].rig.info["netns_pid"], run_s=run_s))
        t0 = time.monotonic()
        _arm_and_start(nodes)
        _watch(nodes, run_s, t0, say)
        for node in nodes:
            node.daemon.signal(signal.SIGTERM)
        return [_stop(node, run_s) for node in nodes]
    finally:
        for node in nodes:
            if node.daemon is not None:
                node.daemon.signal()
            node.rig.stop()
        kill_leftovers()


_PROBE = """
import os, sys
from rtctl.profile.wakeup import wakeup_lateness
cpu, seconds = int(sys.argv[1]), float(sys.argv[2])
os.sched_setaffinity(0, {cpu})
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
print(wakeup_lateness(1000.0, seconds).max() / 1e6)
"""


def machine_stall_ms(seconds: float = 10.0) -> float:
    """The longest a 1 ms SCHED_FIFO 80 sleeper woke late on any CPU over ``seconds``, with
    nothing of the project running (``rtctl profile``'s wake-up measure): what the machine itself
    stalls, which no daemon or rig could ride through."""
    procs = [subprocess.Popen([sys.executable, "-c", _PROBE, str(cpu), str(seconds)], stdout=subprocess.PIPE,
                              text=True) for cpu in sorted(os.sched_getaffinity(0))]
    return max(float(proc.communicate(timeout=seconds + 60)[0]) for proc in procs)


def _check(reply: dict[str, Any], what: str) -> None:
    if not reply.get("ok"):
        raise HarnessError(f"{what} refused: {reply.get('error')}")


def running_seconds(log: dict[str, np.ndarray], running: np.ndarray, rate_hz: float = 1000.0) -> float:
    """How long the loop ran RUNNING, by its deadline clock: a deadline the loop skipped after
    an overrun (``overrun_policy = "skip"``) has no row but was run through all the same
    (counting rows made a balanced run of 1102 overruns 'ran 58.8 s of 60')."""
    deadlines = log["deadline_ns"][running] if "deadline_ns" in log else np.zeros(0)
    if len(deadlines) > 1 and np.all(np.diff(deadlines) > 0):  # one arming: one clock
        return float(deadlines[-1] - deadlines[0]) * 1e-9 + 1.0 / rate_hz
    return float(np.count_nonzero(running)) / rate_hz


def judge(node: Node, rc: int, stdout: str, stderr: str, run_s: float) -> dict[str, Any]:
    """Balanced: the daemon ran RUNNING for the whole run without a fault, and the rig's own
    pendulum stayed inside the angle window from the release on."""
    out: dict[str, Any] = {"node": node.node_id, "placement": node.plan.describe(), "rc": rc, "balanced": False}
    try:
        summary = json.loads(stdout)
    except ValueError:
        out["verdict"] = f"no summary (exit {rc}): {stderr.strip().splitlines()[-1] if stderr.strip() else ''}"
        print(f"node {node.node_id}: the daemon's stderr, its end:\n" + "\n".join(stderr.splitlines()[-60:]))
        return out
    node.rig.stop()
    truth, rig_summary = node.rig.truth()
    log = load(summary["files"]["npz"])
    running = log["mode"] == 3
    ran_s = running_seconds(log, running)
    t = truth["sync_t"] - float(truth["release_t"]) if np.isfinite(truth["release_t"]) else np.zeros(0)
    theta = truth["sync_x"][t >= 0, 1] if len(t) else np.zeros(0)
    steady = theta[-int(min(len(theta), 20000)):] if len(theta) else theta
    fault = summary.get("fault")
    lateness = log["lateness_us"][np.isfinite(log["lateness_us"])]
    gaps = np.diff(truth["sync_t"]) if len(truth["sync_t"]) > 1 else np.zeros(1)
    counters = summary["counters"]
    out.update({
        "fault": None if fault is None else fault["reason"],
        "stall": summary.get("stall"),
        "ran_s": ran_s,
        "largest_abs_theta": float(np.max(np.abs(theta))) if len(theta) else math.nan,
        "rms_theta_last_20s": float(np.sqrt(np.mean(steady ** 2))) if len(steady) else math.nan,
        "lateness_p50_us": float(np.percentile(lateness, 50)) if len(lateness) else math.nan,
        "lateness_p99_us": float(np.percentile(lateness, 99)) if len(lateness) else math.nan,
        "lateness_max_us": float(np.max(lateness)) if len(lateness) else math.nan,
        "longest_sync_gap_ms": 1000 * float(np.max(gaps)),
        "sensors_missing": counters.get("sensors_missing"), "sensors_late": counters.get("sensors_late"),
        "overruns": counters.get("overruns"),
        "rig_turnaround_p99_us": rig_summary.get("run", {}).get("sync_turnaround_p99_us"),
        "rig_cpu_percent": rig_summary.get("run", {}).get("cpu_percent_of_one_core"),
    })
    out["balanced"] = (fault is None and ran_s >= run_s - 1.0 and len(theta) > 0
                       and out["largest_abs_theta"] < ANGLE_WINDOW_RAD)
    out["verdict"] = "balanced" if out["balanced"] else (f"FAULT: {out['fault']}" if fault else
                                                         f"ran {ran_s:.1f} s of {run_s:g}")
    return out


def _arm_and_start(nodes: list[Node]) -> None:
    """Arm both, a pause, start both. A node that tripped in between (a stall of the machine
    past its driver's watchdog while it waited ARMED) is left in its FAULT: the run goes on
    and the judge reports that trip, which the caller may try again, instead of this raising."""
    for node in nodes:
        _check_unless_tripped(send_command(node.socket, "arm"), f"node {node.node_id} arm")
    time.sleep(1.0)  # at human speed: the hands still hold the pendulums
    for node in nodes:
        _check_unless_tripped(send_command(node.socket, "start"), f"node {node.node_id} start")


def _check_unless_tripped(reply: dict[str, Any], what: str) -> None:
    if reply.get("mode") != "FAULT":
        _check(reply, what)


def _watch(nodes: list[Node], seconds: float, t0: float, say) -> None:
    """``seconds`` of running, each node's status every 5 s."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(min(5.0, max(0.0, end - time.monotonic())))
        for node in nodes:
            if node.daemon is not None and node.daemon.proc.poll() is None:
                status = send_command(node.socket, "status")
                node.statuses.append(status)
                say(f"node {node.node_id}: {time.monotonic() - t0:4.0f} s {status.get('mode')}"
                    + (f" ({status['fault']['reason']})" if status.get("fault") else ""))


DEMOTE_BEFORE_STOP = False  # --demote-before-stop: see main()


def _stop(node: Node, run_s: float) -> dict[str, Any]:
    if DEMOTE_BEFORE_STOP and node.daemon.proc.poll() is None:
        os.sched_setscheduler(node.daemon.proc.pid, os.SCHED_OTHER, os.sched_param(0))  # its main thread only
    node.daemon.signal(signal.SIGTERM)
    rc, stdout, stderr = node.daemon.wait()
    return judge(node, rc, stdout, stderr, run_s)


def placed_rig(plan: MachinePlan, rigs: str) -> MachinePlan:
    """``rigs``: "plan" as planned; "float" on every CPU (FIFO 70: the kernel moves it off a
    CPU a higher task holds); "own" on its own loop's CPU, below it."""
    if rigs == "float":
        return dataclasses.replace(plan, rig_cpus=plan.cpus)
    if rigs == "own":
        return dataclasses.replace(plan, rig_cpus=plan.loop_cpus)
    return plan


def run_two_rigs(root: Path, run_s: float = 60.0, second: Second = SECONDS["plan"], stagger_s: float = 0.0,
                 say=lambda text: None, rigs: str = "plan") -> list[dict[str, Any]]:
    """Both nodes balancing side by side for ``run_s``; each node's verdict and figures
    (``judge``). With ``stagger_s = 0`` both come up, are armed and started together;
    otherwise node 0 balances alone for ``stagger_s`` before node 1 comes up (start-up,
    arm, start beside a balancing neighbour) and again after node 1 stops (its shutdown
    beside it), ``run_s + 2 stagger_s`` in all."""
    root = Path(root).resolve()
    nodes: list[Node] = []
    try:
        plan0 = placed_rig(machine_plan(), rigs)
        say(f"node 0: {plan0.describe()}")
        nodes.append(start_node(root, 0, plan0, netns_pid=None, run_s=run_s + 2 * stagger_s))
        netns_pid = nodes[0].rig.info["netns_pid"]
        t0 = time.monotonic()
        if stagger_s > 0:
            _arm_and_start(nodes[:1])
            _watch(nodes, stagger_s, t0, say)
        # node 0's loop is real-time now: the plan sees it
        plan1 = placed_rig(machine_plan() if second.by_plan else plan0, rigs)
        say(f"node 1 ({second.name}): {plan1.describe()}")
        nodes.append(start_node(root, 1, plan1, netns_pid=netns_pid, run_s=run_s, second=second))
        _arm_and_start(nodes[1:] if stagger_s > 0 else nodes)
        _watch(nodes, run_s, t0, say)
        if stagger_s <= 0:
            for node in nodes:
                node.daemon.signal(signal.SIGTERM)
        results = {1: _stop(nodes[1], run_s)}
        _watch(nodes[:1], stagger_s, t0, say)
        results[0] = _stop(nodes[0], run_s + 2 * stagger_s)
        return [results[0], results[1]]
    finally:
        for node in nodes:
            if node.daemon is not None:
                node.daemon.signal()
            node.rig.stop()
        kill_leftovers()


def run_one_rig(root: Path, run_s: float = 60.0, rigs: str = "plan", say=lambda text: None) -> list[dict[str, Any]]:
    """Node 0 alone, ``run_s`` of balancing: the baseline beside which the pair is read."""
    root = Path(root).resolve()
    nodes: list[Node] = []
    try:
        plan = placed_rig(machine_plan(), rigs)
        say(f"node 0 alone: {plan.describe()}")
        nodes.append(start_node(root, 0, plan, netns_pid=None, run_s=run_s))
        _arm_and_start(nodes)
        _watch(nodes, run_s, time.monotonic(), say)
        return [_stop(nodes[0], run_s)]
    finally:
        for node in nodes:
            if node.daemon is not None:
                node.daemon.signal()
            node.rig.stop()
        kill_leftovers()


def format_results(results: list[dict[str, Any]]) -> str:
    rows = [("verdict", "verdict", "{}"), ("ran [s]", "ran_s", "{:.1f}"),
            ("largest |theta| [rad]", "largest_abs_theta", "{:.4f}"),
            ("RMS theta, last 20 s [rad]", "rms_theta_last_20s", "{:.2e}"),
            ("wake-up lateness p50 / p99 / max [us]", None, None),
            ("longest SYNC gap at the rig [ms]", "longest_sync_gap_ms", "{:.1f}"),
            ("SENSOR missing (late)", None, None), ("overruns", "overruns", "{}"),
            ("rig SYNC->SENSOR p99 [us]", "rig_turnaround_p99_us", "{:.0f}"),
            ("rig CPU [% of a core]", "rig_cpu_percent", "{:.0f}")]
    lines = []
    for label, key, spec in rows:
        cells = []
        for r in results:
            if label.startswith("wake-up"):
                cells.append(f"{r.get('lateness_p50_us', math.nan):.1f} / {r.get('lateness_p99_us', math.nan):.1f} / "
                             f"{r.get('lateness_max_us', math.nan):.0f}")
            elif label.startswith("SENSOR"):
                cells.append(f"{r.get('sensors_missing')} ({r.get('sensors_late')})")
            else:
                value = r.get(key)
                cells.append("-" if value is None else spec.format(value))
        lines.append(label.ljust(40) + "".join(c.ljust(26) for c in cells))
    for r in results:
        lines.append(f"node {r['node']}: {r['placement']}")
        if r.get("stall"):
            lines.append(f"node {r['node']} stall: {r['stall']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.two_rigs", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="balancing side by side")
    parser.add_argument("--second", choices=sorted(SECONDS), default="plan", help="how node 1's loop is placed")
    parser.add_argument("--stagger", type=float, default=0.0, metavar="S",
                        help="node 0 balances alone S seconds before node 1 comes up and after it stops")
    parser.add_argument("--rigs", choices=("plan", "float", "own"), default="plan",
                        help="the HIL rigs' CPUs: as planned, every CPU, or their own loop's")
    parser.add_argument("--demote-before-stop", action="store_true",
                        help="put each daemon's main thread at SCHED_OTHER just before its SIGTERM (what a "
                             "shutdown that leaves real-time first would do)")
    parser.add_argument("--alone", action="store_true", help="node 0 only (the baseline)")
    parser.add_argument("--out", default="/tmp/two-rigs", help="work directory (replaced)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    import shutil

    shutil.rmtree(args.out, ignore_errors=True)
    say = lambda text: print(f"two-rigs: {text}", file=sys.stderr, flush=True)  # noqa: E731
    steal0 = _steal_ticks()
    global DEMOTE_BEFORE_STOP
    DEMOTE_BEFORE_STOP = args.demote_before_stop
    if args.alone:
        results = run_one_rig(Path(args.out), args.seconds, args.rigs, say)
    else:
        results = run_two_rigs(Path(args.out), args.seconds, SECONDS[args.second], args.stagger, say, args.rigs)
    steal = (_steal_ticks() - steal0) / os.sysconf("SC_CLK_TCK")
    if args.json:
        print(json.dumps({"second": args.second, "stagger_s": args.stagger, "rigs": args.rigs, "alone": args.alone,
                          "demote_before_stop": args.demote_before_stop, "steal_s": steal, "results": results},
                         indent=1, default=str))
    else:
        print(format_results(results))
        print(f"steal time during the run: {steal:.2f} s (/proc/stat)")
    return 0 if all(r["balanced"] for r in results) else 1


def _steal_ticks() -> int:
    with open("/proc/stat") as f:
        return int(f.readline().split()[8])


if __name__ == "__main__":
    sys.exit(main())
