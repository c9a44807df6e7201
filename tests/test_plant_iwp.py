"""Inertia wheel pendulum (plants.iwp): the model against hand computations,
an independently written published model, energy conservation, and the book's
section 4.1 / appendix A.1 (see docs/book-errata.md for where the book is wrong)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import plants
from plants import iwp as module
from .helpers import accelerations_fn as _numeric_model, scalar_normal_form_fns as _numeric_normal_form

PLANT = module.PLANT
P = dict(PLANT.params)
RNG_SEED = 20240101


def _m11(P):
    return P["m1"] * P["l1"] ** 2 + P["m2"] * P["l2"] ** 2 + P["I1"] + P["I2"]


def _m0g(P):
    return (P["m1"] * P["l1"] + P["m2"] * P["l2"]) * P["g"]


def test_registered_in_plants():
    assert plants.get("iwp") is PLANT


def test_normal_form_vanishes_at_the_origin():
    nf = PLANT.normal_form()
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    assert sp.simplify(nf.f[0].subs(zero)) == 0
    assert nf.f.shape == (1, 1) and nf.g.shape == (1, 1)


def test_linearisation_is_an_inverted_pendulum():
    nf = PLANT.normal_form()
    th = nf.q1[0]
    vals = {nf.params[k]: v for k, v in P.items()}
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    stiffness = float(sp.diff(nf.f[0], th).subs(zero).subs(vals))
    g0 = float(nf.g[0].subs(zero).subs(vals))
    # by hand: f = m0 g sin(theta) / m11, g = -I2 / m11
    assert stiffness == pytest.approx(_m0g(P) / _m11(P), rel=1e-12)
    assert stiffness == pytest.approx(77.210, abs=1e-3) and stiffness > 0
    assert g0 == pytest.approx(-P["I2"] / _m11(P), rel=1e-12)
    # open loop (tau = 0): lambda^2 = m0 g / (m11 - I2); the wheel adds a double zero
    acc = _numeric_model(PLANT)
    eps = 1e-7
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        A[2:, j] = (acc(dx, [0.0]) - acc(-dx, [0.0])) / (2 * eps)
    eig = np.sort(np.linalg.eigvals(A).real)
    lam = math.sqrt(_m0g(P) / (_m11(P) - P["I2"]))
    assert eig == pytest.approx([-lam, 0.0, 0.0, lam], abs=1e-5)
    assert lam == pytest.approx(8.811, abs=1e-3)


def _spong_corke_lozano(x, tau, P):
    """Reaction wheel pendulum of Spong, Corke & Lozano (Automatica 37, 2001), by hand.

    d11 q1'' + d12 q2'' - mbar g sin q1 = 0,  d21 q1'' + d22 q2'' = tau,
    d11 = m1 lc1^2 + m2 l1^2 + I1 + I2, d12 = d21 = d22 = I2, mbar = m1 lc1 + m2 l1,
    q1 from the upright, q2 the wheel relative to the link. Their lc1 and l1 are
    this module's l1 (link centre of mass) and l2 (wheel axle).
    """
    q1 = x[0]
    m1, m2, I1, I2, lc1, l1, g = P["m1"], P["m2"], P["I1"], P["I2"], P["l1"], P["l2"], P["g"]
    d11 = m1 * lc1**2 + m2 * l1**2 + I1 + I2
    D = np.array([[d11, I2], [I2, I2]])
    rhs = np.array([(m1 * lc1 + m2 * l1) * g * np.sin(q1), tau])
    return np.linalg.solve(D, rhs)


def test_accelerations_match_spong_corke_lozano():
    acc = _numeric_model(PLANT)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        x = np.concatenate([rng.uniform(-math.pi, math.pi, 2), rng.uniform(-20.0, 20.0, 2)])
        tau = rng.uniform(-0.05, 0.05)
        params = {k: v * rng.uniform(0.5, 1.5) for k, v in P.items()}
        a = acc(x, [tau], params)
        ref = _spong_corke_lozano(x, tau, {**P, **params})
        assert np.linalg.norm(a - ref) <= 1e-9 * np.linalg.norm(ref)


def _energy(x, P):
    th, ph, thd, phd = x
    T = 0.5 * (P["m1"] * P["l1"] ** 2 + P["m2"] * P["l2"] ** 2 + P["I1"]) * thd**2 \
        + 0.5 * P["I2"] * (thd + phd) ** 2
    V = _m0g(P) * math.cos(th)
    return T + V


def test_unforced_motion_conserves_energy():
    acc = _numeric_model(PLANT)

    def rhs(x):
        return np.concatenate([x[2:], acc(x, [0.0])])

    x = np.array([math.pi - 0.8, 0.3, 0.5, -20.0])  # a large swing about the hanging position
    e0 = _energy(x, P)
    dt = 1e-3
    for _ in range(1000):
        k1 = rhs(x)
        k2 = rhs(x + dt / 2 * k1)
        k3 = rhs(x + dt / 2 * k2)
        k4 = rhs(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert abs(_energy(x, P) - e0) <= 1e-8 * (abs(e0) + _m0g(P))


def test_book_normal_form_structure():
    """(4.1.c)/(A.9) g = -m12/m11 agrees; (4.1.b)/(A.8) f carries a spurious m21 = I2 factor."""
    f, g = _numeric_normal_form(PLANT)
    m11 = _m11(P)
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(20):
        th, ph, thd, phd = rng.uniform(-3, 3, 4)
        assert g(th, ph, thd, phd) == pytest.approx(-P["I2"] / m11, rel=1e-12)        # (4.1.c)
        derived = _m0g(P) / m11 * math.sin(th)
        assert f(th, ph, thd, phd) == pytest.approx(derived, rel=1e-12, abs=1e-15)
        book_f = P["I2"] * _m0g(P) / m11 * math.sin(th)                              # (4.1.b) as printed
        if abs(math.sin(th)) > 1e-3:
            assert f(th, ph, thd, phd) / book_f == pytest.approx(1.0 / P["I2"], rel=1e-9)


def test_book_input_map_a6_needs_gravity():
    """(A.6): tau = (m22 - m21 m12/m11) u + (m21 m0 / m11) sin q1 is right once g multiplies m0."""
    nf = PLANT.normal_form()
    vals = {nf.params[k]: v for k, v in P.items()}
    th = nf.q1[0]
    u = nf.u[0]
    m11 = _m11(P)
    tau = (nf.alpha[0] + nf.beta[0, 0] * u).subs(vals)
    for th_v, u_v in [(0.3, 2.0), (-1.1, -5.0), (2.5, 0.7)]:
        expected = (P["I2"] - P["I2"] ** 2 / m11) * u_v + P["I2"] * _m0g(P) / m11 * math.sin(th_v)
        printed = (P["I2"] - P["I2"] ** 2 / m11) * u_v + P["I2"] * (_m0g(P) / P["g"]) / m11 * math.sin(th_v)
        got = float(tau.subs({th: th_v, u: u_v}))
        assert got == pytest.approx(expected, rel=1e-12)
        assert got != pytest.approx(printed, rel=1e-3)


def test_book_numeric_mass_matrix_and_f_g_eq_4_21_4_22():
    """(4.21)-(4.22) against Table 4.1: m12 = m22 = I2 agrees; m11 = 4.45e-3 does not follow from
    the table (the table gives 4.597e-3); the printed f = 1.99e-3 sin q1 is m21 m0 g / m11 with the
    printed m11 (the spurious m21 of (4.1.b)); the physical f is 77.2 sin q1."""
    m = PLANT.physical_model()
    vals = {m.params[k]: v for k, v in P.items()}
    M0 = np.array(m.mass_matrix.subs(vals).subs({s: 0 for s in m.q}), dtype=float)
    assert M0[0, 1] == M0[1, 0] == M0[1, 1] == pytest.approx(24.95e-6, rel=1e-12)
    assert M0[0, 0] == pytest.approx(4.5967e-3, rel=1e-4)
    assert M0[0, 0] != pytest.approx(4.45e-3, rel=0.02)              # book's (4.21) entry is 3.3 % low
    assert -P["I2"] / M0[0, 0] == pytest.approx(-5.428e-3, rel=1e-3)  # book's (4.22.b): -5.60e-3
    assert P["I2"] * _m0g(P) / 4.45e-3 == pytest.approx(1.99e-3, abs=5e-6)  # how (4.22.a) was computed
    assert _m0g(P) / M0[0, 0] == pytest.approx(77.21, abs=0.01)         # the physical f coefficient
