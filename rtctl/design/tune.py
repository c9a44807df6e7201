"""``rtctl tune``: the search for a controller's parameters, one optimiser for the law and
its LQR peer, on the objective users care about.

The optimiser is scipy's differential evolution (seeded: a seed reproduces the run),
vectorised: each generation is one batch of compiled closed-loop runs, all candidates
from all initial states in parallel (:func:`rtctl.sim.rollout.batch_runs`), handed over in
chunks so that progress shows from the first evaluation. The budget is the number of
candidates evaluated, honoured exactly (population x generations).

Families (what a candidate is):

- ``law``: the block backstepping law, (K1, K2, log c1, log c2, log lambda, log width
  of the saturated actuated error in z1), each candidate screened on its linearisation
  first (the zero dynamics must be stable);
- ``lqr``: the LQR peer, log of the diagonal of Q (R fixed at Bryson's 1 / u_max^2, whose
  scale Q's already covers), the discrete Riccati solution at the control period.

In the digital scenario both add the estimator's one knob, log of the Kalman filter's
acceleration noise (its bandwidth): the estimator is part of a digital design.

Objectives (what is scored, the same for both families):

- ``region``: the share of a 2-D grid of initial (q1, q1_dot) recovered (the cart-pole's
  theta0 x theta_dot0), within the state limits;
- ``book``: the largest recovered multiple of the book's initial condition (bisection);
- ``swing``: from the book's condition, how soon the first unactuated coordinate stays
  within ``swing_tol`` (the crane's swing below 0.01 rad).

Constraints (penalties, each scaled by its threshold): settling from the probe (the
book's condition), RMS input at rest (the run from 3 counts off the equilibrium, second
half), the slowest closed-loop pole, the actuated coordinate's offset at the end of the
probe, the peak input from the probe. A small tie-break prefers faster, quieter designs
among those with the same score, and the law's search designs no worse than its LQR peer
on those figures (:func:`peer_excess`).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.optimize

from plants.base import Plant

from ..controller.gains import ChainGains, Gains, LqrGains, Stage
from ..controller.kernel import Kernel, load_kernel
from ..controller.linear import error_subsystem_eigs, linearise, zero_dynamics_eigs
from ..controller.lqr import design_lqr, lqr_from_weights
from ..sim.region import (FLOOR_COUNTS, FLOOR_MARGIN, Scenario, floor_within_caps, kalman_for, snap_accel)
from ..sim.rollout import (COL_FINAL, COL_OUTCOME, COL_PEAK, COL_RMS_REST, COL_SETTLE, COL_SWING, OUTCOME_CONVERGED,
                       LoopSpec, batch_runs)

ZERO_DYNAMICS_MARGIN = 0.05  # 1/s: candidates with slower (or unstable) zero dynamics are rejected
CHUNK = 8                    # candidates per compiled batch (progress is reported after each)


# -- what is scored ----------------------------------------------------------------------
@dataclass(frozen=True)
class Constraints:
    """Limits a design must respect; None: not constrained."""

    settle_s: float | None = None        # settling from the probe
    rms_input: float | None = None       # RMS input at rest (digital: the quantisation floor's)
    slowest_pole: float | None = None    # the largest real part of the linearised closed loop
    final_offset: float | None = None    # |actuated coordinate| at the end of the probe
    peak_input: float | None = None      # largest |input| from the probe

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass(frozen=True)
class Objective:
    kind: str                              # "region" | "book" | "swing"
    scenario: Scenario
    probe: np.ndarray                      # the settling probe's initial state (the book's)
    constraints: Constraints = field(default_factory=Constraints)
    index: int = 0                         # region: the coordinate of the grid
    q_values: np.ndarray | None = None
    p_values: np.ndarray | None = None
    symmetric: bool = False                # region: x -> -x symmetric plant (half the grid is run)
    direction: np.ndarray | None = None    # book: the direction scaled
    scale_hi: float = 4.0
    swing_index: int = -1                  # swing: the coordinate timed, within swing_tol
    swing_tol: float = 0.01
    internal_hz: float = 2000.0            # the search's plant integration (the certificate uses the scenario's)

    def walk_scales(self) -> np.ndarray:
        """The multiples of ``direction`` the book objective walks (all run in parallel)."""
        if self.scale_hi <= 1.5:
            return np.round(np.concatenate([[0.02, 0.05], np.arange(0.1, self.scale_hi + 1e-9, 0.025)]), 4)
        # the certificate's own walk steps 0.05 (BOOK_SCALES): 0.05 up to 1.2 (the book's condition
        # itself is on it), then coarser
        fine = np.arange(0.1, 1.2 + 1e-9, 0.05)
        coarse = np.arange(1.3, self.scale_hi + 1e-9, 0.1 if self.scale_hi <= 2.0 else 0.25)
        return np.round(np.concatenate([[0.02, 0.05], fine, coarse]), 4)

    def describe(self) -> str:
        if self.kind == "region":
            return (f"share of the {len(self.q_values)} x {len(self.p_values)} grid of initial (q, q_dot) "
                    f"[{self.q_values[0]:g}, {self.q_values[-1]:g}] x [{self.p_values[0]:g}, {self.p_values[-1]:g}] "
                    f"recovered in the {self.scenario.name} scenario")
        if self.kind == "book":
            return f"largest recovered multiple of the book's initial condition ({self.scenario.name})"
        return (f"time until the swing stays within {self.swing_tol:g} from the book's initial condition "
                f"({self.scenario.name})")


@dataclass
class Evaluation:
    """The figures of one candidate."""

    score: float                   # region share, book scale, or -swing time (larger is better)
    value: float                   # what the optimiser minimises
    settle_s: float | None
    rms_input: float
    slowest_pole: float
    final_offset: float
    peak_input: float
    swing_s: float | None
    violations: dict

    def as_dict(self) -> dict:
        return {"score": self.score, "settle_s": self.settle_s, "rms_input_at_rest": self.rms_input,
                "slowest_pole": self.slowest_pole, "final_offset": self.final_offset, "peak_input": self.peak_input,
                "swing_s": self.swing_s, "violations": self.violations}


# -- families ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Candidate:
    gains: Gains | LqrGains | None      # None: rejected before any run (unstable linearisation)
    accel_noise: float | None
    poles: np.ndarray


class Family:
    """A parametrised controller: bounds, a start, and theta -> (gains, estimator, poles)."""

    kind: str
    names: list[str]

    def bounds(self) -> list[tuple[float, float]]: ...

    def start(self) -> np.ndarray: ...

    def candidate(self, theta: np.ndarray) -> Candidate: ...


LOG_ACCEL = (math.log(3e-3), math.log(30.0))


class LawFamily(Family):
    """The law's gains. For one unactuated and one actuated coordinate the search runs on the
    law's linearised closed loop, the way the LQR peer's runs on its weights: the zero
    dynamics' characteristic polynomial s^2 + a1 s + a0 (log a0, log a1: always stable),
    solved for (K1, K2) by least squares from the start's gains, then c1, c2, lambda
    (the (chi, z1, z2) poles), the saturation's width, with ``output_bound`` the bound of
    the saturated h (what the unactuated state may ask of the actuated coordinate) and the
    filter's noise. Otherwise it runs on the entries of K1, K2 directly."""

    kind = "backstepping"

    def __init__(self, plant: Plant, start: Gains, *, digital: bool, saturation: bool = True,
                 accel0: float = 0.03, zero_dynamics_margin: float = ZERO_DYNAMICS_MARGIN,
                 poles: bool | None = None, output_bound: bool = False) -> None:
        self.plant, self.digital, self.saturation = plant, digital, saturation
        self.output_bound = output_bound
        self.margin = zero_dynamics_margin
        self.k = plant.n2 * plant.n1
        self.poles = (plant.n1 == 1 and plant.n2 == 1) if poles is None else poles
        self._start = start
        self._accel0 = accel0
        shape = ["log a0", "log a1"] if self.poles else \
            [f"K1_{i}" for i in range(self.k)] + [f"K2_{i}" for i in range(self.k)]
        self.names = shape + ["log c1", "log c2", "log lambda"] + self._knob_names()
        self._solved: dict[tuple, np.ndarray | None] = {}

    def _knob_names(self) -> list[str]:
        """The saturations' and the filter's coordinates, after the loop's own."""
        n2 = self.plant.n2
        return ([f"log width_{i}" for i in range(n2)] if self.saturation else []) \
            + ([f"log bound_{i}" for i in range(n2)] if self.output_bound else []) \
            + (["log accel_noise"] if self.digital else [])

    def _knob_bounds(self) -> list[tuple[float, float]]:
        n2 = self.plant.n2
        return ([(math.log(MIN_WIDTH), math.log(MAX_WIDTH))] * n2 if self.saturation else []) \
            + ([(math.log(MIN_BOUND), math.log(MAX_WIDTH))] * n2 if self.output_bound else []) \
            + ([LOG_ACCEL] if self.digital else [])

    def _knobs_of(self, g: Gains | None, accel: float) -> list[float]:
        """The knob coordinates of ``g`` (None: linear, no saturation) and the filter's noise."""
        n2 = self.plant.n2
        t: list[float] = []
        if self.saturation:
            t += _log_widths(g.sat_values(n2) if g is not None else (0.0,) * n2)
        if self.output_bound:
            t += _log_widths(g.hsat_values(n2) if g is not None else (0.0,) * n2)
        if self.digital:
            t.append(math.log(accel))
        return t

    def _saturations(self, knobs: np.ndarray) -> dict[str, tuple[float, ...]]:
        """``sat`` and ``hsat`` of Gains from the knob coordinates (after the loop's own)."""
        n2, at, out = self.plant.n2, 0, {}
        for key, on in (("sat", self.saturation), ("hsat", self.output_bound)):
            if on:
                out[key] = _inverse_widths(knobs[at:at + n2])
                at += n2
        return out

    @property
    def _nshape(self) -> int:
        return 2 if self.poles else 2 * self.k

    def _shape_of(self, g: Gains) -> np.ndarray:
        if not self.poles:
            return np.concatenate([np.ravel(g.K1), np.ravel(g.K2)])
        z = zero_dynamics_eigs(self.plant, np.asarray(g.K1), np.asarray(g.K2))
        c = np.real(np.poly(z))
        return np.log(np.maximum(c[1:][::-1], 1e-6))  # (log a0, log a1)

    def _pack(self, g: Gains, accel: float) -> np.ndarray:
        parts = [self._shape_of(g),
                 np.log([max(g.c1, 1e-6), max(g.c2, 1e-6), max(g.lam, LAMBDA_OFF / math.e)]),
                 self._knobs_of(g, accel)]
        return np.concatenate(parts)

    def bounds(self) -> list[tuple[float, float]]:
        t0 = self._pack(self._start, self._accel0)
        if self.poles:
            b = [(math.log(0.05), math.log(2e3)), (math.log(0.05), math.log(200.0))]
        else:
            spread = np.maximum(2.0 * np.abs(t0[: 2 * self.k]), 2.0)
            b = [(t - s, t + s) for t, s in zip(t0[: 2 * self.k], spread)]
        b += [(math.log(0.3), math.log(60.0))] * 2 + [(math.log(LAMBDA_OFF) - 1.0, math.log(30.0))]
        return b + self._knob_bounds()

    def start(self) -> np.ndarray:
        t0 = self._pack(self._start, self._accel0)
        lo, hi = np.array(self.bounds()).T
        return np.clip(t0, lo, hi)

    def _gains_K(self, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        p, k = self.plant, self.k
        if not self.poles:
            return shape[:k].reshape(p.n2, p.n1), shape[k:2 * k].reshape(p.n2, p.n1)
        key = tuple(np.round(shape, 10))
        if key not in self._solved:
            a0, a1 = np.exp(shape)
            x0 = np.concatenate([np.ravel(self._start.K1), np.ravel(self._start.K2)])

            def res(x: np.ndarray) -> np.ndarray:
                z = zero_dynamics_eigs(p, x[:1].reshape(1, 1), x[1:].reshape(1, 1))
                if len(z) != 2:
                    return np.full(2, 1e3)
                c = np.real(np.poly(z))
                return (c[1:] - [a1, a0]) / np.array([1.0 + a1, 1.0 + a0])

            sol = scipy.optimize.least_squares(res, x0, max_nfev=200, xtol=1e-12, ftol=1e-12)
            self._solved[key] = sol.x if float(np.max(np.abs(sol.fun))) < 1e-6 else None
        x = self._solved[key]
        return None if x is None else (x[:1].reshape(1, 1), x[1:].reshape(1, 1))

    def gains(self, theta: np.ndarray) -> Gains | None:
        s = self._nshape
        K = self._gains_K(theta[:s])
        if K is None:
            return None
        K1, K2 = K
        c1, c2, lam = np.exp(theta[s:s + 3])
        if lam < LAMBDA_OFF:
            lam = 0.0  # no integral action: chi leaves the law

        def rows(M: np.ndarray) -> tuple[tuple[float, ...], ...]:
            return tuple(tuple(float(v) for v in row) for row in M)

        return Gains(K1=rows(K1), K2=rows(K2), c1=float(c1), c2=float(c2), lam=float(lam), source="rtctl tune",
                     **self._saturations(theta[s + 3:]))

    def candidate(self, theta: np.ndarray) -> Candidate:
        g = self.gains(theta)
        accel = snap_accel(math.exp(theta[-1])) if self.digital else None
        if g is None:
            return Candidate(None, accel, np.array([1.0]))
        z = zero_dynamics_eigs(self.plant, np.asarray(g.K1), np.asarray(g.K2))
        if len(z) != 2 * self.plant.n1 or np.max(z.real) >= -self.margin:
            return Candidate(None, accel, z)
        return Candidate(g, accel, closed_loop_eigs(self.plant, g))


class WeightedLawFamily(LawFamily):
    """The law searched on the LQR peer's own coordinates: the weights Q (log of the
    diagonal, relative to Bryson's scales) define the linear closed loop the law's
    linearisation is placed on (its zero dynamics on two of the LQR(Q)'s poles, the
    (z1, z2) subsystem on the other two: s^2 + (c1 + c2) s + 1 + c1 c2), and the law adds its
    own knobs: integral action lambda, the saturation's width, the filter's noise. With
    lambda = 0 and no saturation its linearisation is the LQR(Q)'s; the search starts there
    from Bryson's weights, as the peer's does. One unactuated and one actuated coordinate."""

    def __init__(self, plant: Plant, input_limit: tuple[float, ...] | None, dt: float, start: Gains, *,
                 digital: bool, saturation: bool = True, accel0: float = 0.03, output_bound: bool = False) -> None:
        super().__init__(plant, start, digital=digital, saturation=saturation, accel0=accel0, poles=True,
                         output_bound=output_bound)
        from ..controller.lqr import default_state_scales

        self.input_limit, self.dt = input_limit, dt
        self.scales = default_state_scales(plant)
        self._lin = linearise(plant)
        n = plant.n
        self.names = [f"log q_{s}" for s in plant.state_names] + ["log p3 (chi's pole)"] + self._knob_names()
        self._nq = 2 * n

    def bounds(self) -> list[tuple[float, float]]:
        b = [(math.log(1e-4), math.log(1e4))] * self._nq + [(math.log(LAMBDA_OFF) - 1.0, math.log(30.0))]
        return b + self._knob_bounds()

    def start(self) -> np.ndarray:
        poles = np.linalg.eigvals(self._lin.A - self._lin.B @ np.asarray(
            lqr_from_weights(self.plant, 1.0 / self.scales ** 2, input_limit=self.input_limit, dt=self.dt).K))
        p3 = LAMBDA_OFF / math.e if _split_poles(poles) is not None else float(np.min(np.abs(poles)))
        return np.array([0.0] * self._nq + [math.log(p3)] + self._knobs_of(None, self._accel0))

    def from_peer(self, peer_theta: np.ndarray) -> np.ndarray:
        """The point of this family with the LQR peer's weights (and filter), no integral
        action and no saturation: the peer's linear closed loop (LqrFamily's coordinates)."""
        accel = math.exp(float(peer_theta[-1])) if self.digital else self._accel0
        return np.array(list(peer_theta[:self._nq]) + [math.log(LAMBDA_OFF / math.e)] + self._knobs_of(None, accel))

    def gains(self, theta: np.ndarray) -> Gains | None:
        p = self.plant
        try:
            lqr = lqr_from_weights(p, np.exp(theta[:self._nq]) / self.scales ** 2, input_limit=self.input_limit,
                                   dt=self.dt)
        except ValueError:
            return None
        poles = np.linalg.eigvals(self._lin.A - self._lin.B @ np.asarray(lqr.K))
        s = self._nq
        p3 = float(np.exp(theta[s]))  # the third (chi) pole of the error subsystem; below LAMBDA_OFF: none
        split = _split_poles(poles, None if p3 < LAMBDA_OFF else p3)
        if split is None:
            return None
        zd, (c1, c2, lam) = split
        shape = np.log(np.maximum(np.real(np.poly(zd))[1:][::-1], 1e-9))
        K = self._gains_K(shape)
        if K is None:
            return None
        K1, K2 = K
        return Gains(K1=((float(K1[0, 0]),),), K2=((float(K2[0, 0]),),), c1=float(c1), c2=float(c2), lam=lam,
                     source="rtctl tune", **self._saturations(theta[s + 1:]))


def _error_gains(err: np.ndarray, p3: float | None) -> tuple[float, float, float] | None:
    """(c1, c2, lambda) putting the (chi, z1, z2) subsystem's poles on the pair ``err`` (and
    -p3): with lambda = 0 s^2 + (c1 + c2) s + 1 + c1 c2 (a product > 1, an imaginary part
    <= 1); with the integrator s^3 + (c1 + c2) s^2 + (1 + c1 c2 + lambda) s + lambda c2, any
    pair for a suitable p3. None when it cannot."""
    if p3 is None:
        s, prod = float(-np.sum(err).real), float(np.prod(err).real)
        disc = s * s - 4.0 * (prod - 1.0)
        if not (s > 0 and prod > 1.0 and disc >= 0):
            return None
        c1 = 0.5 * (s - math.sqrt(disc))
        return (c1, 0.5 * (s + math.sqrt(disc)), 0.0) if c1 > 0 else None
    coeff = np.real(np.poly(np.concatenate([err, [-p3]])))  # 1, S1, S2, S3
    S1, S2, S3 = coeff[1:]
    # c1 = S1 - c2, lambda = S3 / c2, 1 + c1 c2 + lambda = S2  =>  -c2^3 + S1 c2^2 + (1 - S2) c2 + S3 = 0
    best = None
    for r in np.roots([-1.0, S1, 1.0 - S2, S3]):
        if abs(r.imag) > 1e-9 or r.real <= 0:
            continue
        c2 = float(r.real)
        c1, lam = S1 - c2, S3 / c2
        if c1 > 0 and lam > 0 and (best is None or c2 < best[1]):
            best = (float(c1), c2, float(lam))
    return best


def _split_poles(poles: np.ndarray, p3: float | None = None) -> tuple[np.ndarray, tuple] | None:
    """Two poles for the zero dynamics, two for the (z1, z2) subsystem (with -p3 for chi
    when given): the realisable conjugate-closed split with the zero dynamics on the
    slowest poles; (zero-dynamics pair, (c1, c2, lambda))."""
    p = np.sort_complex(np.asarray(poles, dtype=complex))
    if len(p) != 4:
        return None
    best = None
    for a in range(4):
        for b in range(a + 1, 4):
            zd = p[[a, b]]
            err = p[[i for i in range(4) if i not in (a, b)]]
            if not (abs(np.sum(zd).imag) < 1e-9 and abs(np.sum(err).imag) < 1e-9):
                continue
            gains = _error_gains(err, p3)
            if gains is None:
                continue
            key = float(np.max(np.abs(zd)))
            if best is None or key < best[0]:
                best = (key, zd, gains)
    return None if best is None else (best[1], best[2])


class ChainFamily(Family):
    """The first stage of a chain whose later stages are fixed: a law that needs no stable
    linearisation of its own (it only has to bring the state into the next stage's region)."""

    kind = "backstepping"

    def __init__(self, law: LawFamily, later: ChainGains, kernel: Kernel, accel_noise: float | None = None) -> None:
        """``law`` without the filter's noise: a chain shares the estimator of its final stage
        (``accel_noise``), fixed here."""
        self.law, self.later, self.kernel = law, later, kernel
        self.names = law.names
        self.accel = accel_noise
        self._final_poles = closed_loop_eigs(law.plant, later.final)

    def bounds(self) -> list[tuple[float, float]]:
        return self.law.bounds()

    def start(self) -> np.ndarray:
        return self.law.start()

    def candidate(self, theta: np.ndarray) -> Candidate:
        c = self.law.candidate(theta)
        if c.gains is None:
            return c
        probe = self.kernel.new_buffer(c.gains)
        first = Stage(gains=c.gains, rho=math.inf, P=self.later.stages[0].P,
                      psi_min=float(probe[self.kernel.layout.offset("psi_min")]))
        chain = ChainGains(stages=(first, *self.later.stages), hysteresis=self.later.hysteresis,
                           source="rtctl tune (chain)")
        return Candidate(chain, self.accel, self._final_poles)


LAMBDA_OFF = 1e-3  # below this the search's lambda is 0 (no integral action)
MIN_WIDTH, MAX_WIDTH = 0.02, 20.0  # the saturation's width (units of the actuated coordinate); MAX: linear
MIN_BOUND = 0.1  # the smallest bound of the saturated h searched (same units; MAX_WIDTH: linear)


def _log_widths(inverse: tuple[float, ...]) -> list[float]:
    """Search coordinates of saturations given as 1/width (0: linear, the widest searched)."""
    return [math.log(1.0 / v) if v > 1.0 / MAX_WIDTH else math.log(MAX_WIDTH) for v in inverse]


def _inverse_widths(log_widths: np.ndarray) -> tuple[float, ...]:
    """1/width of each saturation (0 at the widest: linear); () when all are linear."""
    inv = tuple(0.0 if w >= MAX_WIDTH * 0.999 else float(1.0 / w) for w in np.exp(log_widths))
    return inv if any(inv) else ()


class LqrFamily(Family):
    kind = "lqr"

    def __init__(self, plant: Plant, input_limit: tuple[float, ...] | None, dt: float, *, digital: bool,
                 start_rho: float = 1.0, accel0: float = 0.03) -> None:
        from ..controller.lqr import default_state_scales

        self.plant, self.input_limit, self.dt, self.digital = plant, input_limit, dt, digital
        self.scales = default_state_scales(plant)
        self._start_rho = start_rho
        self._accel0 = accel0
        self.names = [f"log q_{s}" for s in plant.state_names] + (["log accel_noise"] if digital else [])
        self._lin = linearise(plant)

    def bounds(self) -> list[tuple[float, float]]:
        return [(math.log(1e-4), math.log(1e4))] * (2 * self.plant.n) + ([LOG_ACCEL] if self.digital else [])

    def start(self) -> np.ndarray:
        t = [-math.log(self._start_rho)] * (2 * self.plant.n)
        return np.array(t + ([math.log(self._accel0)] if self.digital else []))

    def weights(self, theta: np.ndarray) -> np.ndarray:
        return np.exp(theta[: 2 * self.plant.n]) / self.scales ** 2

    def candidate(self, theta: np.ndarray) -> Candidate:
        accel = snap_accel(math.exp(theta[-1])) if self.digital else None
        try:
            g = lqr_from_weights(self.plant, self.weights(theta), input_limit=self.input_limit, dt=self.dt)
        except ValueError:
            return Candidate(None, accel, np.array([1.0]))
        poles = np.linalg.eigvals(self._lin.A - self._lin.B @ np.asarray(g.K))
        return Candidate(g, accel, poles)


# -- the evaluator -----------------------------------------------------------------------
@dataclass(frozen=True)
class TuneConfig:
    objective: Objective
    input_limit: tuple[float, ...] | None
    seed: int = 0
    budget: int = 240             # candidates evaluated by the search (the start included)


def min_budget(dim: int) -> int:
    """The smallest budget the search accepts: one population of MIN_POPULATION and one generation."""
    return 2 * MIN_POPULATION


MIN_POPULATION = 6


def population_plan(budget: int, dim: int) -> tuple[int, int]:
    """(population, generations after the first) with population x (generations + 1) <= budget."""
    if budget < min_budget(dim):
        raise ValueError(f"--budget must be at least {min_budget(dim)} (a population of {MIN_POPULATION} "
                         f"and one generation)")
    pop = int(np.clip(budget // 8, MIN_POPULATION, 6 * dim))
    return pop, max(1, budget // pop - 1)


class Evaluator:
    """Scores candidates of a family on an objective, in compiled batches."""

    def __init__(self, kernel: Kernel, family: Family, config: TuneConfig, reference: Evaluation | None = None) -> None:
        self.kernel, self.family, self.config = kernel, family, config
        self.reference = reference  # the peer's best: ties are broken towards designs no worse than it
        self.plant = kernel.plant
        obj = config.objective
        sc = obj.scenario
        self.spec = LoopSpec(duration_s=sc.duration_s, rate_hz=sc.rate_hz, internal_hz=obj.internal_hz,
                             delay_steps=sc.delay_steps, state_bound=sc.state_bound, tol=sc.tol,
                             estimator=sc.estimator, estimator_start=sc.estimator_start,
                             swing_index=obj.swing_index, swing_tol=obj.swing_tol)
        n = self.plant.n
        self.nx = 2 * n
        self.floor_x0 = None
        if sc.estimator is not None:
            self.floor_x0 = np.zeros(self.nx)
            self.floor_x0[:n] = FLOOR_COUNTS * sc.estimator.resolution
        self.grid = None
        if obj.kind == "region":
            qq, pp = np.meshgrid(obj.q_values, obj.p_values, indexing="ij")
            grid = np.zeros((qq.size, self.nx))
            grid[:, obj.index] = qq.ravel()
            grid[:, n + obj.index] = pp.ravel()
            self.weights = np.ones(len(grid))
            if obj.symmetric:  # x -> -x: run one of each mirrored pair, count it twice
                keep = []
                seen = set()
                for i, row in enumerate(grid):
                    key = tuple(np.round(row, 12))
                    mkey = tuple(np.round(-row, 12))
                    if mkey in seen:
                        continue
                    seen.add(key)
                    keep.append(i)
                self.weights = np.array([1.0 if np.allclose(grid[i], -grid[i]) else 2.0 for i in keep])
                grid = grid[keep]
            self.grid = grid
        self.evaluations = 0
        self.runs = 0

    def _kalman(self, accel: float | None):
        sc = self.config.objective.scenario
        if sc.estimator is None:
            return None
        return kalman_for(self.plant, sc, accel)

    def evaluate(self, thetas: np.ndarray) -> list[Evaluation]:
        """Figures of each row of thetas (one compiled batch per pass)."""
        cands = [self.family.candidate(t) for t in thetas]
        self.evaluations += len(cands)
        live = [i for i, c in enumerate(cands) if c.gains is not None]
        results: list[Evaluation | None] = [None] * len(cands)
        for i, c in enumerate(cands):
            if c.gains is None:
                results[i] = Evaluation(score=0.0, value=10.0, settle_s=None, rms_input=math.inf,
                                        slowest_pole=float(np.max(np.real(c.poles))), final_offset=math.inf,
                                        peak_input=math.inf, swing_s=None, violations={"linearly unstable": True})
        if not live:
            return results  # type: ignore[return-value]
        obj, sc = self.config.objective, self.config.objective.scenario
        bufs = np.stack([self.kernel.new_buffer(cands[i].gains, input_limit=self.config.input_limit) for i in live])
        filters = [self._kalman(cands[i].accel_noise) for i in live]
        Ls = None if any(f is None for f in filters) else filters
        # pass 1 (digital): the floor, the residual motion at rest from 3 counts off, and the RMS input there
        tols = np.tile(sc.tol, (len(live), 1))
        rms = np.zeros(len(live))
        if self.floor_x0 is not None:
            first = batch_runs(self.kernel, bufs, self.floor_x0[None, :], self.spec, filters=Ls)[:, 0]
            self.runs += len(live)
            for b in range(len(live)):
                row = first[b]
                floor = row[COL_FINAL + self.nx:COL_FINAL + 2 * self.nx]
                rms[b] = row[COL_RMS_REST] if row[COL_OUTCOME] in (OUTCOME_CONVERGED, 1) else math.inf
                if math.isfinite(rms[b]) and floor_within_caps(floor):
                    tols[b] = np.maximum(sc.tol, FLOOR_MARGIN * floor)
        # the probe, judged against each candidate's own floor
        probe = batch_runs(self.kernel, bufs, obj.probe[None, :], self.spec, tols=tols, filters=Ls)[:, 0]
        self.runs += len(live)
        if obj.kind == "region":
            out = batch_runs(self.kernel, bufs, self.grid, self.spec, tols=tols, filters=Ls)
            self.runs += out.shape[0] * out.shape[1]
            ok = out[:, :, COL_OUTCOME] == OUTCOME_CONVERGED
            scores = (ok * self.weights).sum(axis=1) / self.weights.sum()
        elif obj.kind == "book":
            # the walk of the certificate: the largest scale with every smaller one recovered
            scales = obj.walk_scales()
            out = batch_runs(self.kernel, bufs, np.outer(scales, obj.direction), self.spec, tols=tols,
                             filters=Ls)
            self.runs += out.shape[0] * out.shape[1]
            ok = out[:, :, COL_OUTCOME] == OUTCOME_CONVERGED
            first_bad = np.where(ok.all(axis=1), len(scales), np.argmin(ok, axis=1))
            scores = np.where(first_bad > 0, scales[np.maximum(first_bad - 1, 0)], 0.0)
        else:
            conv = probe[:, COL_OUTCOME] == OUTCOME_CONVERGED
            swing = probe[:, COL_SWING] / sc.rate_hz
            scores = np.where(conv, -swing, -sc.duration_s * 2)
        ia = self.plant.actuated_index[0]
        for b, i in enumerate(live):
            c = cands[i]
            row = probe[b]
            conv = row[COL_OUTCOME] == OUTCOME_CONVERGED
            settle = float(row[COL_SETTLE] / sc.rate_hz) if conv else None
            swing = float(row[COL_SWING] / sc.rate_hz) if conv else None
            offset = float(abs(row[COL_FINAL + ia]))
            peak = float(row[COL_PEAK])
            pole = float(np.max(np.real(c.poles)))
            results[i] = self._value(float(scores[b]), settle, float(rms[b]), pole, offset, peak, swing)
        return results  # type: ignore[return-value]

    def _value(self, score, settle, rms, pole, offset, peak, swing) -> Evaluation:
        con = self.config.objective.constraints
        dur = self.config.objective.scenario.duration_s
        viol: dict[str, float] = {}
        if con.settle_s is not None:
            s = dur * 1.5 if settle is None else settle
            if s > con.settle_s:
                viol["settle_s"] = (s - con.settle_s) / con.settle_s
        if con.rms_input is not None and not (rms <= con.rms_input):
            viol["rms_input"] = min((rms - con.rms_input) / con.rms_input, 10.0) if math.isfinite(rms) else 10.0
        if con.slowest_pole is not None and pole > con.slowest_pole:
            viol["slowest_pole"] = (pole - con.slowest_pole) / abs(con.slowest_pole)
        if con.final_offset is not None and not (offset <= con.final_offset):
            viol["final_offset"] = min((offset - con.final_offset) / con.final_offset, 10.0) \
                if math.isfinite(offset) else 10.0
        if con.peak_input is not None and peak > con.peak_input:
            viol["peak_input"] = (peak - con.peak_input) / con.peak_input
        kind = self.config.objective.kind
        span = 1.0 if kind == "region" else (self.config.objective.scale_hi if kind == "book" else dur)
        tie = 1e-3 * ((settle if settle is not None else dur) / dur + (min(rms, 10.0) if math.isfinite(rms) else 10.0))
        if self.reference is not None:
            tie += PEER_TIE * min(peer_excess(self.reference, settle if settle is not None else dur * 1.5, rms, pole,
                                              offset), PEER_EXCESS_CAP)
        value = -score / span + sum(min(v, 10.0) for v in viol.values()) + tie
        return Evaluation(score=score, value=value, settle_s=settle, rms_input=rms, slowest_pole=pole,
                          final_offset=offset, peak_input=peak, swing_s=swing, violations=viol)


# Among designs of the same score (the region's coarse grid ties many), the law's search
# prefers one no worse than its LQR peer on the figures the comparison reports beside the
# region: settling, RMS input at rest, the slowest pole, the final offset. The term is a
# tie-break, never a constraint: capped at PEER_TIE * PEER_EXCESS_CAP = 0.003, a quarter of
# one point of a 9 x 9 grid (a constraint on the peer's RMS made the region worse: see
# docs/tuning.md, "Ties and the peer").
PEER_TIE = 1.5e-3
PEER_EXCESS_CAP = 2.0


def peer_excess(peer: Evaluation, settle: float, rms: float, pole: float, offset: float) -> float:
    """How much worse than ``peer`` a design is, summed over settling, RMS input at rest,
    the slowest pole and the final offset, each relative to the peer's figure (0: no worse
    on any). A figure the peer itself lacks (not finite, or 0) is not compared."""
    excess = 0.0
    if peer.settle_s is not None and peer.settle_s > 0:
        excess += max(0.0, settle / peer.settle_s - 1.0)
    for mine, theirs in ((rms, peer.rms_input), (offset, peer.final_offset)):
        if math.isfinite(theirs) and theirs > 0:
            excess += max(0.0, mine / theirs - 1.0) if math.isfinite(mine) else PEER_EXCESS_CAP
    if math.isfinite(peer.slowest_pole) and peer.slowest_pole < 0:
        excess += max(0.0, (pole - peer.slowest_pole) / abs(peer.slowest_pole))
    return excess


@dataclass
class TuneResult:
    kind: str
    gains: Gains | LqrGains
    accel_noise: float | None
    evaluation: Evaluation
    start: Gains | LqrGains | None
    start_evaluation: Evaluation | None
    evaluations: int
    runs: int
    seconds: float
    population: int
    generations: int
    history: list[float] = field(default_factory=list)
    theta: np.ndarray | None = None  # the best point in the family's own coordinates

    @property
    def score(self) -> float:
        return self.evaluation.score


Progress = Callable[[str, int, int, str], None]   # (phase, done, total, note)


def search(kernel: Kernel, family: Family, config: TuneConfig, progress: Progress | None = None,
           phase: str = "search", seeds: tuple[np.ndarray, ...] = (), reference: Evaluation | None = None) -> TuneResult:
    """Differential evolution over the family on the objective, within the budget;
    ``seeds`` join the first population after the start (members 1, 2, ...); ties are
    broken towards designs no worse than ``reference`` (the peer's best), if given."""
    t0 = time.perf_counter()
    ev = Evaluator(kernel, family, config, reference=reference)
    bounds = family.bounds()
    dim = len(bounds)
    pop, generations = population_plan(config.budget, dim)
    total = pop * (generations + 1)
    lo, hi = np.array(bounds).T
    start = np.clip(family.start(), lo, hi)
    rng = np.random.default_rng(config.seed)
    # The first population: a Latin hypercube around the start (a sixth of the box either
    # side), the start itself its first member; mutation then reaches the whole box.
    init = np.empty((pop, dim))
    for j in range(dim):
        u = (rng.permutation(pop) + rng.uniform(size=pop)) / pop
        half = (hi[j] - lo[j]) / 6.0
        init[:, j] = np.clip(start[j] + (2.0 * u - 1.0) * half, lo[j], hi[j])
    init[0] = start
    for i, seed in enumerate(seeds[:pop - 1]):
        init[1 + i] = np.clip(seed, lo, hi)
    best = {"value": math.inf, "theta": start, "eval": None}
    first = {"theta": None, "eval": None}
    history: list[float] = []

    def f(x: np.ndarray) -> np.ndarray:
        thetas = np.atleast_2d(x.T)
        values = np.empty(len(thetas))
        for a in range(0, len(thetas), CHUNK):
            chunk = thetas[a:a + CHUNK]
            evs = ev.evaluate(chunk)
            for j, e in enumerate(evs):
                values[a + j] = e.value
                if first["eval"] is None:
                    first["theta"], first["eval"] = chunk[j].copy(), e
                if e.value < best["value"]:
                    best.update(value=e.value, theta=chunk[j].copy(), eval=e)
            if progress:
                be = best["eval"]
                progress(phase, min(ev.evaluations, total), total,
                         f"best {be.score:.3g}" + (" (constraints violated)" if be.violations else ""))
        return values

    def callback(intermediate_result) -> None:
        history.append(float(best["eval"].score))

    scipy.optimize.differential_evolution(
        f, bounds, init=init, rng=config.seed, maxiter=generations, tol=0.0, atol=0.0,
        mutation=(0.5, 1.0), recombination=0.7, polish=False, updating="deferred", vectorized=True,
        callback=callback,
    )
    # never worse than where it started (the start is the population's first member)
    cand = family.candidate(best["theta"])
    start_cand = family.candidate(start)
    return TuneResult(kind=family.kind, gains=cand.gains, accel_noise=cand.accel_noise, evaluation=best["eval"],
                      start=start_cand.gains, start_evaluation=first["eval"], evaluations=ev.evaluations,
                      runs=ev.runs, seconds=time.perf_counter() - t0, population=pop, generations=generations,
                      history=history, theta=np.array(best["theta"]))


# -- starts -------------------------------------------------------------------------------
def book_direction(plant: Plant) -> np.ndarray:
    d = np.array(plant.initial_state(), dtype=float)
    if not np.any(d):
        raise ValueError(f"{plant.name} has no initial condition to scale")
    return d


def _match_poles(targets: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """Residual between two pole sets (sorted, real and imaginary parts)."""
    t = np.sort_complex(targets)
    a = np.sort_complex(actual)
    if len(a) != len(t):
        return np.full(2 * len(t), 1e3)
    return np.concatenate([(a - t).real, (a - t).imag])


@functools.lru_cache(maxsize=None)
def _pole_placement_cached(plant: Plant, lqr_K: tuple | None, seed: int) -> Gains:
    import scipy.optimize as so

    lin = linearise(plant)
    k = plant.n2 * plant.n1
    if lqr_K is not None:
        cl = np.linalg.eigvals(lin.A - lin.B @ np.asarray(lqr_K))
        order = np.argsort(np.abs(cl))
        slow = cl[order[: 2 * plant.n1]]
        fast = cl[order[2 * plant.n1:]]
    else:
        slow = np.array([-1.0, -2.0] * plant.n1)[: 2 * plant.n1].astype(complex)
        fast = np.array([-5.0])
    rng = np.random.default_rng(seed)
    best, best_cost = None, np.inf
    # K's natural size is 1 / |g(0)|: the zero dynamics need K g(0) of order one (e.g. k g0 > 1 for
    # an inverted pendulum), so the starts span several orders of magnitude around it.
    g_scale = 1.0 / max(float(np.min(np.abs(lin.g0[np.abs(lin.g0) > 1e-12]))) if np.any(np.abs(lin.g0) > 1e-12) else 1.0, 1e-6)
    for spread in np.geomspace(1.0, max(3.0 * g_scale, 3.0), 8).repeat(4):
        x0 = rng.normal(0.0, spread, 2 * k)

        def res(x: np.ndarray) -> np.ndarray:
            z = zero_dynamics_eigs(plant, x[:k].reshape(plant.n2, plant.n1), x[k:].reshape(plant.n2, plant.n1))
            return _match_poles(slow, z)

        sol = so.least_squares(res, x0, max_nfev=400)
        cost = float(np.sum(sol.fun**2))
        if cost < best_cost:
            best, best_cost = sol.x, cost
        if cost < 1e-10:
            break
    c1, c2, lam = _error_gains_for(fast)
    K1 = best[:k].reshape(plant.n2, plant.n1)
    K2 = best[k:].reshape(plant.n2, plant.n1)
    return Gains(K1=tuple(tuple(float(v) for v in r) for r in K1), K2=tuple(tuple(float(v) for v in r) for r in K2),
                 c1=c1, c2=c2, lam=lam, source="rtctl tune")


def _error_gains_for(fast: np.ndarray) -> tuple[float, float, float]:
    """c1, c2 (lambda = 0) whose (z1, z2) poles are the two slowest of ``fast``, where
    s^2 + (c1 + c2) s + 1 + c1 c2 can have them (product > 1, imaginary part <= 1); else
    c1 = c2 from their speed, with a little integral action."""
    f = np.sort_complex(np.asarray(fast, dtype=complex))
    f = f[np.argsort(np.abs(f))][:2]
    if len(f) == 2:
        s, p = float(-(f[0] + f[1]).real), float((f[0] * f[1]).real)
        disc = s * s - 4.0 * (p - 1.0)
        if s > 0 and p > 1.0 and disc >= 0:
            c1 = 0.5 * (s - math.sqrt(disc))
            c2 = 0.5 * (s + math.sqrt(disc))
            if c1 > 0:
                return c1, c2, 0.0
    speed = float(np.clip(np.median(np.abs(fast)), 1.0, 30.0)) if len(fast) else 5.0
    c = max(speed / 2.0, 1.0)
    return c, c, 0.1


def pole_placement_start(plant: Plant, lqr: LqrGains | None, seed: int = 0) -> Gains:
    """K1, K2 placing the zero dynamics on the LQR's slow poles; c1, c2, lambda from the fast ones."""
    return _pole_placement_cached(plant, None if lqr is None else tuple(map(tuple, lqr.K)), seed)


def law_start(plant: Plant, input_limit: tuple[float, ...] | None, dt: float, seed: int = 0) -> Gains:
    try:
        lqr = design_lqr(plant, input_limit=input_limit, dt=dt)
    except ValueError:
        lqr = None
    return pole_placement_start(plant, lqr, seed=seed)


def closed_loop_eigs(plant: Plant, gains: Gains) -> np.ndarray:
    """Linearised closed loop: the zero dynamics and the (chi, z1, z2) poles (without chi's
    pole at 0 when lambda = 0: chi then does not enter the law)."""
    err = error_subsystem_eigs(gains.c1, gains.c2, gains.lam, plant.n2, gains.gamma)
    if gains.lam == 0.0:
        err = np.sort_complex(np.concatenate([np.roots([1.0, gains.c1 + gains.c2, gains.gamma + gains.c1 * gains.c2])]
                                             * plant.n2))
    return np.sort_complex(np.concatenate([
        zero_dynamics_eigs(plant, np.asarray(gains.K1), np.asarray(gains.K2)), err]))


def tune(plant: Plant, config: TuneConfig, progress: Progress | None = None, *, start: Gains | None = None,
         saturation: bool = True, accel0: float = 0.03, peer: TuneResult | None = None,
         phase: str = "search (law)") -> TuneResult:
    """The law's search (from ``start`` or a pole-placement start). ``peer``: the LQR peer's
    search, whose best weights (and filter) seed the law's first population where the law
    is searched on the same weights: the law's family holds the LQR's linear closed loop
    (lambda 0, no saturation) wherever the pole split is realisable, so the law's search
    starts from where the peer's ended as well as from where the peer's began."""
    kernel = load_kernel(plant)
    sc = config.objective.scenario
    reference = peer.evaluation if peer is not None else None
    start = start or law_start(plant, config.input_limit, 1.0 / sc.rate_hz, seed=config.seed)
    digital = sc.estimator is not None
    bound = output_bound_searched(config.objective)
    if plant.n1 == 1 and plant.n2 == 1:
        weighted = WeightedLawFamily(plant, config.input_limit, 1.0 / sc.rate_hz, start, digital=digital,
                                     saturation=saturation, accel0=accel0, output_bound=bound)
        seeds = () if peer is None or peer.theta is None else (weighted.from_peer(peer.theta),)
        return search(kernel, weighted, config, progress, phase=phase, seeds=seeds, reference=reference)
    family = LawFamily(plant, start, digital=digital, saturation=saturation, accel0=accel0, output_bound=bound)
    return search(kernel, family, config, progress, phase=phase, reference=reference)


def output_bound_searched(objective: Objective) -> bool:
    """Whether the law's search has the bound of the saturated h among its knobs: for the
    book's initial conditions, far from the equilibrium, where an unbounded h asks the
    actuated coordinates for more than the coupling allows (the VTOL from a 2 rad roll: with
    h linear psi vanishes on the way, bounded it converges). The rig's region objectives
    keep the searches (and the shipped files they made) as they were."""
    return objective.kind == "book"


def tune_lqr(plant: Plant, config: TuneConfig, progress: Progress | None = None, accel0: float = 0.03) -> TuneResult:
    """The LQR peer's search: the same optimiser, objective and budget as the law's."""
    kernel = load_kernel(plant, kind="lqr")
    sc = config.objective.scenario
    family = LqrFamily(plant, config.input_limit, 1.0 / sc.rate_hz, digital=sc.estimator is not None, accel0=accel0)
    return search(kernel, family, config, progress, phase="search (LQR)")
