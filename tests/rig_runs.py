"""Runs of the HIL rig and the daemon as real processes, for the acceptance tests.

Both benches use :mod:`rtctl.harness` (the same code ``rtctl demo`` runs): the rig is
``python -m hil``, the daemon ``python -m rtctl.cli daemon``, and the tests wait for
their readiness (the ready file, systemd's READY=1), never for a fixed time.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from rtctl.harness import DaemonProcess, RigProcess, daemon_config
from rtctl.placement import machine_plan
from rtctl.runtime.telemetry import TIMING_COLUMNS, load

PLAN = machine_plan()  # where the loop and the rig run on this machine (rtctl.placement)


def rig_doc(plant: str = "cartpole", *, initial: dict | None = None, lockstep: bool = False, hold: str = "until_driven",
            transport: str = "serial", faults: dict | None = None, scenario: list | None = None,
            rate_hz: float = 1000.0, **extra: dict) -> dict[str, Any]:
    rig: dict[str, Any] = {"plant": plant, "initial": initial if initial is not None else {"theta": 0.1}, "hold": hold}
    if hold != "none" and scenario:
        rig["scenario_clock"] = "release"
    if lockstep:
        rig.update(clock="lockstep", lockstep_rate_hz=rate_hz)
    doc: dict[str, Any] = {"rig": rig, **extra}
    doc["transport"] = {"kind": "serial"} if transport == "serial" else {"kind": "can", "interface": "udp_multicast"}
    if faults:
        doc["faults"] = faults
    if scenario:
        doc["scenario"] = scenario
    return doc


def daemon_sections(*, lockstep: bool = False, rate_hz: float = 1000.0, delay: int = 1, **sections: dict) -> dict:
    """The daemon's config sections: on the wall clock, the machine's placement and wait
    (what ``rtctl demo`` uses); in lockstep, no real-time settings at all (none needed)."""
    if lockstep:
        loop: dict = {"pacing": "lockstep", "max_missed_sensors": 50}
        base: dict[str, dict] = {}
    else:
        base = PLAN.loop_sections()
        loop = base.pop("loop")
    loop.update(rate_hz=rate_hz, sensor_delay_cycles=delay)
    out: dict[str, dict] = {**base, "loop": {**loop, **sections.pop("loop", {})},
                            "controller": {"gains": "tuned", "force_limit_n": 6.0},
                            "daemon": {"driver_watchdog_ms": 60.0}}
    for key, table in sections.items():
        out[key] = {**out.get(key, {}), **table}
    return out


REPO = Path(__file__).resolve().parent.parent


def shipped_examples(workdir: Path, hil_example: str, rig_example: str) -> tuple[dict, dict, Path]:
    """The shipped HIL rig example and daemon config as a user runs them, with only their
    machine-local paths (the pty, the socket, the telemetry) moved into ``workdir``:
    (the rig's document, the daemon's config table, the daemon's config file)."""
    import tomllib

    import tomli_w

    hil_doc = tomllib.loads((REPO / hil_example).read_text())
    rig_cfg = tomllib.loads((REPO / rig_example).read_text())
    if hil_doc["transport"].get("kind") == "serial":
        hil_doc["transport"]["serial_link"] = rig_cfg["transport"]["device"] = str(workdir / "ttyHIL0")
    rig_cfg["daemon"]["socket"] = str(workdir / "ctl" / "rtctl.sock")
    rig_cfg["telemetry"]["path"] = str(workdir / "runs")
    config = workdir / "rig.toml"
    config.write_text(tomli_w.dumps(rig_cfg))
    return hil_doc, rig_cfg, config


def start_rig(workdir: Path, doc: dict, duration_s: float, netns: bool = False) -> RigProcess:
    """The rig process; on the wall clock placed on the rig's CPUs (real-time if permitted)."""
    lockstep = doc.get("rig", {}).get("clock") == "lockstep"
    return RigProcess(workdir, doc, duration_s=duration_s, netns=netns,
                      preexec=None if lockstep else PLAN.rig_preexec())


def batch_run(workdir: Path, doc: dict, sections: dict, duration_s: float, *, netns: bool = False,
              extra_args: tuple[str, ...] = (), autostart: str = "start") -> tuple[dict, dict, dict]:
    """Rig + ``rtctl daemon --autostart [swingup] --duration S --no-socket --json``:
    (summary, telemetry, truth)."""
    workdir.mkdir(parents=True, exist_ok=True)
    rig = start_rig(workdir, doc, duration_s * 10 + 120, netns=netns)
    sections = {**sections, "rig": {"plant": doc["rig"]["plant"], **sections.get("rig", {})}}
    try:
        info = rig.wait_ready()
        config = daemon_config(workdir, info, sections)
        daemon = DaemonProcess(workdir, config, "--autostart", autostart, "--duration", str(duration_s), "--no-socket",
                               "--json",
                               *extra_args, netns_pid=info.get("netns_pid"))
        daemon.wait_ready()
        rc, stdout, stderr = daemon.wait(timeout_s=duration_s * 10 + 120)
    finally:
        rig.stop()
    assert rc in (0, 1), f"daemon exited {rc}: {stderr[-2000:]}"
    summary = json.loads(stdout)  # stdout is the JSON and nothing else
    truth, _ = rig.truth()
    return summary, load(summary["files"]["npz"]), truth


def control_columns(log: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The telemetry that is a function of the SENSORs and commands (not of wall-clock time)."""
    return {k: v for k, v in log.items() if k not in TIMING_COLUMNS and k != "sensor_latency_us"}


def since_release(truth: dict) -> np.ndarray:
    return truth["sync_t"] - float(truth["release_t"])


def motor_driven_after(truth: dict, t: float, h: float = 1e-4) -> int:
    """Internal steps after rig time ``t`` in which the power stage drove the motor (step log)."""
    after = truth["step_t"] > t + h
    if not after.any():
        raise AssertionError(f"the step log has no step after t = {t:.4f} s: nothing to judge")
    return int(np.sum(truth["step_mode"][after] == 1))
