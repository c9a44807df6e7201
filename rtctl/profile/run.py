"""The whole profile: its parts in alternating blocks, their budgets, the result."""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from hdrh.histogram import HdrHistogram

from firmware_protocol.netns import enter_private_netns

from ..config import RigConfig, config_from_mapping
from ..runtime.realtime import GcGuard, apply_realtime, restore_scheduler
from .context import preemption_model, steal_ticks
from .kernel_cost import kernel_cost
from .roundtrip import WARMUP_CYCLES, Peer, interleaved_io
from .stats import finite, histogram_of, new_histogram, ratio, spread, summarize
from .wakeup import run_cyclictest, wakeup_lateness


# Rounds of alternating measurements: a baseline shares the background load of its subject.
BLOCKS = 8        # wake-up vs cyclictest (each cyclictest block is a process start)
IO_BLOCKS = 40    # raw ping-pong vs the loop: ~60 ms each at the default 10 s


class _Budget:
    """Wall time and CPU time spent in one kind of measurement, summed over its blocks."""

    def __init__(self) -> None:
        self.wall = self.cpu = 0.0

    def __enter__(self) -> "_Budget":
        self._w, self._c = time.monotonic(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall += time.monotonic() - self._w
        self.cpu += time.process_time() - self._c

    @property
    def cpu_percent(self) -> float | None:
        return None if self.wall <= 0 else 100.0 * self.cpu / self.wall


def _rt_settings(cfg: RigConfig) -> Any:
    """The daemon's RT settings, with the usual values where the config leaves one off."""
    return dataclasses.replace(cfg.realtime, sched_fifo_priority=cfg.realtime.sched_fifo_priority or 80,
                               timer_slack_ns=cfg.realtime.timer_slack_ns or 1,
                               mlockall=True, cpu_affinity=cfg.realtime.cpu_affinity or (os.cpu_count() - 1,),
                               cpu_dma_latency_us=max(cfg.realtime.cpu_dma_latency_us, 0))


def profile(cfg: RigConfig, *, rate_hz: float, duration_s: float, rt: bool, transport: str = "serial",
            target: str = "minimal", progress: Callable[[str, float], None] | None = None) -> dict[str, Any]:
    """Every figure of ``rtctl profile`` (see the module docstring); ``progress(what, fraction done)``.

    Time split: 10% wake-up without RT settings; 40% the loop's wake-up with RT settings
    (sleep, sleep-then-spin) alternating with cyclictest; 50% I/O, the raw ping-pong
    alternating with the control loop."""
    say = progress or (lambda what, done: None)
    tick_hz = os.sysconf("SC_CLK_TCK")
    ru0, steal0, t_start = resource.getrusage(resource.RUSAGE_SELF), steal_ticks(), time.monotonic()
    rt_cfg = _rt_settings(cfg)
    spin_us = cfg.loop.spin_us
    result: dict[str, Any] = {"rate_hz": rate_hz, "duration_s": duration_s, "wake": cfg.loop.wake,
                              "spin_us": spin_us, "rehearse": cfg.loop.rehearse}
    say("kernel", 0.0)
    result["kernel"] = kernel_cost(cfg)

    say("wake-up lateness without RT settings", 0.05)
    budgets = {name: _Budget() for name in ("plain", "sleep", "spin")}
    period_ns = 1e9 / rate_hz
    overruns = {name: 0 for name in budgets}

    def late(values_ns: np.ndarray, name: str) -> HdrHistogram:
        # a wake-up more than a period late is a deadline the loop would have missed
        overruns[name] += int(np.count_nonzero(values_ns > period_ns))
        return histogram_of(values_ns)

    with budgets["plain"]:
        plain = late(wakeup_lateness(rate_hz, 0.1 * duration_s), "plain")
    granted: dict[str, Any] = {}
    h_sleep, h_spin, h_cyc = new_histogram(), new_histogram(), new_histogram()
    h_cyc_halves = (new_histogram(), new_histogram())  # even and odd blocks: the baseline against itself
    cyclictest: dict[str, Any] = {}
    block_s = 0.4 * duration_s / (3 * BLOCKS) if rt else 0.4 * duration_s / (2 * BLOCKS)
    if rt:
        report = apply_realtime(rt_cfg)
        granted = {"granted": report.granted, "refused": report.refused}
    try:
        for b in range(BLOCKS):
            say("wake-up lateness with RT settings, and cyclictest" if rt else "cyclictest", 0.15 + 0.35 * b / BLOCKS)
            if rt:
                with GcGuard(rt_cfg.gc):
                    with budgets["sleep"]:
                        h_sleep.add(late(wakeup_lateness(rate_hz, block_s), "sleep"))
                    with budgets["spin"]:
                        h_spin.add(late(wakeup_lateness(rate_hz, block_s, spin_us=spin_us), "spin"))
            else:
                with budgets["plain"]:
                    plain.add(late(wakeup_lateness(rate_hz, block_s), "plain"))
            cyclictest, h = run_cyclictest(rate_hz, block_s, rt_cfg.sched_fifo_priority if rt else 0)
            if h is None:
                h_cyc = None
            elif h_cyc is not None:
                h_cyc.add(h)
                h_cyc_halves[b % 2].add(h)

        say("I/O: raw ping-pong and the control loop, alternating", 0.5)
        if transport == "udp_multicast":
            enter_private_netns()  # before any socket: the peer inherits the namespace
        with tempfile.TemporaryDirectory(prefix="rtctl-profile-") as tmp, \
                Peer(target, transport, cfg.rig.plant, Path(tmp)) as peer:
            io_cfg = config_from_mapping({
                "rig": {"plant": cfg.rig.plant}, "controller": {"gains": cfg.controller.gains},
                "transport": peer.link,
                "loop": {"rate_hz": rate_hz, "max_missed_sensors": 1000, "overrun_bucket_capacity": 1e6,
                         "wake": cfg.loop.wake, "spin_us": spin_us, "rehearse": cfg.loop.rehearse},
                "realtime": {"gc": rt_cfg.gc},
                "telemetry": {"path": str(Path(tmp) / "telemetry"), "ring_rows": int(0.5 * duration_s * rate_hz) + 1024},
            })
            peer.keep_off(rt_cfg.cpu_affinity if rt else ())
            done = iter(range(1, IO_BLOCKS + 1))
            io = interleaved_io(io_cfg, 0.5 * duration_s, IO_BLOCKS,
                                tick=lambda: say("I/O", 0.5 + 0.5 * next(done) / IO_BLOCKS))
            io_description = peer.description
    finally:
        if rt:
            restore_scheduler()
    result["wakeup_lateness_us"] = {"without_rt": summarize(plain),
                                    "with_rt_sleep": summarize(h_sleep) if rt else None,
                                    "with_rt_spin": summarize(h_spin) if rt else None}
    result["wakeup_cpu_percent"] = {name: b.cpu_percent for name, b in budgets.items() if b.wall > 0}
    result["wakeup_overruns"] = {name: overruns[name] for name, b in budgets.items() if b.wall > 0}
    result["cyclictest"] = {**cyclictest, "lateness_us": summarize(h_cyc)} if h_cyc is not None else cyclictest
    raw_ns = io["raw_ns"]
    h_raw = histogram_of(raw_ns[raw_ns >= 0])
    h_loop = histogram_of(finite(io["sync_to_command_ns"]))
    h_sensor = histogram_of(finite(io["sensor_ns"]))
    result["io_us"] = {"transport": io_description, "target": target, "blocks": IO_BLOCKS,
                       "sync_to_command": summarize(h_loop), "sync_to_sensor": summarize(h_sensor),
                       "raw_ping_pong": summarize(h_raw), "raw_missing": int(np.count_nonzero(raw_ns < 0)),
                       "overruns": io["overruns"], "sensor_missing": io["missing"],
                       "law_cycles": io["law_cycles"], "decided_on_read": io["decided_on_read"],
                       "loop_cycles": io["cycles"],
                       "warmup_cycles_per_block": WARMUP_CYCLES,
                       "warmup": {"sync_to_command": summarize(histogram_of(finite(io["sync_to_command_warmup_ns"]))),
                                  "raw_ping_pong": summarize(histogram_of(io["raw_warmup_ns"][io["raw_warmup_ns"] >= 0]))}}
    ru1, steal1 = resource.getrusage(resource.RUSAGE_SELF), steal_ticks()
    result["context"] = {
        "kernel": platform.release(), "preemption": preemption_model(), "python": platform.python_version(),
        "cpus": os.cpu_count(), "wall_s": time.monotonic() - t_start,
        "minor_page_faults": ru1.ru_minflt - ru0.ru_minflt, "major_page_faults": ru1.ru_majflt - ru0.ru_majflt,
        "voluntary_context_switches": ru1.ru_nvcsw - ru0.ru_nvcsw,
        "involuntary_context_switches": ru1.ru_nivcsw - ru0.ru_nivcsw,
        "steal_s": (steal1 - steal0) / tick_hz, "realtime": granted,
    }
    cyc = result["cyclictest"].get("lateness_us") or {}
    lateness = result["wakeup_lateness_us"]
    configured = lateness[f"with_rt_{cfg.loop.wake}"] if rt else lateness["without_rt"]
    result["ratios"] = {
        # the figure that counts: the wait the loop is configured with
        "wakeup_p99_vs_cyclictest": ratio(configured, cyc),
        "wakeup_p99_vs_cyclictest_sleep": ratio(lateness["with_rt_sleep"], cyc) if rt else None,
        "wakeup_p99_vs_cyclictest_spin": ratio(lateness["with_rt_spin"], cyc) if rt else None,
        "sync_to_command_p99_vs_raw_ping_pong": ratio(result["io_us"]["sync_to_command"], result["io_us"]["raw_ping_pong"]),
        "targets": {"wakeup_p99_vs_cyclictest": 1.2, "sync_to_command_p99_vs_raw_ping_pong": 1.3},
        # each baseline's even blocks against its odd ones, same run: how much of a ratio is noise
        "noise_floor": {
            "cyclictest_halves_p99_spread": spread(*(summarize(h) for h in h_cyc_halves)) if h_cyc is not None else None,
            "raw_ping_pong_halves_p99_spread": spread(*(summarize(histogram_of(r[r >= 0])) for r in io["raw_halves_ns"])),
        },
    }
    histograms = {f"wakeup rt {cfg.loop.wake}": h_spin if cfg.loop.wake == "spin" else h_sleep} if rt else {}
    if rt:
        histograms[f"wakeup rt {'sleep' if cfg.loop.wake == 'spin' else 'spin'}"] = \
            h_sleep if cfg.loop.wake == "spin" else h_spin
    histograms["wakeup no rt"] = plain
    if h_cyc is not None:
        histograms["cyclictest"] = h_cyc
    histograms.update({"sync_to_command": h_loop, "raw_ping_pong": h_raw})
    result["_histograms"] = histograms
    return result
