"""The safety supervisor: every check that stops the rig, and why.

Each check that trips leads to the same safe stop -- COMMAND 0, driver
disabled, a latched FAULT with the reason and the cycle it happened on -- and
only an explicit reset clears it. The loop asks :meth:`Supervisor.check` once
per cycle with the figures it already has; the supervisor allocates nothing on
the good path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_protocol import DriverState

from .config import RigConfig
from .layout import STATUS_NAMES, STATUS_OK


_FAULT, _ENABLED = int(DriverState.FAULT), int(DriverState.ENABLED)  # plain ints: compared every cycle


@dataclass(frozen=True)
class Fault:
    reason: str
    cycle: int


class Supervisor:
    """Latching checks over one run."""

    def __init__(self, cfg: RigConfig, x_index: int, theta_index: int) -> None:
        self.cart_limit = cfg.safety.cart_soft_limit_m
        self.angle_window = cfg.safety.angle_window_rad
        self.max_missed = cfg.loop.max_missed_sensors
        self.bucket_capacity = cfg.loop.overrun_bucket_capacity
        self.bucket_leak = cfg.loop.overrun_bucket_leak
        self.x_index = x_index
        self.theta_index = theta_index
        self.missed_in_a_row = 0
        self.bucket = 0.0
        self.fault: Fault | None = None

    def trip(self, reason: str, cycle: int) -> Fault:
        if self.fault is None:  # the first reason is the one that matters
            self.fault = Fault(reason, cycle)
        return self.fault

    def sensor(self, received: bool, cycle: int) -> Fault | None:
        """A SENSOR for this cycle arrived in time, or not."""
        self.missed_in_a_row = 0 if received else self.missed_in_a_row + 1
        if self.missed_in_a_row >= self.max_missed:
            return self.trip(f"SENSOR missing for {self.missed_in_a_row} cycles in a row", cycle)
        return None

    def overrun(self, overran: bool, cycle: int) -> Fault | None:
        """Leaky bucket of overruns (Orocos-style): occasional ones leak away, a run of them stops the rig."""
        self.bucket = max(0.0, self.bucket + (1.0 if overran else 0.0) - self.bucket_leak)
        if self.bucket >= self.bucket_capacity:
            return self.trip(f"overrun bucket full ({self.bucket_capacity:g}): the loop cannot hold its rate", cycle)
        return None

    def state(self, x: float, theta: float, kernel_status: int, balancing: bool, cycle: int) -> Fault | None:
        if not (math.isfinite(x) and math.isfinite(theta)):
            return self.trip("non-finite state estimate", cycle)
        if abs(x) > self.cart_limit:
            return self.trip(f"cart at {x:+.3f} m beyond the soft limit +-{self.cart_limit} m", cycle)
        if balancing and abs(theta) > self.angle_window:
            return self.trip(f"pendulum at {theta:+.3f} rad outside the window +-{self.angle_window} rad", cycle)
        if balancing and kernel_status != STATUS_OK:
            return self.trip(f"control kernel: {STATUS_NAMES.get(kernel_status, kernel_status)}", cycle)
        return None

    def driver(self, state: int, faults: str, expected_enabled: bool, cycle: int) -> Fault | None:
        """The driver's state from this cycle's SENSOR (a ``DriverState`` value)."""
        if state == _FAULT:
            return self.trip(f"driver fault: {faults or 'unspecified'}", cycle)
        if expected_enabled and state != _ENABLED:
            return self.trip(f"driver left ENABLED (now {DriverState(state).name})", cycle)
        return None

    def reset(self) -> None:
        self.fault = None
        self.missed_in_a_row = 0
        self.bucket = 0.0
