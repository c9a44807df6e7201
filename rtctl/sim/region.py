"""How far a controller works: recoverable initial states, 2-D regions of attraction and
the distance to where psi vanishes, estimated by batches of compiled closed-loop runs.

A :class:`Scenario` fixes how a run is judged: control rate, plant integration
rate, transport delay, the estimator (``None`` = exact states; the digital case
has 2048-count encoders and the rig's Kalman filter, predicted over the delay as the
runtime does, started at the first reading at rest as the runtime restarts it at
arming), the state limits a run must never leave (the rig's cart travel) and the
tolerance it must settle into. With encoders a controller is judged against its own
quantisation floor (:func:`judged_scenario`): the limit cycle that a few counts of
quantisation cause at rest, which no gain choice removes. A controller designed with
its own estimator bandwidth (a controller file's ``[estimator] accel_noise``) is run
with it (:func:`scenario_for`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import functools

import numpy as np

from firmware_protocol.encoder_scales import DEFAULT_CART_COUNTS_PER_METRE, DEFAULT_PEND_COUNTS_PER_REV
from plants.base import Plant

from ..controller.estimate import KalmanDesign, design_kalman
from ..controller.kernel import Kernel
from .rollout import OUTCOME_CONVERGED, OUTCOME_NAMES, LoopSpec, rollout_batch

# the lab rig's encoders (firmware_protocol/encoder_scales.py says how they count)
PENDULUM_COUNTS_PER_REV = DEFAULT_PEND_COUNTS_PER_REV
CART_COUNTS_PER_METRE = DEFAULT_CART_COUNTS_PER_METRE


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    state_bound: np.ndarray
    tol: np.ndarray
    rate_hz: float = 1000.0
    internal_hz: float = 5000.0
    delay_steps: int = 0
    estimator: KalmanDesign | None = field(default=None, compare=False)
    estimator_start: str = "cold"
    accel_noise: float | None = None   # the Kalman filter's acceleration noise (its bandwidth)

    def describe(self) -> str:
        est = "exact states" if self.estimator is None else \
            (f"2048-count encoders + Kalman filter (acceleration noise {self.accel_noise:g}, started "
             f"{'at rest' if self.estimator_start == 'cold' else 'on the true state'}, predicted over the delay), "
             f"judged within {FLOOR_MARGIN:g}x the quantisation floor")
        return f"{self.name}: {self.rate_hz:g} Hz ZOH, {self.delay_steps} step(s) delay, {est}"


def encoder_resolution(plant: Plant) -> np.ndarray:
    """Quantisation step of each coordinate: 2048 counts/rev for angles, the cart encoder for lengths."""
    res = []
    for q in plant.q_names:
        unit = plant.state_units.get(q, "rad")
        res.append(1.0 / CART_COUNTS_PER_METRE if unit == "m" else 2.0 * np.pi / PENDULUM_COUNTS_PER_REV)
    return np.array(res)


def default_state_bound(plant: Plant) -> np.ndarray:
    """Limits a run must respect: the plant's own state limits (the rig's +-0.5 m rail for
    the cart plants). Elsewhere only a divergence guard: a wheel or an arm may turn many
    times on its way to rest, so an angle bound would call a converging run a failure."""
    bound = np.concatenate([np.full(plant.n, 1e3), np.full(plant.n, 1e4)])
    for i, q in enumerate(plant.q_names):
        if q in plant.state_limits:
            bound[i] = plant.state_limits[q]
    return bound


def default_tolerance(plant: Plant) -> np.ndarray:
    return np.concatenate([np.full(plant.n, 0.01), np.full(plant.n, 0.05)])


def exact_scenario(plant: Plant, duration_s: float | None = None) -> Scenario:
    return Scenario(name="exact", duration_s=duration_s or max(plant.book_duration_s, 10.0),
                    state_bound=default_state_bound(plant), tol=default_tolerance(plant))


def rig_accel_noise() -> float:
    """The rig's default Kalman acceleration noise (for a controller file that names none)."""
    from ..config import DEFAULT_ACCEL_NOISE

    return float(DEFAULT_ACCEL_NOISE)


@functools.lru_cache(maxsize=512)
def _kalman(plant: Plant, dt: float, resolution: tuple[float, ...], accel: float) -> KalmanDesign:
    return design_kalman(plant, dt, np.array(resolution), accel_noise=accel)


def snap_accel(accel: float) -> float:
    """The acceleration noise on a grid of 16 per decade (the filter designs are cached on
    disk per value: a search must not leave one file per candidate)."""
    return float(10.0 ** (round(16.0 * np.log10(accel)) / 16.0))


def kalman_for(plant: Plant, scenario: Scenario, accel: float | None) -> KalmanDesign:
    """The scenario's filter with acceleration noise ``accel`` (None: the scenario's own),
    snapped to :func:`snap_accel`'s grid."""
    if scenario.estimator is None:
        raise ValueError("an exact-state scenario has no estimator")
    a = scenario.accel_noise if accel is None else snap_accel(float(accel))
    return _kalman(plant, 1.0 / scenario.rate_hz, tuple(float(v) for v in scenario.estimator.resolution), a)


def scenario_for(plant: Plant, scenario: Scenario, accel: float | None) -> Scenario:
    """The scenario run with a controller's own estimator bandwidth (None: unchanged)."""
    if scenario.estimator is None or accel is None:
        return scenario
    return replace(scenario, estimator=kalman_for(plant, scenario, accel), accel_noise=snap_accel(float(accel)))


def digital_scenario(plant: Plant, duration_s: float | None = None, accel_noise: float | None = None,
                     estimator_start: str = "cold") -> Scenario:
    """1 kHz zero-order hold, 1 ms delay, 2048-count encoders and the rig's Kalman filter."""
    base = exact_scenario(plant, duration_s)
    accel = rig_accel_noise() if accel_noise is None else float(accel_noise)
    est = _kalman(plant, 1.0 / base.rate_hz, tuple(float(v) for v in encoder_resolution(plant)), accel)
    return replace(base, name="digital", delay_steps=1, estimator=est, accel_noise=accel,
                   estimator_start=estimator_start)


# The quantisation floor: encoders of finite resolution never let a high-gain loop come
# to rest; it settles into a small limit cycle whose size depends on the controller
# (measured: furuta, pendubot and the acrobot's LQR end within 0.3-4 mrad of upright,
# with 0.05-0.12 rad/s of velocity ripple, over the fixed 0.05 rad/s tolerance).
FLOOR_COUNTS = 3      # the floor run starts this many counts off the equilibrium in every coordinate
FLOOR_MARGIN = 2.0    # a run has converged when it stays within this multiple of the floor
# Residual motion larger than this is not a floor but a controller that does not hold the
# equilibrium with encoders (the inertia wheel's tuned law lets the wheel wander +-0.9 rad
# at 11 rad/s): judged by the fixed tolerance then.
FLOOR_CAP_POSITION = 0.05   # rad or m
FLOOR_CAP_VELOCITY = 1.0    # rad/s or m/s


def quantisation_floor(kernel: Kernel, buf: np.ndarray, scenario: Scenario,
                       params: np.ndarray | None = None) -> np.ndarray | None:
    """The residual motion quantisation alone causes this controller: the largest |x_i|
    over the second half of a run started FLOOR_COUNTS counts off the equilibrium
    (of the plant ``params``: default, the controller's model).

    None for a scenario with exact states, or when that run itself fails (leaves the
    state limits, diverges, psi): then there is no floor to settle into."""
    from .rollout import simulate

    if scenario.estimator is None:
        return None
    n = kernel.plant.n
    x0 = np.zeros(2 * n)
    x0[:n] = FLOOR_COUNTS * scenario.estimator.resolution
    run = simulate(kernel, buf, x0, duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                   internal_hz=scenario.internal_hz, delay_steps=scenario.delay_steps, estimator=scenario.estimator,
                   estimator_start=scenario.estimator_start, params=params)
    states = run.states
    expected = int(round(scenario.duration_s * scenario.rate_hz)) + 1
    if len(states) < expected or not np.all(np.isfinite(states)) or np.any(np.abs(states) > scenario.state_bound):
        return None
    return np.max(np.abs(states[len(states) // 2:]), axis=0)


def floor_within_caps(floor: np.ndarray) -> bool:
    """Whether a residual motion is small enough to count as a quantisation floor."""
    n = len(floor) // 2
    return bool(np.all(floor[:n] <= FLOOR_CAP_POSITION) and np.all(floor[n:] <= FLOOR_CAP_VELOCITY))


def judged_scenario(kernel: Kernel, buf: np.ndarray, scenario: Scenario,
                    params: np.ndarray | None = None) -> tuple[Scenario, np.ndarray | None]:
    """The scenario a controller is judged in, and its residual motion at rest: with
    encoders, the tolerance widens to FLOOR_MARGIN x the floor where that is larger (never
    narrower), if the floor is within the caps."""
    floor = quantisation_floor(kernel, buf, scenario, params)
    if floor is None or not floor_within_caps(floor):
        return scenario, floor
    return replace(scenario, tol=np.maximum(scenario.tol, FLOOR_MARGIN * floor)), floor


def outcomes(kernel: Kernel, buf: np.ndarray, x0s: np.ndarray, scenario: Scenario, stop_on_failure: bool = False) -> np.ndarray:
    return rollout_batch(kernel, buf, x0s, duration_s=scenario.duration_s, rate_hz=scenario.rate_hz,
                         internal_hz=scenario.internal_hz, delay_steps=scenario.delay_steps,
                         state_bound=scenario.state_bound, tol=scenario.tol, estimator=scenario.estimator,
                         stop_on_failure=stop_on_failure, estimator_start=scenario.estimator_start)


def spec_of(scenario: Scenario, **overrides) -> LoopSpec:
    """The compiled loops' spec of a scenario."""
    kw = dict(duration_s=scenario.duration_s, rate_hz=scenario.rate_hz, internal_hz=scenario.internal_hz,
              delay_steps=scenario.delay_steps, state_bound=scenario.state_bound, tol=scenario.tol,
              estimator=scenario.estimator, estimator_start=scenario.estimator_start)
    kw.update(overrides)
    return LoopSpec(**kw)


@dataclass(frozen=True)
class Recovery:
    """How far along a direction a controller recovers, and what stops it beyond."""

    scale: float                 # largest s with every s' <= s converged (0: not even the first)
    settle_s: float | None       # settling time at that s
    failure: str | None          # what happened at the next scale (None: all converged)
    failure_scale: float | None


def recovery(kernel: Kernel, buf: np.ndarray, direction: np.ndarray, scenario: Scenario,
             scales: np.ndarray) -> Recovery:
    """Walk the ascending ``scales`` of ``direction`` outwards until a run fails."""
    x0s = np.outer(scales, direction)
    out = outcomes(kernel, buf, x0s, scenario, stop_on_failure=True)
    ok = out[:, 0] == OUTCOME_CONVERGED
    first_bad = None if ok.all() else int(np.argmin(ok))
    failure = None if first_bad is None else OUTCOME_NAMES[int(out[first_bad, 0])]
    failure_scale = None if first_bad is None else float(scales[first_bad])
    if first_bad == 0:
        return Recovery(0.0, None, failure, failure_scale)
    last = len(ok) - 1 if first_bad is None else first_bad - 1
    return Recovery(float(scales[last]), float(out[last, 1]), failure, failure_scale)


def largest_recoverable_scale(kernel: Kernel, buf: np.ndarray, direction: np.ndarray, scenario: Scenario,
                              scales: np.ndarray) -> tuple[float, float | None]:
    """(largest recovered scale, settling time there): :func:`recovery` without the why."""
    r = recovery(kernel, buf, direction, scenario, scales)
    return r.scale, r.settle_s


def region_2d(kernel: Kernel, buf: np.ndarray, scenario: Scenario, index: int,
              q_values: np.ndarray, p_values: np.ndarray) -> np.ndarray:
    """Converged (True) on the grid of initial (q_index, q_index_dot), other states 0."""
    n = kernel.plant.n
    grid = np.zeros((len(q_values) * len(p_values), 2 * n))
    qq, pp = np.meshgrid(q_values, p_values, indexing="ij")
    grid[:, index] = qq.ravel()
    grid[:, n + index] = pp.ravel()
    from .rollout import COL_OUTCOME, batch_runs

    out = batch_runs(kernel, buf, grid, spec_of(scenario))[0]
    return (out[:, COL_OUTCOME] == OUTCOME_CONVERGED).reshape(len(q_values), len(p_values))


def psi_margin(kernel: Kernel, buf: np.ndarray, box: np.ndarray, *, rays: int = 256, samples: int = 200,
               seed: int = 0) -> dict:
    """Where det psi falls below the kernel's bound inside the box ``|x_i| <= box_i``.

    ``margin`` is the smallest fraction of the box, over random rays from the
    equilibrium, at which it happens (1.0: nowhere on the rays); ``axis_margin``
    the smallest |q1| on the first unactuated coordinate's axis (None: nowhere in
    the box); ``singular_fraction`` the share of uniform samples of the box."""
    L = kernel.layout
    if kernel.kind != "backstepping":
        return {"margin": 1.0, "axis_margin": None, "singular_fraction": 0.0, "worst_state": None}
    bound = buf[L.offset("psi_min")]
    rng = np.random.default_rng(seed)
    nx = 2 * kernel.plant.n
    dirs = rng.normal(size=(rays, nx))
    dirs /= np.max(np.abs(dirs), axis=1, keepdims=True)  # onto the box surface (box units)
    s = np.linspace(0.0, 1.0, samples + 1)[1:]
    X = (s[None, :, None] * dirs[:, None, :] * box[None, None, :]).reshape(-1, nx)
    det = np.zeros(len(X))
    kernel.module.psi_det_batch(buf, X, det)
    bad = (np.abs(det) < bound) | ~np.isfinite(det)
    bad = bad.reshape(rays, samples)
    first = np.where(bad.any(axis=1), bad.argmax(axis=1), samples)
    worst = int(np.argmin(first))
    margin = float(s[first[worst]] if first[worst] < samples else 1.0)
    worst_state = (margin * dirs[worst] * box).tolist() if margin < 1.0 else None
    i1 = kernel.plant.unactuated_index[0]
    axis = np.zeros((2 * samples, nx))
    axis[:samples, i1] = s * box[i1]
    axis[samples:, i1] = -s * box[i1]
    det_axis = np.zeros(2 * samples)
    kernel.module.psi_det_batch(buf, axis, det_axis)
    bad_axis = (np.abs(det_axis) < bound) | ~np.isfinite(det_axis)
    axis_margin = float(np.min(np.abs(axis[bad_axis, i1]))) if bad_axis.any() else None
    U = rng.uniform(-1.0, 1.0, (4096, nx)) * box
    det_u = np.zeros(len(U))
    kernel.module.psi_det_batch(buf, U, det_u)
    frac = float(np.mean((np.abs(det_u) < bound) | ~np.isfinite(det_u)))
    return {"margin": margin, "axis_margin": axis_margin, "singular_fraction": frac, "worst_state": worst_state}
