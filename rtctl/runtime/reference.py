"""References of the actuated coordinate (the cart's position, the Furuta arm's angle, in
its unit): a set point, or a trajectory (step, square wave, smooth profile), as in the
book's section 4.6 where the cart tracked a trajectory while balancing.

Every reference is rate-limited (``rate_limit``): a step in the set point of
an underactuated plant is a kick to the pendulum, and the law's z1 only shifts
by the reference (its derivative is not fed forward), so the reference must move
slowly against the closed loop's bandwidth.
"""

from __future__ import annotations

import math
from dataclasses import replace

from ..config import ReferenceSection


class Reference:
    """The actuated coordinate's set point (its unit) at time ``t`` since the run started: ``peek(t)``
    gives it, rate-limited from the last one committed; ``commit`` moves there."""

    def __init__(self, cfg: ReferenceSection, dt: float) -> None:
        self.cfg = cfg
        self.dt = dt
        self.target = cfg.setpoint
        self.current = cfg.setpoint if cfg.kind == "setpoint" else 0.0
        self.max_step = cfg.rate_limit * dt

    def set_point(self, x: float) -> None:
        """Switch to a constant set point (from the control socket)."""
        self.cfg = replace(self.cfg, kind="setpoint", setpoint=x)
        self.target = x

    def _raw(self, t: float) -> float:
        c = self.cfg
        if c.kind == "setpoint":
            return self.target
        if t < c.start_s:
            return c.setpoint
        s = t - c.start_s
        if c.kind == "step":
            return c.setpoint + c.amplitude
        phase = (s % c.period_s) / c.period_s
        if c.kind == "square":
            return c.setpoint + (c.amplitude if phase < 0.5 else -c.amplitude)
        return c.setpoint + c.amplitude * math.sin(2.0 * math.pi * phase)  # smooth

    def peek(self, t: float) -> float:
        """The set point at ``t``, at most ``max_step`` from the current one, without
        moving the reference: the loop works it out while it waits for the SENSOR, and
        commits it only if the law ran."""
        delta = self._raw(t) - self.current
        if delta > self.max_step:
            delta = self.max_step
        elif delta < -self.max_step:
            delta = -self.max_step
        return self.current + delta

    def commit(self, value: float) -> None:
        """The reference has moved to ``value`` (one that ``peek`` gave)."""
        self.current = value
