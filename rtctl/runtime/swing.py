"""The runtime's swing-up: which law the rig config names, and when the command may start it.

Two laws run inside the cycle's compiled decision: the minimum-time plan tracked by a
time-varying LQR (when the swing-up file has one and ``swingup.method`` allows it), and
the energy law (:func:`rtctl.controller.swingup.swing_input`), which swings again
after a catch that failed, from wherever the pendulum is. This module works out their
constants once, at the loop's construction, and judges the ``swingup`` command's
precondition (the pendulum hanging nearly still) from the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plants.base import Plant

from ..config import ConfigError, RigConfig
from ..controller.gains import TUNED_DIR
from ..controller.swingup import (NO_BAND, CatchBand, SwingTrack, SwingupGains, load_catch_band, load_swing_track,
                                  load_swingup, pendulum_vector, wrap_angle)

# While swinging the pendulum may go this far from upright (a turn and a half: from
# hanging at +-pi, over the top once); further, it is spinning, and that trips.
SWING_ANGLE_LIMIT_RAD = 3.0 * math.pi
RATE_MARGIN = 1.5  # the default rate bound: this times the bottom rate at the target energy


@dataclass(frozen=True)
class SwingPlan:
    """What the decision needs of the swing-up, and where it came from."""

    path: str
    chain: str                 # the law the swing-up was tuned to hand over to
    gains: SwingupGains
    params: np.ndarray         # the pendulum's (I, G): inertia about its pivot, gravity moment
    force_limit: float
    rate_limit: float
    angle_limit: float
    budget_s: float
    retries: int
    track: SwingTrack | None = None  # the plan tracked from hanging (None: the energy law swings up)
    no_track: str = ""               # why the file's plan does not fit this rig ("" if it does, or none asked)
    band: CatchBand = NO_BAND        # the catch band the file gives the rig's controller (none: the window alone)

    @property
    def handover_rad(self) -> float:
        return self.gains.handover_rad

    @property
    def first_handover_rad(self) -> float:
        """The handover window of the first swing (the plan's, if it is tracked)."""
        return self.track.handover_rad if self.track is not None else self.gains.handover_rad


def swingup_path(spec: str, plant: Plant) -> Path:
    """The swing-up file ``swingup.gains`` names (``tuned``: the plant's shipped one)."""
    return TUNED_DIR / f"{plant.name}-swingup.toml" if spec == "tuned" else Path(spec)


def bottom_rate(gains: SwingupGains, pendulum: np.ndarray) -> float:
    """The pendulum's rate through the bottom with the swing's target energy (rad/s)."""
    inertia, moment = (float(v) for v in pendulum)
    deficit = 2.0 * moment
    return math.sqrt(2.0 * (gains.energy_target * deficit + deficit) / inertia)


def swing_plan(cfg: RigConfig, plant: Plant, force_limit: float, travel_limit: float) -> SwingPlan | None:
    """The swing-up the rig config names, or None; ConfigError names a file that is not one.
    ``force_limit`` and ``travel_limit``: the rig's clamp and soft limit (inf: none declared)."""
    spec = cfg.swingup.gains
    if not spec:
        return None
    path = swingup_path(spec, plant)
    if not path.is_file():
        raise ConfigError(f"swingup.gains: {path} not found (a file from rtctl tune {plant.name} --swingup, "
                          f"or 'tuned' for the shipped one)")
    try:
        gains = load_swingup(str(path))
    except ValueError as exc:
        raise ConfigError(f"swingup.gains: {exc}") from None
    import tomllib

    with open(path, "rb") as f:
        chain = str(tomllib.load(f)["swingup"].get("chain", ""))
    track, no_track = _track(cfg, path, force_limit, travel_limit)
    try:
        band = load_catch_band(str(path), cfg.controller.gains)
    except ValueError as exc:
        raise ConfigError(f"swingup.gains: {exc}") from None
    try:
        params = pendulum_vector(plant)
    except ValueError as exc:
        raise ConfigError(f"swingup.gains: {exc}: it cannot swing up") from None
    rate = cfg.swingup.rate_limit_rad_s or RATE_MARGIN * max(
        bottom_rate(gains, params), float(np.max(np.abs(track.rows[:, 3]))) if track is not None else 0.0)
    return SwingPlan(path=str(path), chain=chain, gains=gains, params=params, force_limit=force_limit,
                     rate_limit=rate, angle_limit=SWING_ANGLE_LIMIT_RAD, budget_s=cfg.swingup.budget_s,
                     retries=cfg.swingup.retries, track=track, no_track=no_track, band=band or NO_BAND)


def _track(cfg: RigConfig, path: Path, force_limit: float, travel_limit: float) -> tuple[SwingTrack | None, str]:
    """The plan to track, as ``swingup.method`` asks, and why there is none when ``auto``
    found one that does not fit this rig (its rate, clamp or travel); ConfigError when
    ``plan`` was asked for and there is none that fits."""
    method = cfg.swingup.method
    if method == "energy":
        return None, ""
    try:
        track = load_swing_track(str(path))
    except ValueError as exc:
        raise ConfigError(f"swingup.gains: {exc}") from None
    if track is None:
        why = f"{path} has no [swingup.plan]"
    elif abs(track.rate_hz - cfg.loop.rate_hz) > 1e-9:
        why = f"the plan is one row a cycle at {track.rate_hz:g} Hz and loop.rate_hz is {cfg.loop.rate_hz:g}"
    elif force_limit < track.force_limit_n - 1e-9:
        why = f"the plan uses up to {track.force_limit_n:g} N, beyond this rig's clamp of {force_limit:g}"
    elif travel_limit < track.travel_limit_m - 1e-9:
        why = (f"the plan was designed for |x| <= {track.travel_limit_m:g} m, beyond safety.travel_soft_limit = "
               f"{travel_limit:g}")
    else:
        return track, ""
    if method == "plan":
        raise ConfigError(f"swingup.method = 'plan': {why} (plan again for this rig with rtctl tune --swingup, "
                          f"or set swingup.method = 'energy')")
    return None, why


def not_hanging(theta: float, rate: float, cfg: RigConfig) -> str | None:
    """Why the pendulum at ``theta`` (from upright, unwrapped) moving at ``rate`` is not
    hanging still enough to swing up from, or None."""
    off = abs(wrap_angle(theta + math.pi))  # 0 when hanging, whichever turn
    if off > cfg.swingup.hanging_window_rad:
        return (f"the pendulum is {off:.2f} rad from hanging (at most {cfg.swingup.hanging_window_rad:g}: "
                f"swingup.hanging_window_rad)")
    if abs(rate) > cfg.swingup.hanging_rate_rad_s:
        return (f"the pendulum swings at {rate:+.2f} rad/s (at most {cfg.swingup.hanging_rate_rad_s:g}: "
                f"swingup.hanging_rate_rad_s)")
    return None
