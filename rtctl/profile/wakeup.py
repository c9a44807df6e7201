"""Wake-up lateness at absolute deadlines (the loop's two waits) and cyclictest beside it."""

from __future__ import annotations

import re
import shutil
import subprocess
from typing import Any

import numpy as np
from hdrh.histogram import HdrHistogram

from ..runtime.realtime import monotonic_ns, sleep_until_ns, spin_until_ns
from .stats import new_histogram


def wakeup_lateness(rate_hz: float, duration_s: float,
                    spin_us: float | None = None) -> np.ndarray:
    """Lateness (ns) of each of ``duration_s x rate_hz`` wake-ups at absolute deadlines
    t0 + k dt: clock_nanosleep, or with ``spin_us`` the loop's sleep-then-spin
    (``loop.wake = "spin"``).

    A deadline already past at a wake-up is skipped, as cyclictest does (and the loop's
    ``overrun_policy = "skip"``): one stall is one late wake-up. Waking at every missed
    deadline instead would count a 10 ms host stall ten times at 1 kHz, against once in
    cyclictest's histogram, and that alone set the p99 of a ~1,300-sample block."""
    period = int(round(1e9 / rate_hz))
    n = max(1, int(duration_s * rate_hz))
    out = np.zeros(n, dtype=np.int64)
    deadline = monotonic_ns() + period
    spin_ns = None if spin_us is None else int(spin_us * 1000)
    for k in range(n):
        if spin_ns is None:
            sleep_until_ns(deadline)
        else:
            spin_until_ns(deadline, spin_ns)
        now = monotonic_ns()
        out[k] = now - deadline
        deadline += period
        while now > deadline:  # cyclictest: while (tsgreater(&now, &next)) next += interval
            deadline += period
    return out


CYCLICTEST_MISSING = "apt-get install rt-tests (Debian/Ubuntu) puts cyclictest on PATH"


def run_cyclictest(rate_hz: float, duration_s: float, rt_priority: int) -> tuple[dict[str, Any], HdrHistogram | None]:
    """One cyclictest run at the same interval (and SCHED_FIFO priority, 0 = none): its
    description and its latency histogram (None when cyclictest is missing or failed)."""
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"available": False, "how": CYCLICTEST_MISSING}, None
    interval_us = int(round(1e6 / rate_hz))
    loops = max(1, int(duration_s * rate_hz))
    cmd = [exe, "-m", "-q", "-i", str(interval_us), "-l", str(loops), "-h", "20000", "-t", "1"]
    if rt_priority:
        cmd += ["-p", str(rt_priority)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 30).stdout
    except (subprocess.TimeoutExpired, OSError) as exc:
        return {"available": True, "error": str(exc)}, None
    h = new_histogram()
    for line in out.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)\s*$", line)
        if m:
            value_us, count = int(m.group(1)), int(m.group(2))
            if count:
                h.record_value(max(1, value_us * 1000), count)
    return {"available": True, "command": " ".join(cmd)}, h
