"""Linear analysis at the equilibrium: the plant's linearisation, the law's zero
dynamics and the closed loop's poles.

Everything here is numeric (numpy/scipy) on matrices obtained once from the
symbolic model, so it can be evaluated for thousands of gain sets by the tuner.

- ``A, B``: the plant linearised at the origin in the physical input, around the
  equilibrium input ``tau_eq = alpha(0)`` (non-zero for the VTOL's hover thrust);
- the normal-form linearisation ``x' = An x + Bn u`` (``q2'' = u``), in which the
  law's output ``z1`` is linear: ``C(K1, K2) x`` with ``g`` frozen at ``g(0)``
  (``D(g) p2`` is second order);
- the zero dynamics of the law are the invariant zeros of ``(An, Bn, C)``;
- the (chi, z1, z2) subsystem has, per actuated channel, the characteristic
  polynomial ``s^3 + (c1 + c2) s^2 + (gamma + c1 c2 + lambda) s + lambda c2``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from plants.base import Plant


@dataclass(frozen=True)
class Linearisation:
    """Matrices at the equilibrium, state order (q, p) in model order."""

    A: np.ndarray          # 2n x 2n, physical input held at tau_eq
    B: np.ndarray          # 2n x m, physical input
    An: np.ndarray         # 2n x 2n, normal form (u = 0 means q2'' = 0)
    Bn: np.ndarray         # 2n x n2, normal-form input
    g0: np.ndarray         # n1 x n2, g at the origin
    tau_eq: np.ndarray     # m, physical input at the equilibrium
    input_gain0: np.ndarray  # m x n2: beta at the origin (tau = tau_eq + beta0 u + ...)


@functools.lru_cache(maxsize=None)
def _linearise_cached(plant: Plant, params: tuple[float, ...]) -> Linearisation:
    import sympy as sp

    model = plant.physical_model()
    nf = plant.normal_form()
    values = {model.params[k]: v for k, v in zip(plant.params, params)}
    n = plant.n
    xs = list(model.q) + list(model.p)
    origin = {s: 0 for s in xs}
    acc = model.mass_matrix.LUsolve(model.forces)
    rhs = sp.Matrix(list(model.p) + list(acc))
    tau_eq = np.array(nf.alpha.subs(origin).xreplace(values).evalf(), dtype=float).reshape(-1)
    at_eq = {**origin, **{t: float(v) for t, v in zip(model.tau, tau_eq)}}

    def num(expr) -> np.ndarray:
        return np.array(sp.Matrix(expr).subs(at_eq).xreplace(values).evalf(), dtype=float)

    A = num(rhs.jacobian(xs))
    B = num(rhs.jacobian(model.tau))
    # Normal form: q1'' = f + g u, q2'' = u
    i1, i2 = list(plant.unactuated_index), list(plant.actuated_index)
    f_jac = num(nf.f.jacobian(xs))
    g0 = num(nf.g)
    An = np.zeros((2 * n, 2 * n))
    An[:n, n:] = np.eye(n)
    for r, i in enumerate(i1):
        An[n + i, :] = f_jac[r]
    Bn = np.zeros((2 * n, plant.n2))
    for r, i in enumerate(i1):
        Bn[n + i, :] = g0[r]
    for c, i in enumerate(i2):
        Bn[n + i, c] = 1.0
    return Linearisation(A=A, B=B, An=An, Bn=Bn, g0=g0, tau_eq=tau_eq, input_gain0=num(nf.beta))


def linearise(plant: Plant, params: list[float] | None = None) -> Linearisation:
    """The plant's linearisation at its equilibrium (cached per plant and parameters)."""
    return _linearise_cached(plant, tuple(plant.param_vector() if params is None else params))


def controllability_rank(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> int:
    """Rank of [B, AB, ..., A^(n-1) B], columns scaled so units do not decide the rank."""
    n = A.shape[0]
    blocks, M = [], B
    for _ in range(n):
        blocks.append(M)
        M = A @ M
    C = np.hstack(blocks)
    norms = np.linalg.norm(C, axis=0)
    C = C[:, norms > 0] / norms[norms > 0]
    if C.size == 0:
        return 0
    s = np.linalg.svd(C, compute_uv=False)
    return int(np.sum(s > tol * s[0]))


def output_matrix(lin: Linearisation, plant: Plant, K1: np.ndarray, K2: np.ndarray) -> np.ndarray:
    """C with z1 = C x to first order: z1 = q2 - K1 q1 - K2 (p1 - g0 p2)."""
    n = plant.n
    i1, i2 = list(plant.unactuated_index), list(plant.actuated_index)
    C = np.zeros((plant.n2, 2 * n))
    for c, i in enumerate(i2):
        C[c, i] = 1.0
    for r, i in enumerate(i1):
        C[:, i] -= K1[:, r]
        C[:, n + i] -= K2[:, r]
    KG = K2 @ lin.g0  # n2 x n2
    for c, i in enumerate(i2):
        C[:, n + i] += KG[:, c]
    return C


def invariant_zeros(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Finite invariant zeros of (A, B, C, 0): the generalised eigenvalues of the
    Rosenbrock pencil. They are the eigenvalues of the zero dynamics."""
    n, m = A.shape[0], B.shape[1]
    p = C.shape[0]
    top = np.hstack([A, B])
    bottom = np.hstack([C, np.zeros((p, m))])
    M = np.vstack([top, bottom])
    N = np.zeros_like(M)
    N[:n, :n] = np.eye(n)
    w = scipy.linalg.eigvals(M, N)
    finite = w[np.isfinite(w)]
    return finite[np.abs(finite) < 1e8]


def zero_dynamics_eigs(plant: Plant, K1, K2, params: list[float] | None = None) -> np.ndarray:
    """Eigenvalues of the law's linearised zero dynamics (2 n1 of them when well posed)."""
    lin = linearise(plant, params)
    C = output_matrix(lin, plant, np.asarray(K1, dtype=float), np.asarray(K2, dtype=float))
    return np.sort_complex(invariant_zeros(lin.An, lin.Bn, C))


def error_subsystem_eigs(c1: float, c2: float, lam: float, n2: int = 1, gamma: float = 1.0) -> np.ndarray:
    """Poles of chi' = z1, z1' = z2 - c1 z1 - lambda chi, z2' = -gamma z1 - c2 z2 (per channel)."""
    roots = np.roots([1.0, c1 + c2, gamma + c1 * c2 + lam, lam * c2])
    return np.sort_complex(np.tile(roots, n2))
