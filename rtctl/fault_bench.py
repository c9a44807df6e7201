"""``rtctl bench faults``: what the loop rides through on the wall clock, one fault at a time
and all together.

Each case is a real run: the HIL rig on a pty with the fault injected (seeded), the daemon
balancing the cart-pole at 1 kHz with the settings ``rtctl demo`` uses on this machine
(:mod:`rtctl.placement`), judged from the rig's ground truth. The figures are printed,
never asserted: they depend on the machine and its load, which the table prints too.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .harness import DaemonProcess, HarnessError, RigProcess, daemon_config
from .placement import machine_plan


@dataclass(frozen=True)
class FaultCase:
    name: str
    faults: dict[str, Any]
    delay_cycles: int = 1  # what the loop is told of the reply latency (loop.sensor_delay_cycles)


CASES: tuple[FaultCase, ...] = (
    FaultCase("none", {}),
    FaultCase("loss 5%", {"tx_loss_rate": 0.05}),
    FaultCase("delay 3 ms", {"latency_fixed_us": 3000.0}, delay_cycles=3),
    FaultCase("jitter 0-400 us", {"latency_jitter": "uniform", "latency_jitter_us": 400.0}),
    FaultCase("corruption 1%", {"corrupt_rate": 0.01}),
    FaultCase("all together", {"tx_loss_rate": 0.05, "latency_fixed_us": 3000.0, "latency_jitter": "uniform",
                               "latency_jitter_us": 400.0, "corrupt_rate": 0.01}, delay_cycles=3),
)


def run_case(case: FaultCase, duration_s: float, workdir: Path, seed: int = 1) -> dict[str, Any]:
    """One case: rig + daemon for ``duration_s`` of balancing; its figures."""
    plan = machine_plan()
    doc = {"rig": {"plant": "cartpole", "initial": {"theta": 0.05}, "hold": "until_driven"},
           "transport": {"kind": "serial"}, "faults": {"seed": seed, **case.faults}}
    sections = plan.loop_sections()
    sections["loop"].update(sensor_delay_cycles=case.delay_cycles)
    sections.update(controller={"gains": "tuned"}, daemon={"driver_watchdog_ms": 60.0})
    rig = RigProcess(workdir, doc, duration_s=duration_s + 120, preexec=plan.rig_preexec())
    try:
        info = rig.wait_ready()
        config = daemon_config(workdir, info, sections)
        daemon = DaemonProcess(workdir, config, "--autostart", "--duration", str(duration_s), "--no-socket", "--json")
        daemon.wait_ready()
        rc, stdout, stderr = daemon.wait(timeout_s=duration_s + 120)
    except HarnessError as exc:
        return {"case": case.name, "balanced": False, "verdict": str(exc)}
    finally:
        rig.stop()
    if not stdout.strip().startswith("{"):
        return {"case": case.name, "balanced": False, "verdict": f"daemon exited {rc}: {stderr.strip()[-300:]}"}
    summary = json.loads(stdout)
    with np.load(rig.truth_path) as f:
        sync_t, sync_x, release = f["sync_t"], f["sync_x"], float(f["release_t"])
    t = sync_t - release
    steady = t > 5.0
    theta = np.abs(sync_x[steady, 1]) if steady.any() else np.array([math.nan])
    c = summary["counters"]
    from .runtime.telemetry import load

    log = load(summary["files"]["npz"])
    lat = log["sensor_latency_us"][np.isfinite(log["sensor_latency_us"])]
    balanced = summary["fault"] is None and bool(steady.any()) and float(np.max(theta)) < 0.1
    return {"case": case.name, "balanced": balanced,
            "verdict": "balanced" if balanced else (summary["fault"] or {}).get("reason", "not balanced"),
            "seconds": float(t[-1]) if len(t) else 0.0, "rms_theta": float(np.sqrt(np.mean(theta ** 2))),
            "p99_abs_theta": float(np.percentile(theta, 99)), "cycles": c["cycles"],
            "missing": c["sensors_missing"], "late": c["sensors_late"], "stale": c["sensors_stale"],
            "crc_errors": c["crc_errors"], "malformed": c["malformed_frames"], "overruns": c["overruns"],
            "sensor_latency_p99_us": float(np.percentile(lat, 99)) if len(lat) else math.nan,
            "delay_cycles": case.delay_cycles}


def run_fault_bench(duration_s: float = 60.0, names: list[str] | None = None,
                    progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    cases = [c for c in CASES if names is None or c.name in names]
    root = Path(tempfile.mkdtemp(prefix="rtctl-bench-faults-"))
    load_before = os.getloadavg()[0]
    rows = []
    t0 = time.monotonic()
    try:
        for index, case in enumerate(cases):
            if progress:
                progress(f"{case.name} ({index + 1}/{len(cases)}, {duration_s:g} s)")
            work = root / f"case{index}"
            work.mkdir()
            rows.append(run_case(case, duration_s, work))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {"rows": rows, "duration_s": duration_s, "rate_hz": 1000.0, "placement": machine_plan().describe(),
            "loadavg_1min_before": load_before, "wall_s": time.monotonic() - t0, "python": sys.version.split()[0]}


def format_fault_bench(result: dict[str, Any]) -> str:
    heads = ("case", "D", "verdict", "RMS theta", "p99 |theta|", "missing", "late", "stale", "CRC", "overruns",
             "SENSOR p99")
    lines = ["  ".join(f"{h:>11}" if i else f"{h:<16}" for i, h in enumerate(heads))]
    for r in result["rows"]:
        if "rms_theta" not in r:
            lines.append(f"{r['case']:<16}  {'':>11}  {r['verdict']}")
            continue
        cells = (str(r["delay_cycles"]), "balanced" if r["balanced"] else "FAILED", f"{r['rms_theta']:.2e}",
                 f"{r['p99_abs_theta']:.4f}", str(r["missing"]), str(r["late"]), str(r["stale"]), str(r["crc_errors"]),
                 str(r["overruns"]), f"{r['sensor_latency_p99_us']:.0f} us")
        lines.append(f"{r['case']:<16}  " + "  ".join(f"{c:>11}" for c in cells))
        if not r["balanced"]:
            lines.append(f"{'':<16}  {r['verdict']}")
    lines.append(f"{result['duration_s']:g} s each at 1 kHz, cart-pole on the HIL rig over a pty; "
                 f"{result['placement']}; load {result['loadavg_1min_before']:.2f} before; "
                 f"{result['wall_s']:.0f} s in all. D: loop.sensor_delay_cycles")
    return "\n".join(lines)
