"""The parameter families of ``rtctl tune``: what a candidate is, as a point of a search box
mapped to a controller (gains, the estimator's noise, the linearised closed loop's poles).

- ``LawFamily``: the block backstepping law, (K1, K2, log c1, log c2, log lambda, log width
  of the saturated actuated error in z1), each candidate screened on its linearisation
  first (the zero dynamics must be stable); ``WeightedLawFamily``: the same law searched on
  the LQR peer's weights (one unactuated and one actuated coordinate);
- ``LqrFamily``: the LQR peer, log of the diagonal of Q (R fixed at Bryson's 1 / u_max^2,
  whose scale Q's already covers), the discrete Riccati solution at the control period;
- ``ChainFamily``: the first stage of a chain whose later stages are fixed.

In the digital scenario the law's and the peer's add the estimator's one knob, log of the
Kalman filter's acceleration noise (its bandwidth): the estimator is part of a digital design.
The search (:mod:`rtctl.design.tune`) and the polish and rest stage build on these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from plants.base import Plant

from ..controller.gains import ChainGains, Gains, LqrChainGains, LqrGains, LqrStage, Stage
from ..controller.kernel import Kernel
from ..controller.linear import error_subsystem_eigs, linearise, zero_dynamics_eigs
from ..controller.lqr import lqr_from_weights
from ..sim.region import snap_accel

ZERO_DYNAMICS_MARGIN = 0.05  # 1/s: candidates with slower (or unstable) zero dynamics are rejected


@dataclass(frozen=True)
class Candidate:
    gains: Gains | LqrGains | ChainGains | LqrChainGains | None  # None: rejected before any run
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


class LqrChainFamily(Family):
    """The first stage of a chain of LQRs whose later stages are fixed: the peer's
    counterpart of :class:`ChainFamily` (the same search for a front stage)."""

    kind = "lqr"

    def __init__(self, lqr: "LqrFamily", later: LqrChainGains, accel_noise: float | None = None) -> None:
        """``lqr`` without the filter's noise: the chain shares its final stage's (``accel_noise``)."""
        self.lqr, self.later, self.accel = lqr, later, accel_noise
        self.names = lqr.names
        lin = linearise(lqr.plant)
        self._final_poles = np.linalg.eigvals(lin.A - lin.B @ np.asarray(later.K))

    def bounds(self) -> list[tuple[float, float]]:
        return self.lqr.bounds()

    def start(self) -> np.ndarray:
        return self.lqr.start()

    def candidate(self, theta: np.ndarray) -> Candidate:
        c = self.lqr.candidate(theta)
        if c.gains is None:
            return c
        first = LqrStage(gains=c.gains, rho=math.inf, P=self.later.stages[0].P)
        chain = LqrChainGains(stages=(first, *self.later.stages), hysteresis=self.later.hysteresis,
                              source="rtctl tune (LQR chain)")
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


def closed_loop_eigs(plant: Plant, gains: Gains) -> np.ndarray:
    """Linearised closed loop: the zero dynamics and the (chi, z1, z2) poles (without chi's
    pole at 0 when lambda = 0: chi then does not enter the law)."""
    err = error_subsystem_eigs(gains.c1, gains.c2, gains.lam, plant.n2, gains.gamma)
    if gains.lam == 0.0:
        err = np.sort_complex(np.concatenate([np.roots([1.0, gains.c1 + gains.c2, gains.gamma + gains.c1 * gains.c2])]
                                             * plant.n2))
    return np.sort_complex(np.concatenate([
        zero_dynamics_eigs(plant, np.asarray(gains.K1), np.asarray(gains.K2)), err]))
