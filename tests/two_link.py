"""Spong's two-link robot, shared by the acrobot's and the pendubot's tests (the same robot,
driven at the elbow or at the shoulder): its energy, and the book's appendix A.4 symbols
(A.40-A.52) in the book's coordinates (q1 from the horizontal) with the substitution into a
plant module's upright-zero coordinates."""

from __future__ import annotations

import math

import numpy as np
import sympy as sp


def energy(x, P):
    """Kinetic plus potential energy at x = (theta1, theta2, theta1', theta2'), upright-zero angles."""
    t1, t2, t1d, t2d = x
    m1, m2, l1, lc1, lc2, I1, I2, g = (P[k] for k in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "g"))
    d11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * math.cos(t2)) + I1 + I2
    d12 = m2 * (lc2**2 + l1 * lc2 * math.cos(t2)) + I2
    d22 = m2 * lc2**2 + I2
    T = 0.5 * (d11 * t1d**2 + 2 * d12 * t1d * t2d + d22 * t2d**2)
    V = g * ((m1 * lc1 + m2 * l1) * math.cos(t1) + m2 * lc2 * math.cos(t1 + t2))
    return T + V


def energy_drift(acc, P, x0, steps: int = 1000, dt: float = 1e-3) -> float:
    """|E(end) - E(x0)| after ``steps`` RK4 steps of the unforced model ``acc(x, tau)``."""
    def rhs(x):
        return np.concatenate([x[2:], acc(x, [0.0])])

    x = np.array(x0, dtype=float)
    e0 = energy(x, P)
    for _ in range(steps):
        k1 = rhs(x)
        k2 = rhs(x + dt / 2 * k1)
        k3 = rhs(x + dt / 2 * k2)
        k4 = rhs(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return abs(energy(x, P) - e0)


def book_symbols():
    """The book's symbols of appendix A.4: the mass matrix, Coriolis and gravity terms (A.40-A.52)."""
    q1, q2, p1, p2, u = sp.symbols("q1 q2 p1 p2 u", real=True)
    m1, m2, l1, lc1, lc2, I1, I2, g = sp.symbols("m1 m2 l1 lc1 lc2 I1 I2 g", positive=True)
    m11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * sp.cos(q2)) + I1 + I2   # (A.40)
    m12 = m2 * (lc2**2 + l1 * lc2 * sp.cos(q2)) + I2                                   # (A.41)
    m22 = m2 * lc2**2 + I2                                                             # (A.42)
    h1 = -m2 * l1 * lc2 * sp.sin(q2) * p2**2 - 2 * m2 * l1 * lc2 * sp.sin(q2) * p2 * p1  # (A.43)
    h2 = m2 * l1 * lc2 * sp.sin(q2) * p1**2                                           # (A.44)
    phi1 = (m1 * lc1 + m2 * l1) * g * sp.cos(q1) + m2 * lc2 * g * sp.cos(q1 + q2)      # (A.45)
    phi2 = m2 * lc2 * g * sp.cos(q1 + q2)                                              # (A.46)
    Ml = m2 * l1 * lc2                                                                 # (A.48)
    M1 = m11 - 2 * Ml * sp.cos(q2)                                                     # (A.49)
    M2 = m2 * lc2**2 + I2                                                              # (A.50)
    phi_p = (m1 * lc1 + m2 * l1) * g                                                   # (A.51)
    phi_pp = m2 * lc2 * g                                                              # (A.52)
    return dict(q1=q1, q2=q2, p1=p1, p2=p2, u=u, params=dict(m1=m1, m2=m2, l1=l1, lc1=lc1, lc2=lc2,
                I1=I1, I2=I2, g=g), m11=m11, m12=m12, m22=m22, h1=h1, h2=h2, phi1=phi1, phi2=phi2,
                Ml=Ml, M1=M1, M2=M2, phi_p=phi_p, phi_pp=phi_pp)


def to_module(plant, expr, B, nf):
    """Substitute q1 = theta1 + pi/2 (Spong's / the book's q1 from the horizontal) and the symbols."""
    (t1, t2), (t1d, t2d) = plant.physical_model().q, plant.physical_model().p  # model order: theta1, theta2
    sub = {B["q1"]: t1 + sp.pi / 2, B["q2"]: t2, B["p1"]: t1d, B["p2"]: t2d}
    sub.update({B["params"][k]: nf.params[k] for k in B["params"]})
    return expr.subs(sub)


def close(a, b, nf, P, seed: int, n: int = 30) -> bool:
    """a == b numerically at ``n`` random states and the parameters ``P``."""
    syms = [nf.q1[0], nf.q2[0], nf.p1[0], nf.p2[0]]
    vals = {nf.params[k]: v for k, v in P.items()}
    fa = sp.lambdify(syms, sp.sympify(a).subs(vals), "math")
    fb = sp.lambdify(syms, sp.sympify(b).subs(vals), "math")
    rng = np.random.default_rng(seed)
    for _ in range(n):
        s = [*rng.uniform(-math.pi, math.pi, 2), *rng.uniform(-5, 5, 2)]
        if not math.isclose(fa(*s), fb(*s), rel_tol=1e-9, abs_tol=1e-9):
            return False
    return True
