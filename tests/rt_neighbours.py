"""What a real-time neighbour costs: ``cyclictest`` at the loop's CPU and priority beside one
balancing rig (HIL rig + daemon, placed by :func:`rtctl.placement.machine_plan`), while it
balances and across its shutdown; and on the rig's CPU. By hand, for docs/several-rigs.md
(a wall-clock run: hold the lock):

    flock /tmp/rtctl-wallclock.lock .venv/bin/python -m tests.rt_neighbours

cyclictest's own figures (max latency, us) are printed as it gives them; nothing is judged.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rtctl.harness import DaemonProcess, RigProcess, daemon_config, kill_leftovers
from rtctl.placement import LOOP_PRIORITY, machine_plan
from rtctl.runtime.ctl import send_command


def cyclictest(cpu: int, priority: int, seconds: float) -> subprocess.Popen:
    """cyclictest -m -q -p PRIO -a CPU -i 1000 for ``seconds`` (its summary on stdout)."""
    return subprocess.Popen(["cyclictest", "-m", "-q", "-p", str(priority), "-a", str(cpu), "-t", "1", "-i", "1000",
                             "-D", f"{int(seconds)}s"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def summary_of(proc: subprocess.Popen) -> dict[str, int]:
    out, _ = proc.communicate(timeout=120)
    found = re.search(r"Min:\s*(\d+)\s+Act:\s*\d+\s+Avg:\s*(\d+)\s+Max:\s*(\d+)", out)
    if not found:
        raise RuntimeError(f"cyclictest said: {out.strip()[-300:]}")
    return {"min_us": int(found[1]), "avg_us": int(found[2]), "max_us": int(found[3])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.rt_neighbours", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=15.0, help="each cyclictest window")
    args = parser.parse_args(argv)
    if shutil.which("cyclictest") is None:
        print("cyclictest is not installed (apt-get install rt-tests)", file=sys.stderr)
        return 1
    plan = machine_plan()
    loop_cpu, rig_cpu = plan.loop_cpus[0], plan.rig_cpus[0]
    figures: dict[str, dict] = {"placement": {"text": plan.describe()}}
    figures["quiet, loop CPU"] = summary_of(cyclictest(loop_cpu, LOOP_PRIORITY, args.seconds))
    work = Path(tempfile.mkdtemp(prefix="rt-neighbours-"))
    rig = RigProcess(work, {"rig": {"plant": "cartpole", "initial": {"theta": 0.05}, "hold": "until_driven"},
                            "transport": {"kind": "serial"}}, duration_s=600, args=plan.rig_args())
    try:
        info = rig.wait_ready()
        sections = {**plan.loop_sections(), "controller": {"gains": "tuned"},
                    "daemon": {"driver_watchdog_ms": 60.0}}
        daemon = DaemonProcess(work, daemon_config(work, info, sections), "--json")
        daemon.wait_ready()
        sock = str(work / "rig.sock")
        for command in ("arm", "start"):
            send_command(sock, command)
        time.sleep(3.0)  # caught and balancing
        figures["beside the balancing loop, same CPU and priority"] = summary_of(
            cyclictest(loop_cpu, LOOP_PRIORITY, args.seconds))
        figures["beside the balancing loop, the rig's CPU"] = summary_of(
            cyclictest(rig_cpu, LOOP_PRIORITY, args.seconds))
        across = cyclictest(loop_cpu, LOOP_PRIORITY, args.seconds)
        time.sleep(args.seconds / 3)
        daemon.signal()
        rc, stdout, _ = daemon.wait()
        figures["across the daemon's shutdown, same CPU and priority"] = summary_of(across)
        figures["the run"] = {"rc": rc, "fault": json.loads(stdout).get("fault") if stdout.strip() else None}
    finally:
        rig.stop()
        kill_leftovers()
    for name, values in figures.items():
        print(f"{name:55s} {values}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
