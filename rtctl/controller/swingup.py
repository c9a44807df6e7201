"""Energy-pumping swing-up of a pendulum on a cart or an arm, handing over to the certified chain.

The pendulum's energy about its pivot, zero upright at rest,
``E = I w^2 / 2 + G (cos(theta) - 1)`` (theta from upright, ``w`` its rate, ``I`` the
inertia about the pivot and ``G`` the gravity moment of the plant's declaration
``Plant.pendulum``), changes through the actuated coordinate's acceleration ``a`` as
``dE/dt = I w c a + ...`` where ``c`` is the pendulum's acceleration per unit ``a`` (the
model's coupling: ``m l cos(theta) / I`` on the cart-pole, ``-m2 L1 l2 cos(theta) / I`` on
the Furuta arm). Asking for ``a = sat(k_e (E* - E) sign(w c), a_max) - k_x q - k_v p``
pumps the energy to the target ``E*`` (Astrom and Furuta) while a spring and damper keep
the cart under the rail, or the arm near its zero; the input that gives ``a`` is the
plant's own model solved for it (partial feedback linearisation: the model is affine in
the input, so two evaluations of its right-hand side give it), then clamped to the rig's
limit. The chain takes over when the angle, modulo a turn, is inside ``handover_rad``, the
pendulum has the energy to reach upright (``E >= 0``: a pendulum below it must be lifted
by the actuator, and the law carried the cart past the rail doing so) and, where the
swing-up file gives the chain a catch band, the angle a moment ahead is inside it (the
chain cannot stop a pendulum passing upright fast); a catch that fails goes back to
swinging.

This is the study of the law on the model (``swing_up``); the runtime mode uses the
same compiled functions, with the same model.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
from numba import njit

from plants.base import Plant

# The law's parameters, in this order in the compiled function's array
GAIN_NAMES = ("k_energy", "accel_max", "k_x", "k_v", "energy_target", "handover_rad")
# The pendulum's constants, in this order in the compiled functions' array (Plant.pendulum)
PENDULUM_NAMES = ("inertia", "moment")


@dataclass(frozen=True)
class SwingupGains:
    """``k_energy`` [actuated acceleration per J], ``accel_max`` [m/s^2 or rad/s^2], ``k_x``
    [1/s^2], ``k_v`` [1/s], ``energy_target`` as a fraction of the hanging pendulum's
    deficit ``2 G`` (a little above zero, so that the pendulum passes upright slowly rather
    than stopping short), ``handover_rad``: the angle modulo a turn inside which the chain
    takes over."""

    k_energy: float = 40.0
    accel_max: float = 3.0
    k_x: float = 6.0
    k_v: float = 3.0
    energy_target: float = 0.02
    handover_rad: float = 0.25

    def vector(self) -> np.ndarray:
        return np.array([getattr(self, name) for name in GAIN_NAMES], dtype=np.float64)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def pendulum_vector(plant: Plant) -> np.ndarray:
    """The plant's (I, G) as the compiled functions take them; ValueError if it has none."""
    return np.array(plant.pendulum_constants(), dtype=np.float64)


def wrap_angle(theta):
    """``theta`` (a number or an array) into [-pi, pi): the angle modulo a turn, zero upright."""
    return (theta + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True, nogil=True)
def pendulum_energy(theta, w, pendulum):
    """``E`` about the pivot, zero upright at rest (``pendulum`` = (I, G))."""
    return 0.5 * pendulum[0] * w * w + pendulum[1] * (math.cos(theta) - 1.0)


@njit(cache=True, nogil=True)
def handover_ready(wrapped, w, pendulum, handover_rad, lead_s, band_rad):
    """Whether the chain may take over: the angle modulo a turn (``wrapped``) inside the
    window, the pendulum with the energy to reach upright, and the angle predicted
    ``lead_s`` ahead within ``band_rad`` of upright (the chain's catch band: it cannot
    stop a pendulum that passes upright fast, nor one falling away)."""
    return (abs(wrapped) < handover_rad and abs(wrapped + lead_s * w) <= band_rad
            and pendulum_energy(wrapped, w, pendulum) >= 0.0)


@njit(cache=True, nogil=True)
def swing_input(q, p, theta, w, free, per_input, coupling, gains, pendulum, limit):
    """The clamped input of the energy law at the actuated coordinate ``q`` (rate ``p``) and
    the pendulum's ``theta`` (rate ``w``), from the model at that state: the actuated
    coordinate's acceleration with no input (``free``) and per unit input (``per_input``),
    the pendulum's per unit input (``coupling``)."""
    k_e, a_max, k_x, k_v, e_frac = gains[0], gains[1], gains[2], gains[3], gains[4]
    if not (per_input != 0.0 and math.isfinite(per_input) and math.isfinite(free)):
        return 0.0  # a model with no grip on the actuator here: no input, not a wild one
    target = e_frac * 2.0 * pendulum[1]
    # the energy's rate is w times the pendulum's acceleration, which a moves by coupling / per_input
    pump = w * coupling / per_input
    direction = 1.0 if pump >= 0.0 else -1.0  # at rest: a first push (nothing pumps a still pendulum)
    a = k_e * (target - pendulum_energy(theta, w, pendulum)) * direction
    if a > a_max:
        a = a_max
    elif a < -a_max:
        a = -a_max
    a -= k_x * q + k_v * p
    u = (a - free) / per_input
    if not math.isfinite(u):
        return 0.0
    if u > limit:
        u = limit
    elif u < -limit:
        u = -limit
    return u


@njit(cache=True, nogil=True)
def model_terms(rhs_free, rhs_unit, ia, iu, n):
    """(free, per_input, coupling) of :func:`swing_input` from the right-hand side at no
    input and at a unit input (``ia``, ``iu``: the actuated and the pendulum's coordinate)."""
    return rhs_free[n + ia], rhs_unit[n + ia] - rhs_free[n + ia], rhs_unit[n + iu] - rhs_free[n + iu]


def swingup_force(cp, P: np.ndarray, state: np.ndarray, gains: np.ndarray, pendulum: np.ndarray,
                  limit: float, ia: int = 0, iu: int = 1) -> float:
    """The energy law's clamped input at ``state`` (model order) on the compiled plant ``cp``."""
    n = len(state) // 2
    free, unit = np.empty(2 * n), np.empty(2 * n)
    cp.rhs(state, np.zeros(1), P, free)
    cp.rhs(state, np.ones(1), P, unit)
    f, per, c = model_terms(free, unit, ia, iu, n)
    return swing_input(state[ia], state[n + ia], state[iu], state[n + iu], f, per, c, gains, pendulum, limit)


def load_swingup(path: str) -> SwingupGains:
    """The gains of a file ``rtctl tune --swingup`` wrote; ValueError names what is wrong."""
    import tomllib

    try:
        with open(path, "rb") as f:
            table = tomllib.load(f).get("swingup")
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the swing-up file: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    if not isinstance(table, dict) or table.get("kind") != "energy":
        raise ValueError(f"{path}: no [swingup] table of kind 'energy'")
    missing = [name for name in GAIN_NAMES if name not in table]
    if missing:
        raise ValueError(f"{path}: [swingup] lacks {', '.join(missing)}")
    values = {name: table[name] for name in GAIN_NAMES}
    bad = [name for name, value in values.items()
           if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
           or value < 0.0]
    if bad:
        raise ValueError(f"{path}: [swingup] {bad[0]} must be a finite number >= 0, got {values[bad[0]]!r}")
    if not 0.0 < values["handover_rad"] < math.pi / 2:
        raise ValueError(f"{path}: [swingup] handover_rad must be in (0, pi/2), got {values['handover_rad']!r}")
    return SwingupGains(**{name: float(value) for name, value in values.items()})


# How far from its zero the actuated coordinate may always be for the plan to start (m or
# rad): the plan's room for feedback inside the travel limit is 0.04
START_TRAVEL = 0.02

# The columns of a tracked plan's row (rtctl.runtime.decision_io.PLAN_WIDTH of them)
TRACK_COLUMNS = ("x_ref", "theta_ref", "v_ref", "w_ref", "u_ff", "k_x", "k_theta", "k_v", "k_w")


@dataclass(frozen=True)
class SwingTrack:
    """A minimum-time plan for the runtime to track: one row a cycle at ``rate_hz``
    (:data:`TRACK_COLUMNS`; theta from the hanging start at pi), the last row upright at
    rest with the upright LQR's gain; designed within ``force_limit_n`` and
    ``travel_limit_m``; the chain takes over inside ``handover_rad``."""

    file: str
    rows: np.ndarray
    rate_hz: float
    handover_rad: float
    force_limit_n: float
    travel_limit_m: float
    horizon_s: float
    min_time_s: float
    rate_filter_ms: float
    # the start it was certified from: the pendulum within this angle of hanging, swinging
    # slower than this (a file without them: the cart-pole's 0.2 rad, 0.5 rad/s)
    start_swing_rad: float = 0.2
    start_rate_rad_s: float = 0.5

    @property
    def rate_alpha(self) -> float:
        """The weight of each new difference in the deviation's filtered rates (one a cycle)."""
        return 1.0 / (1.0 + self.rate_filter_ms * 1e-3 * self.rate_hz)

    def outside_start(self, theta: float, rate: float, actuated: float = 0.0, name: str = "x",
                      rig_travel: float = math.inf) -> str | None:
        """Why a pendulum at ``theta`` (from upright) moving at ``rate``, the actuated
        coordinate ``name`` at ``actuated``, is beyond the start the plan was certified from,
        or None. The plan runs shifted to where the cart (the arm) is: it may be off its zero
        by what the rig's travel limit ``rig_travel`` leaves beyond the plan's, and never less
        than START_TRAVEL."""
        room = max(START_TRAVEL, rig_travel - self.travel_limit_m)
        if abs(actuated) > room:
            return f"{name} = {actuated:+.3f}, beyond the {room:g} off its zero the plan may start from"
        off = abs(wrap_angle(theta + math.pi))
        if off > self.start_swing_rad or abs(rate) > self.start_rate_rad_s:
            return (f"the pendulum {off:.2f} rad from hanging at {rate:+.2f} rad/s, beyond the plan's start "
                    f"{self.start_swing_rad:g} rad, {self.start_rate_rad_s:g} rad/s")
        return None


def load_swing_track(path: str) -> SwingTrack | None:
    """The tracked plan a swing-up file names in its ``[swingup.plan]`` table (its rows in
    an ``.npz`` beside it), or None when it names none; ValueError names what is wrong."""
    import tomllib
    from pathlib import Path

    with open(path, "rb") as f:
        table = tomllib.load(f).get("swingup", {}).get("plan")
    if table is None:
        return None
    keys = ("file", "rate_hz", "handover_rad", "force_limit_n", "travel_limit_m", "horizon_s", "min_time_s",
            "rate_filter_ms")
    missing = [key for key in keys if key not in table]
    if missing:
        raise ValueError(f"{path}: [swingup.plan] lacks {', '.join(missing)}")
    rows_path = Path(path).parent / str(table["file"])
    try:
        with np.load(rows_path) as data:
            rows = np.array(data["rows"], dtype=np.float64)
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"{path}: [swingup.plan] file {rows_path}: cannot read its rows ({exc})") from None
    if rows.ndim != 2 or rows.shape[1] != len(TRACK_COLUMNS) or len(rows) < 2 or not np.all(np.isfinite(rows)):
        raise ValueError(f"{rows_path}: the plan's rows must be finite, {len(TRACK_COLUMNS)} columns "
                         f"({', '.join(TRACK_COLUMNS)}), not an array of shape {rows.shape}")
    numbers = {key: float(table[key]) for key in keys[1:]}
    for key in ("start_swing_rad", "start_rate_rad_s"):
        if key in table:
            numbers[key] = float(table[key])
            if not 0.0 <= numbers[key] < 10.0:
                raise ValueError(f"{path}: [swingup.plan] {key} must be in [0, 10), got {table[key]!r}")
    if not 0.0 < numbers["handover_rad"] < math.pi / 2:
        raise ValueError(f"{path}: [swingup.plan] handover_rad must be in (0, pi/2), got {numbers['handover_rad']!r}")
    return SwingTrack(file=str(rows_path), rows=rows, **numbers)


@dataclass(frozen=True)
class CatchBand:
    """The chain's catch band: it may take over only where the angle predicted ``lead_s``
    ahead is within ``band_rad`` of upright (fitted inside the chain's recovered region,
    :mod:`rtctl.design.catch_band`); ``NO_BAND`` leaves the window and the energy alone."""

    lead_s: float = 0.0
    band_rad: float = math.inf


NO_BAND = CatchBand()


def load_catch_band(path: str, controller: str) -> CatchBand | None:
    """The band a swing-up file gives the chain ``controller`` (the rig's
    ``controller.gains``) in ``[swingup.catch.<controller>]``, or None when it gives none;
    ValueError names what is wrong."""
    import tomllib

    with open(path, "rb") as f:
        table = tomllib.load(f).get("swingup", {}).get("catch", {}).get(controller)
    if table is None:
        return None
    try:
        lead, band = float(table["lead_s"]), float(table["band_rad"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: [swingup.catch.{controller}] needs numbers lead_s and band_rad") from None
    if not (0.0 <= lead < 2.0 and 0.0 < band < math.pi / 2):
        raise ValueError(f"{path}: [swingup.catch.{controller}] lead_s must be in [0, 2) s and band_rad in "
                         f"(0, pi/2), got {lead!r} and {band!r}")
    return CatchBand(lead, band)


@dataclass(frozen=True)
class SwingupRun:
    """A swing-up from one start: the handover (if any), the catch and the peaks."""

    caught: bool
    handover_s: float        # first handover (nan if none)
    caught_s: float          # when the final catch began (nan if none)
    settled_s: float         # from then on upright within settle_rad, the cart within 5 cm (nan if never)
    handovers: int           # the chain took over this many times
    peak_abs_x: float
    peak_abs_force: float
    t: np.ndarray
    states: np.ndarray       # (rows, 4): x, theta (unwrapped), v, w
    force: np.ndarray
    phase: np.ndarray        # 0 swinging, 1 the chain


def swing_up(plant: Plant, gains: SwingupGains, x0: np.ndarray, *, chain_step, chain_buffer: np.ndarray,
             chain_layout, duration_s: float = 20.0, rate_hz: float = 1000.0, substeps: int = 10,
             travel_limit_m: float = 0.42, force_limit_n: float = 6.0, max_handovers: int = 3,
             settle_rad: float = 0.05, hold_s: float = 4.0,
             swing_force: Callable[[int, np.ndarray], float] | None = None,
             band: CatchBand = NO_BAND, start_on_chain: bool = False) -> SwingupRun:
    """Simulate the swing and the chain on the plant's own compiled model (zero-order hold
    at ``rate_hz``). The chain sees the angle modulo a turn; it hands back to swinging if
    the wrapped angle leaves twice the handover window. The run ends ``hold_s`` after a
    handover that held, or at ``duration_s``. Caught: the chain holds to the end with the
    angle inside ``settle_rad`` over the last second and the cart inside the travel limit
    throughout. ``swing_force(k, x)`` replaces the energy law while swinging (step ``k``,
    the true state ``x``; the result is clamped), for other swing-up methods; ``band``: the
    chain's catch band at the handover. With ``start_on_chain`` the chain acts from the first
    step when the angle is within twice the handover window (a start near upright, as
    ``start`` does), swinging only if it falls."""
    from plants.numeric import compiled_plant

    cp = compiled_plant(plant)
    P = cp.params()
    work = cp.work()
    h = 1.0 / (rate_hz * substeps)
    rows = int(round(duration_s * rate_hz))
    x = np.array(x0, dtype=np.float64)
    tau = np.zeros(1)
    g = gains.vector()
    pendulum = pendulum_vector(plant)
    ia, iu, n = plant.actuated_index[0], plant.unactuated_index[0], plant.n
    if (ia, iu, n) != (0, 1, 2):
        raise ValueError(f"{plant.name}: the swing-up study is for one actuated coordinate and then the pendulum")
    L = chain_layout
    xs, ch = L.slice("x"), L.slice("chi")
    tau_slice = L.slice("tau")
    chi0 = chain_buffer[ch].copy()
    buf = chain_buffer.copy()
    states = np.empty((rows, 4))
    force = np.empty(rows)
    phase = np.zeros(rows, dtype=np.int8)
    chain, handovers, first, caught_at = False, 0, math.nan, math.nan
    if start_on_chain and abs(wrap_angle(x[iu])) <= 2.0 * gains.handover_rad:
        chain, handovers, first, caught_at = True, 1, 0.0, 0.0
    for k in range(rows):
        states[k] = x
        wrapped = wrap_angle(x[iu])
        if not chain and handovers < max_handovers and handover_ready(
                wrapped, x[n + iu], pendulum, gains.handover_rad, band.lead_s, band.band_rad):
            chain, handovers = True, handovers + 1
            buf[ch] = chi0
            first = k / rate_hz if math.isnan(first) else first
            caught_at = k / rate_hz
        elif chain and abs(wrapped) > 2.0 * gains.handover_rad:
            chain = False
        if chain:
            seen = x.copy()
            seen[iu] = wrapped
            buf[xs] = seen
            chain_step(buf)
            tau[0] = max(-force_limit_n, min(force_limit_n, buf[tau_slice][0]))
        elif swing_force is not None:
            tau[0] = max(-force_limit_n, min(force_limit_n, swing_force(k, x)))
        else:
            tau[0] = swingup_force(cp, P, x, g, pendulum, force_limit_n, ia, iu)
        force[k], phase[k] = tau[0], chain
        cp.rk4_hold(x, tau, P, h, substeps, work)
        if not np.all(np.isfinite(x)) or (chain and k / rate_hz - caught_at >= hold_s):
            states, force, phase = states[:k + 1], force[:k + 1], phase[:k + 1]
            break
    t = np.arange(len(force)) / rate_hz
    last = t >= t[-1] - 1.0
    settled = bool(chain and np.all(np.abs(wrap_angle(states[last, 1])) < settle_rad))
    within = bool(np.max(np.abs(states[:, 0])) <= travel_limit_m)
    return SwingupRun(caught=settled and within, handover_s=first, caught_s=caught_at if settled else math.nan,
                      settled_s=_settled_from(t, states, settle_rad) if settled else math.nan,
                      handovers=handovers, peak_abs_x=float(np.max(np.abs(states[:, 0]))),
                      peak_abs_force=float(np.max(np.abs(force))), t=t, states=states, force=force, phase=phase)


def _settled_from(t: np.ndarray, states: np.ndarray, settle_rad: float, cart_m: float = 0.05) -> float:
    """The time from which the angle (modulo a turn) stays within ``settle_rad`` and the
    cart within ``cart_m`` of the centre to the end of the run (nan if it never does)."""
    inside = (np.abs(wrap_angle(states[:, 1])) < settle_rad) & (np.abs(states[:, 0]) < cart_m)
    if not inside[-1]:
        return math.nan
    outside = np.flatnonzero(~inside)
    return float(t[outside[-1] + 1]) if len(outside) else float(t[0])
