"""What the runtime knows of the rig it drives, from the plant's declaration and the rig config.

The rig has two encoders and one motor (the DBC's SENSOR carries two counts, COMMAND one
input): the first channel (the wire's ``cart_counts``) reads the plant's actuated
coordinate, the second (``pend_counts``) its unactuated one, each scaled by its unit
(a coordinate in metres by ``encoders.cart_counts_per_m``, one in radians by
``encoders.pend_counts_per_rev``, the rule the HIL rig's encoders follow too). The
travel limit applies to the actuated coordinate when the plant declares one
(``Plant.state_limits``: the cart's rail), the angle window and the catch to the
unactuated one. Nothing in the loop names a plant or a coordinate: the cart-pole,
the crane, the Furuta pendulum and the inertia wheel run through the same code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import plants
from firmware_protocol.driver_rules import MOTOR_FORCE_LIMIT_N
from firmware_protocol.encoder_scales import units_per_count
from firmware_protocol.unwrap import CART_COUNT_BITS, PEND_COUNT_BITS
from plants.base import Plant

from ..config import RUNTIME_PLANTS, ConfigError, RigConfig


@dataclass(frozen=True)
class Channel:
    """One encoder channel: the coordinate it reads (index into q), units per count (sign
    included), counts at the plant's zero, the wire's bits."""

    coordinate: int
    name: str
    unit: str
    per_count: float
    offset: int
    bits: int

    @property
    def turn_counts(self) -> int:
        """Counts in one revolution for an angle (the first sample is judged modulo a turn),
        0 for a length."""
        return round(2.0 * math.pi / abs(self.per_count)) if self.unit == "rad" else 0

    @property
    def estimator_channel(self) -> tuple[int, float, int, int, int]:
        """What the estimator's unwrapper takes of this channel."""
        return self.coordinate, self.per_count, self.offset, self.bits, self.turn_counts


@dataclass(frozen=True)
class RigModel:
    """The rig as the loop drives it."""

    plant: Plant
    actuated: Channel              # the wire's first count (cart_counts)
    unactuated: Channel            # the wire's second (pend_counts)
    travel_limit: float            # |actuated| beyond this trips (inf: none declared)
    angle_window: float            # |unactuated| beyond this trips while balancing
    input_limit: float             # the motor's clamp, in the plant's input unit
    input_unit: str
    deadband: float = 0.0          # the motor's dead zone the COMMANDs step over (0: none)
    deadband_ramp: float = 0.0     # ... ramped in over |F| below this

    @property
    def resolution(self) -> list[float]:
        """Quantisation step of each coordinate (q order), for the estimator's design."""
        res = [0.0] * self.plant.n
        for channel in (self.actuated, self.unactuated):
            res[channel.coordinate] = abs(channel.per_count)
        return res

    def travel_window_counts(self, margin: float = 1.15) -> int:
        """The driver's SET_LIMITS window on the actuated channel: the soft limit with a
        margin, as wire counts (the whole 16-bit range when there is no limit)."""
        full = (1 << (self.actuated.bits - 1)) - 1
        if not math.isfinite(self.travel_limit):
            return full
        return min(int(self.travel_limit * margin / abs(self.actuated.per_count)), full)


def _per_count(unit: str, cfg: RigConfig, sign: int) -> float:
    try:
        return sign * units_per_count(unit, cart_counts_per_m=cfg.encoders.cart_counts_per_m,
                                      pend_counts_per_rev=cfg.encoders.pend_counts_per_rev)
    except ValueError as exc:
        raise ConfigError(f"rig.plant: {exc}") from None


def rig_model(cfg: RigConfig) -> RigModel:
    """The rig of ``cfg``: its plant's channels, limits and clamp; ConfigError naming the key
    when the plant cannot run on a two-encoder, one-motor rig or a limit does not fit."""
    if cfg.rig.plant not in RUNTIME_PLANTS:
        raise ConfigError(f"rig.plant: {cfg.rig.plant!r} cannot run on a rig of two encoders and one motor "
                          f"(choose {', '.join(RUNTIME_PLANTS)})")
    plant = plants.get(cfg.rig.plant)
    (act, a_unit), (un, u_unit) = plant.encoder_channels
    enc = cfg.encoders
    actuated = Channel(act, plant.q_names[act], a_unit, _per_count(a_unit, cfg, enc.cart_sign), 0, CART_COUNT_BITS)
    unactuated = Channel(un, plant.q_names[un], u_unit, _per_count(u_unit, cfg, enc.pend_sign),
                         enc.pend_offset_counts, PEND_COUNT_BITS)
    declared = plant.state_limits.get(actuated.name)
    travel = math.inf
    if declared is not None:
        travel = cfg.safety.travel_soft_limit
        if travel >= declared:
            raise ConfigError(f"safety.travel_soft_limit = {travel} must be inside {plant.name}'s travel limit "
                              f"+-{declared} {actuated.unit}")
    limit = cfg.controller.force_limit_n or (plant.input_limit[0] if plant.input_limit else MOTOR_FORCE_LIMIT_N)
    if cfg.controller.deadband_n >= limit:
        raise ConfigError(f"controller.deadband_n = {cfg.controller.deadband_n:g} must be below the input limit "
                          f"{limit:g} {plant.input_units[0]}: a dead zone that wide leaves the law no force")
    deadband = cfg.controller.deadband_n
    return RigModel(plant=plant, actuated=actuated, unactuated=unactuated, travel_limit=travel,
                    angle_window=cfg.safety.angle_window_rad, input_limit=float(limit),
                    input_unit=plant.input_units[0], deadband=deadband,
                    deadband_ramp=cfg.controller.deadband_ramp_n or deadband / 2)


def check_setpoint(model: RigModel, name: str, value: float) -> float:
    """A set point of the actuated coordinate the supervisor will accept, else ConfigError
    naming the coordinate and the limit."""
    channel = model.actuated
    if name != channel.name:
        raise ConfigError(f"set point {name}: only the actuated coordinate {channel.name} can be set")
    if not math.isfinite(value) or abs(value) >= model.travel_limit:
        raise ConfigError(f"set point {name} = {value!r} {channel.unit} is outside the soft limits "
                          f"+-{model.travel_limit} {channel.unit}")
    return float(value)
