"""Sequential composition: a chain of certified block backstepping laws.

Burridge, Rizzi & Koditschek's funnels (IJRR 1999): each law has a region it is
certified to bring to the goal; a chain orders them so that each earlier law brings
the state into a later one's region, and the switch (inside the kernel's ``step``:
:mod:`rtctl.controller.codegen`) hands over to the last law whose region holds the state.
The chain's region is then the union of what the earlier laws bring in, which can
reach where no single law does (a law that recovers the pendulum from a large angle
and lets the cart run, then one that holds everything near the equilibrium).

A stage's region is an ellipsoid ``V(e) = e^T P e <= rho`` (e: the state with the set
point subtracted), P the Lyapunov matrix of the stage's linearised closed loop (chi at
zero, as each stage starts with chi = 0), rho certified by simulation: the largest
level (bisection) from which every sampled state (on the ellipsoid and inside it) is
brought to the equilibrium by the chain from that stage on, in the scenario (with the
estimator, when digital). A sampled certificate, not a proof: the report says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..controller.gains import ChainGains, Gains, LqrChainGains, LqrGains, LqrStage, Stage
from ..controller.kernel import Kernel
from ..controller.linear import linearise
from ..sim.region import Scenario, spec_of
from ..sim.rollout import COL_OUTCOME, OUTCOME_CONVERGED, batch_runs

PSI_RELATIVE = 0.01


def law_jacobian(kernel: Kernel, gains: Gains, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(Kx, Kchi): the law's physical input linearised at the equilibrium, tau ~ tau_eq + Kx x + Kchi chi
    (central differences of the kernel itself, no clamp)."""
    L = kernel.layout
    buf = kernel.new_buffer(gains)
    buf[L.offset("dt")] = 0.0
    nx, n2, m = 2 * L.n, L.n2, L.m
    Kx = np.zeros((m, nx))
    Kc = np.zeros((m, n2))

    def tau(x: np.ndarray, chi: np.ndarray) -> np.ndarray:
        b = buf.copy()
        b[L.slice("x")] = x
        b[L.slice("chi")] = chi
        kernel.step(b)
        return b[L.slice("tau_raw")].copy()

    zx, zc = np.zeros(nx), np.zeros(n2)
    for i in range(nx):
        d = np.zeros(nx)
        d[i] = eps
        Kx[:, i] = (tau(d, zc) - tau(-d, zc)) / (2 * eps)
    for i in range(n2):
        d = np.zeros(n2)
        d[i] = eps
        Kc[:, i] = (tau(zx, d) - tau(zx, -d)) / (2 * eps)
    return Kx, Kc


def region_matrix(kernel: Kernel, gains: Gains | LqrGains, scales: np.ndarray | None = None) -> np.ndarray:
    """P (2n x 2n) of the stage's region (a law's or an LQR's, by its kernel): the chi = 0 block of the Lyapunov matrix of the
    linearised closed loop (x, chi), in units scaled by ``scales`` (metres and radians
    against their rates), normalised to unit largest eigenvalue."""
    plant = kernel.plant
    lin = linearise(plant)
    Kx, Kc = law_jacobian(kernel, gains)
    nx, n2 = 2 * plant.n, plant.n2
    # z1 to first order: its x-gradient at 0 (chi' = z1)
    L = kernel.layout
    buf = kernel.new_buffer(gains)
    buf[L.offset("dt")] = 0.0
    Cz = np.zeros((n2, nx))
    for i in range(nx):
        b = buf.copy()
        d = np.zeros(nx)
        d[i] = 1e-6
        b[L.slice("x")] = d
        kernel.step(b)
        zp = b[L.slice("z1")].copy()
        b = buf.copy()
        b[L.slice("x")] = -d
        kernel.step(b)
        Cz[:, i] = (zp - b[L.slice("z1")]) / 2e-6
    lam_on = getattr(gains, "lam", 0.0) != 0.0  # an LQR has no integral state
    if lam_on:
        A = np.block([[lin.A + lin.B @ Kx, lin.B @ Kc], [Cz, np.zeros((n2, n2))]])
    else:
        A = lin.A + lin.B @ Kx
    s = np.ones(nx) if scales is None else np.asarray(scales, dtype=float)
    S = np.diag(np.concatenate([1.0 / s, np.ones(n2 if lam_on else 0)]))
    Si = np.linalg.inv(S)
    As = S @ A @ Si  # in scaled units
    if np.max(np.linalg.eigvals(As).real) >= 0:
        raise ValueError("the stage's linearised closed loop is not stable")
    Ps = scipy.linalg.solve_continuous_lyapunov(As.T, -np.eye(len(As)))
    P = (S.T @ Ps @ S)[:nx, :nx]
    P = 0.5 * (P + P.T)
    return P / np.max(np.linalg.eigvalsh(P))


def ellipsoid_samples(P: np.ndarray, rho: float, count: int, seed: int = 0,
                      fractions: tuple[float, ...] = (0.5, 0.85, 1.0)) -> np.ndarray:
    """States on and inside {e^T P e = rho}: ``count`` directions at each radius fraction."""
    rng = np.random.default_rng(seed)
    n = len(P)
    dirs = rng.normal(size=(count, n))
    # +- each coordinate axis too: the ellipsoid's extremes along the states
    dirs = np.vstack([np.eye(n), -np.eye(n), dirs])
    w = np.einsum("ij,jk,ik->i", dirs, P, dirs)
    unit = dirs / np.sqrt(w)[:, None]  # e^T P e = 1
    return np.vstack([math.sqrt(rho) * f * unit for f in fractions])


@dataclass
class Certified:
    rho: float
    samples: int
    failed_beyond: float | None   # the first level (bisection) where a sample failed


def certify_level(kernel: Kernel, chain_buf: np.ndarray, P: np.ndarray, scenario: Scenario, *,
                  rho_hi: float, iters: int = 8, count: int = 48, seed: int = 0,
                  tol: np.ndarray | None = None) -> Certified:
    """Largest rho (bisection, starting from rho_hi) with every sample of {V <= rho} brought
    to the equilibrium by the controller in ``chain_buf``."""
    spec = spec_of(scenario, internal_hz=min(scenario.internal_hz, 2000.0))
    tols = None if tol is None else np.asarray(tol)[None, :]

    def ok(rho: float) -> bool:
        X = ellipsoid_samples(P, rho, count, seed)
        X = X[np.all(np.abs(X) <= scenario.state_bound, axis=1)] if np.isfinite(scenario.state_bound).any() else X
        out = batch_runs(kernel, chain_buf, X, spec, tols=tols)[0]
        return bool(np.all(out[:, COL_OUTCOME] == OUTCOME_CONVERGED))

    lo, hi = 0.0, float(rho_hi)
    if ok(hi):
        return Certified(hi, count, None)
    for _ in range(iters):
        mid = math.sqrt(max(lo, 1e-12) * hi) if lo > 0 else hi / 4.0
        if ok(mid):
            lo = mid
        else:
            hi = mid
        if lo > 0 and hi / lo < 1.15:
            break
    return Certified(lo, count, hi)


def lqr_chain_of(stages: list[tuple[LqrGains, float, np.ndarray]], hysteresis: float = 1.2,
                 source: str = "rtctl tune (LQR chain)") -> LqrChainGains:
    """A chain of LQRs from (gains, rho, P) per stage, the last the final one."""
    return LqrChainGains(stages=tuple(LqrStage(gains=g, rho=float(rho), P=tuple(tuple(float(v) for v in r) for r in P))
                                      for g, rho, P in stages), hysteresis=hysteresis, source=source)


def chain_of(kernel: Kernel, stages: list[tuple[Gains, float, np.ndarray]], hysteresis: float = 1.2,
             source: str = "rtctl tune (chain)") -> ChainGains:
    """A chain from (gains, rho, P) per stage, the last the final one, with each stage's psi bound."""
    out = []
    for g, rho, P in stages:
        probe = kernel.new_buffer(g)  # psi_min there is 1% of |det psi| at the equilibrium for g
        out.append(Stage(gains=g, rho=float(rho), P=tuple(tuple(float(v) for v in r) for r in P),
                         psi_min=float(probe[kernel.layout.offset("psi_min")])))
    return ChainGains(stages=tuple(out), hysteresis=hysteresis, source=source)
