"""The plant linearised and the Kalman filter's equations solved in numpy alone.

The daemon designs its Kalman filter at start-up for the rig config's rate and
encoders; on a rig PC installed without the design tools (no sympy, no scipy) that
design must come from what the daemon has: the plant's compiled right-hand side.

- :func:`linear_model`: ``A, B`` at the equilibrium by central differences of the
  compiled rhs, and the equilibrium input ``tau_eq`` (the input that holds the actuated
  accelerations at zero at the origin: the normal form's ``alpha(0)``). The rhs is affine
  in the input, so ``B`` and ``tau_eq`` are exact to rounding; ``A`` to ~1e-9 relative.
- :func:`zoh`: zero-order-hold discretisation, the augmented matrix's exponential by
  scaling and squaring of its Taylor series.
- :func:`solve_dare`: the discrete algebraic Riccati equation by the structured doubling
  algorithm (quadratic convergence, no eigenvectors).
"""

from __future__ import annotations

import math

import numpy as np

from plants.base import Plant
from plants.numeric import compiled_plant

DIFF_STEP = 1e-6  # central differences: truncation ~h^2, rounding ~eps/h, both ~1e-12 here


def linear_model(plant: Plant, params: list[float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, tau_eq)`` of ``x' = A x + B (tau - tau_eq)`` at the origin."""
    cp = compiled_plant(plant)
    P = cp.params() if params is None else np.asarray(params, dtype=np.float64)
    n, m = plant.n, len(plant.input_names)
    x0, zero = np.zeros(2 * n), np.zeros(m)
    f0 = cp.derivative(x0, zero, P)
    B = np.column_stack([cp.derivative(x0, np.eye(m)[j], P) - f0 for j in range(m)])
    act = [n + i for i in plant.actuated_index]
    tau_eq = np.linalg.solve(B[act], -f0[act])
    A = np.zeros((2 * n, 2 * n))
    for j in range(2 * n):
        h = np.zeros(2 * n)
        h[j] = DIFF_STEP
        A[:, j] = (cp.derivative(h, tau_eq, P) - cp.derivative(-h, tau_eq, P)) / (2 * DIFF_STEP)
    return A, B, tau_eq


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Ad, Bd)``: the exponential of ``[[A, B], [0, 0]] dt``."""
    n, m = A.shape[0], B.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A, B
    aug *= dt
    norm = np.linalg.norm(aug, 1)
    squarings = max(0, int(math.ceil(math.log2(norm / 0.25)))) if norm > 0.25 else 0
    scaled = aug / 2.0**squarings
    E, term = np.eye(n + m), np.eye(n + m)
    for k in range(1, 20):  # ||scaled|| <= 1/4: 0.25^20 / 20! is far below rounding
        term = term @ scaled / k
        E = E + term
    for _ in range(squarings):
        E = E @ E
    return E[:n, :n], E[:n, n:]


def solve_dare(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray, *, tol: float = 1e-13,
               max_iter: int = 100) -> np.ndarray:
    """``P = A P A' - A P C' (C P C' + R)^-1 C P A' + Q``: the filter's prior covariance
    (scipy's ``solve_discrete_are(A.T, C.T, Q, R)``). ValueError if it does not converge."""
    nx = A.shape[0]
    Ak = A.T.copy()
    Gk = C.T @ np.linalg.solve(R, C)
    Hk = Q.copy()
    eye = np.eye(nx)
    with np.errstate(over="ignore", invalid="ignore"):  # a diverging solve is caught below
        for _ in range(max_iter):
            W = eye + Gk @ Hk
            try:
                WA, WG = np.linalg.solve(W, Ak), np.linalg.solve(W, Gk)
            except np.linalg.LinAlgError:
                break
            H_next = Hk + Ak.T @ Hk @ WA
            G_next = Gk + Ak @ WG @ Ak.T
            Ak = Ak @ WA
            if not np.all(np.isfinite(H_next)):
                break  # an unstable mode the measurements do not see: no stabilising solution
            done = np.linalg.norm(H_next - Hk, 1) <= tol * max(1.0, np.linalg.norm(H_next, 1))
            Hk, Gk = H_next, G_next
            if done:
                return (Hk + Hk.T) / 2
    raise ValueError("the Kalman filter's Riccati equation did not converge (is the plant detectable "
                     "from its encoders?)")
