"""The control loop's modes (their integer values also cross into compiled code)."""

from __future__ import annotations

import enum


class Mode(enum.IntEnum):
    """IDLE (no traffic) -> ARMED (cycling, force 0) -> CATCHING (waiting for the
    pendulum to enter the catch window) -> RUNNING (the law balances) -> STOPPED; any
    check that trips -> FAULT."""

    IDLE = 0
    ARMED = 1
    CATCHING = 2
    RUNNING = 3
    STOPPED = 4
    FAULT = 5
