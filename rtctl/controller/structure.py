"""Can this plant be stabilised at all by a smooth static feedback? Two checks.

- Controllability of the linearisation (Kalman rank).
- Brockett's necessary condition: the map (x, tau) -> dx/dt must be onto a
  neighbourhood of 0 from a neighbourhood of the equilibrium. When [A B] has
  full row rank the implicit function theorem gives it at once; otherwise each
  direction eps * e_i is searched for by least squares from random starts in a
  small ball, and a direction no start can reach (residual >> solver tolerance)
  is a certificate that the condition fails. No smooth (or even continuous)
  static feedback can then make the equilibrium asymptotically stable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

from plants.base import Plant
from plants.numeric import compiled_plant

from .linear import controllability_rank, linearise


@dataclass(frozen=True)
class StructureReport:
    controllable: bool
    controllability_rank: int
    states: int
    brockett_ok: bool
    unreachable_direction: str | None   # a state name whose rate cannot be produced, when failing
    verdict: str


def brockett_check(plant: Plant, *, eps: float = 1e-3, radius: float = 0.2, starts: int = 8,
                   seed: int = 0) -> tuple[bool, str | None]:
    """(ok, name of an unreachable rate direction or None)."""
    lin = linearise(plant)
    nx, m = 2 * plant.n, lin.B.shape[1]
    if np.linalg.matrix_rank(np.hstack([lin.A, lin.B]), tol=1e-9) == nx:
        return True, None
    cp = compiled_plant(plant)
    P = cp.params()
    rng = np.random.default_rng(seed)
    out = np.zeros(nx)

    def residual(z: np.ndarray, target: np.ndarray) -> np.ndarray:
        cp.rhs(z[:nx], lin.tau_eq + z[nx:], P, out)
        return (out - target) / eps

    for i in range(nx):
        target = np.zeros(nx)
        target[i] = eps
        best = np.inf
        for _ in range(starts):
            z0 = rng.uniform(-radius, radius, nx + m) * 0.1
            sol = scipy.optimize.least_squares(residual, z0, args=(target,), bounds=(-radius, radius),
                                               xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=2000)
            best = min(best, float(np.linalg.norm(sol.fun)))
            if best < 1e-6:
                break
        if best > 1e-2:
            return False, f"{plant.state_names[i]}'"
    return True, None


def analyse_structure(plant: Plant) -> StructureReport:
    lin = linearise(plant)
    nx = 2 * plant.n
    rank = controllability_rank(lin.A, lin.B)
    ok, direction = brockett_check(plant)
    if ok and rank == nx:
        verdict = "controllable linearisation; Brockett's necessary condition holds"
    elif ok:
        verdict = f"linearisation uncontrollable (rank {rank} of {nx}), Brockett's condition holds"
    else:
        verdict = (
            f"Brockett's necessary condition fails (no state near the equilibrium produces a small pure "
            f"{direction} rate): no smooth static feedback of this kind, the block backstepping law "
            f"included, can make the equilibrium asymptotically stable"
        )
    return StructureReport(controllable=rank == nx, controllability_rank=rank, states=nx,
                           brockett_ok=ok, unreachable_direction=direction, verdict=verdict)
