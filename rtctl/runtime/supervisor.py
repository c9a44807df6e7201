"""The safety supervisor: every check that stops the rig, and why.

Each check that trips leads to the same safe stop -- COMMAND 0, driver
disabled, a latched FAULT with the reason and the cycle it happened on -- and
only an explicit reset clears it. The loop tells it each cycle whether the
SENSOR came and whether the cycle overran; the supervisor allocates nothing on
the good path. The per-cycle state and driver checks run in compiled code
(:mod:`rtctl.runtime.cycle_decision`), which reports a trip by its code; the reason is
worded here.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware_protocol import DriverState

from ..config import RigConfig
from ..controller.layout import STATUS_NAMES
from .decision_io import (TRIP_ANGLE_WINDOW, TRIP_CART_LIMIT, TRIP_DRIVER_FAULT, TRIP_DRIVER_NOT_ENABLED,
                          TRIP_KERNEL_STATUS, TRIP_NON_FINITE, TRIP_SWING_ANGLE, TRIP_SWING_RATE)
from .rig_model import RigModel


@dataclass(frozen=True)
class Fault:
    reason: str
    cycle: int


class Supervisor:
    """Latching checks over one run."""

    def __init__(self, cfg: RigConfig, rig: RigModel) -> None:
        self.rig = rig
        self.travel_limit = rig.travel_limit
        self.angle_window = rig.angle_window
        self.max_missed = cfg.loop.max_missed_sensors
        self.bucket_capacity = cfg.loop.overrun_bucket_capacity
        self.bucket_leak = cfg.loop.overrun_bucket_leak
        self.missed_in_a_row = 0
        self.bucket = 0.0
        self.fault: Fault | None = None
        self.history: list[Fault] = []  # every fault latched in this daemon's life, oldest first

    def trip(self, reason: str, cycle: int) -> Fault:
        if self.fault is None:  # the first reason is the one that matters
            self.fault = Fault(reason, cycle)
            self.history.append(self.fault)
            del self.history[:-100]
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

    def decision_trip(self, code: int, cycle: int, *, x: float, theta: float, kernel_status: int,
                      driver_state: int, driver_faults: str, theta_rate: float = float("nan"),
                      swing_bounds: tuple[float, float] = (float("nan"), float("nan"))) -> Fault:
        """Latch the check the compiled cycle decision reports as tripped (its ``TRIP_*``
        code, :mod:`rtctl.runtime.cycle_decision`), worded with the figures it tripped on."""
        if code == TRIP_DRIVER_FAULT:
            reason = f"driver fault: {driver_faults or 'unspecified'}"
        elif code == TRIP_DRIVER_NOT_ENABLED:
            reason = f"driver left ENABLED (now {DriverState(driver_state).name})"
        elif code == TRIP_NON_FINITE:
            reason = "non-finite state estimate"
        elif code == TRIP_CART_LIMIT:
            a = self.rig.actuated
            reason = f"{a.name} at {x:+.3f} {a.unit} beyond the soft limit +-{self.travel_limit} {a.unit}"
        elif code == TRIP_ANGLE_WINDOW:
            u = self.rig.unactuated
            reason = f"{u.name} at {theta:+.3f} {u.unit} outside the window +-{self.angle_window} {u.unit}"
        elif code == TRIP_SWING_RATE:
            u = self.rig.unactuated
            reason = (f"swinging: {u.name} moving at {theta_rate:+.2f} {u.unit}/s, faster than "
                      f"{swing_bounds[0]:.2f} {u.unit}/s (the swing overshot its energy)")
        elif code == TRIP_SWING_ANGLE:
            u = self.rig.unactuated
            reason = (f"swinging: {u.name} at {theta:+.2f} {u.unit}, more than {swing_bounds[1]:.2f} {u.unit} from "
                      f"upright (the pendulum is spinning)")
        elif code == TRIP_KERNEL_STATUS:
            reason = f"control kernel: {STATUS_NAMES.get(kernel_status, kernel_status)}"
        else:
            raise ValueError(f"no such trip code: {code}")
        return self.trip(reason, cycle)

    def reset(self) -> None:
        self.fault = None
        self.missed_in_a_row = 0
        self.bucket = 0.0
