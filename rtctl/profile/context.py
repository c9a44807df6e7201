"""What explains the figures: CPU steal time and the kernel's preemption model."""

from __future__ import annotations

import platform
from pathlib import Path


def steal_ticks() -> int:
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) if len(fields) > 8 else 0
    except OSError:
        return 0


def preemption_model() -> str:
    version = platform.version()
    for model in ("PREEMPT_RT", "PREEMPT_DYNAMIC", "PREEMPT"):
        if model in version:
            return model
    return "none (voluntary)"
