"""``rtctl hil --bench``: what the rig process costs at a 1 kHz SYNC rate and 10 kHz internal steps.

Three processes, as in use: the rig (``python -m hil``), a SYNC generator in
another process (``python -m hil.probe``: ENABLE, then SYNC and COMMAND every
millisecond on absolute deadlines), and this one, which only watches. The
rig's CPU use is read from ``/proc/<pid>/stat`` (user + system time) over the
generator's run; the rig's own summary adds its real-time factor (rig time /
wall time: 1.0 means it kept up) and how far it ever fell behind. The pure
integration speed (how many times faster than real time the compiled RK4
chunks run with nothing else to do) is measured in this process.

Figures only, never asserted: the machine is shared and noisy (host steal
time is reported beside them). Target: <= 25 % of one core.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import tomli_w

from .config import load_config
from .probe import wait_ready

TARGET_CPU_PERCENT = 25.0
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _process_cpu_s(pid: int) -> float:
    # Fields 14 and 15 of /proc/PID/stat (after the parenthesised name): utime, stime in clock ticks.
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS


def _steal_and_total_ticks() -> tuple[int, int]:
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    return values[7], sum(values)


def integration_speed(plant_name: str = "cartpole", internal_hz: float = 10_000.0, seconds: float = 2.0) -> float:
    """Rig seconds integrated per CPU second by the compiled chunks alone (1 ms chunks, driver on)."""
    import numpy as np

    import plants

    from . import stepper as st

    plant = plants.get(plant_name)
    stepper = st.PlantStepper(plant, np.array(plant.param_vector()), np.zeros(2 * plant.n), internal_hz)
    stepper.drive[st.MODE], stepper.drive[st.HARD], stepper.drive[st.SETPOINT] = st.DRIVE, 16.5, 0.1
    steps_per_ms = int(internal_hz / 1000)
    chunks = int(seconds * 1000)
    start = time.process_time()
    for _ in range(chunks):
        stepper.advance(steps_per_ms)
    return seconds / max(time.process_time() - start, 1e-9)


def _bench_config(config_path: str | None, transport: str, work: Path) -> Path:
    document = {}
    if config_path:
        load_config(config_path)  # validate first: errors name the key
        import tomllib

        document = tomllib.loads(Path(config_path).read_text())
    document.setdefault("rig", {})["internal_hz"] = 10_000.0
    document["transport"] = ({"kind": "serial"} if transport == "serial" else
                             {"kind": "can", "interface": "udp_multicast", "netns": True})
    document.pop("output", None)
    path = work / "bench.toml"
    path.write_text(tomli_w.dumps(document))
    load_config(path)
    return path


def run_bench(seconds: float = 10.0, transport: str = "auto", config_path: str | None = None,
              rate_hz: float = 1000.0) -> dict:
    """Run the three-process bench; return the figures (see :func:`format_bench`)."""
    from firmware_protocol.netns import private_netns_available

    if transport == "auto":
        available, _ = private_netns_available()
        transport = "udp_multicast" if available else "serial"
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        work = Path(tmp)
        config = _bench_config(config_path, transport, work)
        ready, summary_path, generator_out = work / "ready.json", work / "summary.json", work / "generator.json"
        rig = subprocess.Popen(
            [sys.executable, "-m", "hil", "-c", str(config), "--ready-file", str(ready), "--summary", str(summary_path),
             "--quiet", "--duration", str(seconds + 60.0)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )
        try:
            wait_ready(ready, 120.0, rig)
            time.sleep(0.5)  # let the rig settle into its idle pacing before measuring
            steal0, total0 = _steal_and_total_ticks()
            cpu0, wall0 = _process_cpu_s(rig.pid), time.monotonic()
            subprocess.run(
                [sys.executable, "-m", "hil.probe", "--ready-file", str(ready), "--rate", str(rate_hz),
                 "--seconds", str(seconds), "--force", "0.0", "--out", str(generator_out)],
                check=True, capture_output=True, text=True, timeout=seconds + 120.0,
            )
            cpu1, wall1 = _process_cpu_s(rig.pid), time.monotonic()
            steal1, total1 = _steal_and_total_ticks()
        finally:
            if rig.poll() is None:
                rig.send_signal(signal.SIGTERM)
            rig.wait(timeout=60)
        generator = json.loads(generator_out.read_text())
        summary = json.loads(summary_path.read_text())
    run = summary["run"]
    return {
        "transport": transport,
        "seconds": seconds,
        "sync_rate_hz": rate_hz,
        "internal_hz": summary["rig"]["internal_hz"],
        "plant": summary["rig"]["plant"],
        "rig_cpu_percent": 100.0 * (cpu1 - cpu0) / (wall1 - wall0),
        "target_cpu_percent": TARGET_CPU_PERCENT,
        "real_time_factor": run["real_time_factor"],
        "catch_up_max_steps": run["catch_up_max_steps"],
        "rig_turnaround_median_us": run.get("sync_turnaround_median_us"),
        "rig_turnaround_p99_us": run.get("sync_turnaround_p99_us"),
        "sync_to_sensor_median_us": generator.get("latency_median_us"),
        "sync_to_sensor_p99_us": generator.get("latency_p99_us"),
        "cycles": generator["cycles"],
        "sensors_received": generator["received"],
        "steal_percent": 100.0 * (steal1 - steal0) / max(total1 - total0, 1),
        "integration_speed_x_real_time": integration_speed(summary["rig"]["plant"]),
    }


def format_bench(result: dict) -> str:
    """Human-readable figures of :func:`run_bench`."""
    def us(value) -> str:
        return "-" if value is None else f"{value:.0f} us"

    return "\n".join([
        f"hil bench: {result['plant']} over {result['transport']}, SYNC + COMMAND at {result['sync_rate_hz']:g} Hz, "
        f"{result['internal_hz']:g} Hz internal RK4, {result['seconds']:g} s",
        f"  rig process CPU: {result['rig_cpu_percent']:.1f}% of one core (target <= {result['target_cpu_percent']:g}%)",
        f"  real-time factor: {result['real_time_factor']:.4f} (rig time / wall time; most steps caught up at once: "
        f"{result['catch_up_max_steps']})",
        f"  integration alone: {result['integration_speed_x_real_time']:.1f}x real time",
        f"  SYNC -> SENSOR at the host: median {us(result['sync_to_sensor_median_us'])}, "
        f"p99 {us(result['sync_to_sensor_p99_us'])}; inside the rig: median {us(result['rig_turnaround_median_us'])}, "
        f"p99 {us(result['rig_turnaround_p99_us'])}",
        f"  SENSORs received {result['sensors_received']} of {result['cycles']}; host steal time "
        f"{result['steal_percent']:.1f}% (noise on this VM)",
    ])
