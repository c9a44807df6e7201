"""``rtctl bench ctl``: what one ``rtctl ctl --config RIG status`` costs, as a user meets it.

Each call is a fresh process (the console script, ``rtctl ctl --config rig.toml status``)
against a live control socket: the daemon's own :class:`ControlServer`, answering ``status``
with a reply of the daemon's shape (:func:`status_reply`), so only the client is measured.
The baseline, timed in the same run and alternating with it call by call so that both meet
the same load, is a fresh ``python -c pass``: the interpreter's own start-up, which no
client can beat. Both are printed with their ratio; nothing is asserted.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from .runtime.control_socket import ControlServer

DEFAULT_CALLS = 30
TARGET_S = 0.1  # a status answer within this, so that ``watch -n0.2 rtctl ctl status`` keeps up


def status_reply(mode: str = "RUNNING") -> dict[str, Any]:
    """A status reply with every key the daemon's ``Daemon.status`` gives (values made up)."""
    return {
        "ok": True, "mode": mode, "cycle": 12345, "plant": "cartpole", "controller": "backstepping",
        "fault": None, "faults": [],
        "driver": {"state": "ENABLED", "state_age_s": 0.001, "faults": [], "fault_cycles": {},
                   "version": "1.2", "encoders": None, "reintroduce": None},
        "stall": None,
        "counters": {"cycles": 12345, "overruns": 0, "skipped_deadlines": 0, "sensors_missing": 0,
                     "sensors_late": 0, "sensors_stale": 0, "crc_errors": 0, "malformed_frames": 0,
                     "estimator_pushes": 1, "estimator_outliers": 0},
        "reference_m": 0.0,
        "state": {"x": {"value": 0.001, "unit": "m"}, "theta": {"value": -0.0002, "unit": "rad"},
                  "x_dot": {"value": 0.0, "unit": "m/s"}, "theta_dot": {"value": 0.0, "unit": "rad/s"}},
        "catch_window": {"coordinate": "theta", "angle_rad": 0.2, "rate_rad_s": 2.0, "timeout_s": 30.0},
        "telemetry": None, "events": [],
    }


@contextlib.contextmanager
def status_server(path: str | Path, reply: Callable[[dict[str, Any]], dict[str, Any]] | None = None
                  ) -> Iterator[ControlServer]:
    """A live control socket at ``path`` (the daemon's server) answering every request with
    ``reply(request)`` (default: :func:`status_reply` for status, an ok for the rest)."""
    answer = reply or (lambda request: status_reply() if request.get("cmd") == "status"
                       else {"ok": True, "mode": "RUNNING"})

    async def handler(request: dict[str, Any], peer: dict[str, int] | None = None) -> dict[str, Any]:
        return answer(request)

    server = ControlServer(path, handler)
    server.start()
    try:
        yield server
    finally:
        server.close()


def rtctl_command() -> list[str]:
    """How a user starts rtctl: the console script beside this interpreter, else ``-m rtctl.cli``."""
    script = Path(sys.executable).parent / "rtctl"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "rtctl.cli"]


def _timed(argv: Sequence[str]) -> float:
    t0 = time.perf_counter()
    out = subprocess.run(argv, capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    if out.returncode != 0:
        last = (out.stderr.strip().splitlines() or ["no message"])[-1]
        raise RuntimeError(f"{' '.join(argv)} failed (exit {out.returncode}): {last}")
    return elapsed


def _figures(samples: list[float]) -> dict[str, float]:
    ordered = sorted(samples)
    return {"median_s": statistics.median(ordered), "p90_s": ordered[int(0.9 * (len(ordered) - 1))],
            "min_s": ordered[0], "max_s": ordered[-1]}


def run_ctl_bench(calls: int = DEFAULT_CALLS) -> dict[str, Any]:
    """``calls`` status calls in fresh processes against a live socket, each after a fresh
    ``python -c pass``; both timed, with the ratio of their medians."""
    with tempfile.TemporaryDirectory(prefix="rtctl-bench-ctl-") as work:
        config = Path(work) / "rig.toml"
        # a relative socket, resolved against the config's directory as the daemon does
        config.write_text('[daemon]\nsocket = "ctl.sock"\n')
        subject = [*rtctl_command(), "ctl", "--config", str(config), "status"]
        baseline = [sys.executable, "-c", "pass"]
        with status_server(Path(work) / "ctl.sock"):
            _timed(subject)  # one call first: the page cache warm, the path known to work
            base, ctl = [], []
            for _ in range(calls):
                base.append(_timed(baseline))
                ctl.append(_timed(subject))
    b, c = _figures(base), _figures(ctl)
    return {"calls": calls, "command": "rtctl ctl --config rig.toml status", "baseline": "python -c pass",
            "ctl": c, "python": b, "ratio_median": c["median_s"] / b["median_s"], "target_s": TARGET_S,
            "load_1min": os.getloadavg()[0]}


def format_ctl_bench(result: dict[str, Any]) -> str:
    """The two rows and their ratio."""
    def row(name: str, f: dict[str, float]) -> str:
        return (f"{name:<40} median {1e3 * f['median_s']:6.1f} ms  p90 {1e3 * f['p90_s']:6.1f} ms  "
                f"min {1e3 * f['min_s']:6.1f} ms  max {1e3 * f['max_s']:6.1f} ms")

    c = result["ctl"]
    return "\n".join([
        f"{result['calls']} calls each, fresh processes, alternating; load {result['load_1min']:.2f}",
        row(result["command"], c),
        row(f"baseline: {result['baseline']}", result["python"]),
        f"ratio (median) {result['ratio_median']:.2f}; target: a status within {1e3 * result['target_s']:.0f} ms "
        f"({'met' if c['median_s'] < result['target_s'] else 'not met'} at the median)",
    ])


if __name__ == "__main__":  # pragma: no cover
    print(format_ctl_bench(run_ctl_bench()))
