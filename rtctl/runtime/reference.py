"""Cart references: a set point, or a trajectory (step, square wave, smooth profile),
as in the book's section 4.6 where the cart tracked a trajectory while balancing.

Every reference is rate-limited (``rate_limit_m_s``): a step in the set point of
an underactuated plant is a kick to the pendulum, and the law's z1 only shifts
by the reference (its derivative is not fed forward), so the reference must move
slowly against the closed loop's bandwidth.
"""

from __future__ import annotations

import math

from ..config import ReferenceSection


class Reference:
    """The cart set point in metres at time ``t`` since the run started: ``peek(t)``
    gives it, rate-limited from the last one committed; ``commit`` moves there."""

    def __init__(self, cfg: ReferenceSection, dt: float) -> None:
        self.cfg = cfg
        self.dt = dt
        self.target = cfg.setpoint_m
        self.current = cfg.setpoint_m if cfg.kind == "setpoint" else 0.0
        self.max_step = cfg.rate_limit_m_s * dt

    def set_point(self, x: float) -> None:
        """Switch to a constant set point (from the control socket)."""
        self.cfg = ReferenceSection(**{**self.cfg.__dict__, "kind": "setpoint", "setpoint_m": x})
        self.target = x

    def _raw(self, t: float) -> float:
        c = self.cfg
        if c.kind == "setpoint":
            return self.target
        if t < c.start_s:
            return c.setpoint_m
        s = t - c.start_s
        if c.kind == "step":
            return c.setpoint_m + c.amplitude_m
        phase = (s % c.period_s) / c.period_s
        if c.kind == "square":
            return c.setpoint_m + (c.amplitude_m if phase < 0.5 else -c.amplitude_m)
        return c.setpoint_m + c.amplitude_m * math.sin(2.0 * math.pi * phase)  # smooth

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
