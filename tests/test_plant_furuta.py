"""Furuta pendulum (plants.furuta): the model against hand computations, the
independently written model of Cazzolato & Prime, energy conservation, and the
book's section 4.3 / appendix A.3 (see docs/book-errata.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import plants
from plants import furuta as module
from .helpers import accelerations_fn as _numeric_model, scalar_normal_form_fns as _numeric_normal_form

PLANT = module.PLANT
P = dict(PLANT.params)
RNG_SEED = 20240303


def _J2hat(P):
    return P["J2"] + P["m2"] * P["l2"] ** 2


def test_registered_in_plants():
    assert plants.get("furuta") is PLANT


def test_normal_form_vanishes_at_the_origin():
    nf = PLANT.normal_form()
    assert [str(s) for s in nf.q1] == ["theta"] and [str(s) for s in nf.q2] == ["phi"]
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    assert sp.simplify(nf.f[0].subs(zero)) == 0
    assert not nf.f.has(nf.q2[0]) and not nf.g.has(nf.q2[0])  # the arm angle is cyclic


def test_linearisation_is_an_inverted_pendulum():
    nf = PLANT.normal_form()
    th = nf.q1[0]
    vals = {nf.params[k]: v for k, v in P.items()}
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    stiffness = float(sp.diff(nf.f[0], th).subs(zero).subs(vals))
    g0 = float(nf.g[0].subs(zero).subs(vals))
    # by hand: f = m2 g l2 sin(theta) / (J2 + m2 l2^2) + ..., g = -m2 L1 l2 cos(theta) / (J2 + m2 l2^2)
    assert stiffness == pytest.approx(P["m2"] * P["g"] * P["l2"] / _J2hat(P), rel=1e-12)
    assert stiffness == pytest.approx(30.8546, abs=1e-3) and stiffness > 0
    assert g0 == pytest.approx(-P["m2"] * P["L1"] * P["l2"] / _J2hat(P), rel=1e-12)
    assert g0 == pytest.approx(-0.47178, abs=1e-5)
    # open loop (tau = 0): lambda^2 = m2 g l2 (J1 + m2 L1^2) / det(M0); the arm adds a double zero
    acc = _numeric_model(PLANT)
    eps = 1e-7
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        A[2:, j] = (acc(dx, [0.0]) - acc(-dx, [0.0])) / (2 * eps)
    J0 = P["J1"] + P["m2"] * P["L1"] ** 2
    det = J0 * _J2hat(P) - (P["m2"] * P["L1"] * P["l2"]) ** 2
    lam = math.sqrt(P["m2"] * P["g"] * P["l2"] * J0 / det)
    assert np.sort(np.linalg.eigvals(A).real) == pytest.approx([-lam, 0.0, 0.0, lam], abs=1e-5)
    assert lam == pytest.approx(5.6827, abs=1e-3)


def _cazzolato_prime(x, tau, P):
    """Cazzolato & Prime, "On the dynamics of the Furuta pendulum" (J. Control Sci. Eng. 2011),
    slender links, no damping, by hand, in their coordinates: theta2 the pendulum angle from
    hanging down, J0 = J1 + m2 L1^2 (J1: arm about the axis), J2h = J2 + m2 l2^2:

      (J0 + J2h s^2) th1'' + m2 L1 l2 c th2'' - m2 L1 l2 s th2'^2 + 2 J2h s c th1' th2' = tau1
      m2 L1 l2 c th1'' + J2h th2'' - J2h s c th1'^2 + g m2 l2 s = tau2

    This module's theta (from the upright, the other sense of rotation) is pi - theta2.
    """
    phi, theta, phid, thetad = x
    th2, th2d = math.pi - theta, -thetad
    J1, L1, m2, l2, J2, g = (P[k] for k in ("J1", "L1", "m2", "l2", "J2", "g"))
    J0, J2h = J1 + m2 * L1**2, J2 + m2 * l2**2
    s, c = math.sin(th2), math.cos(th2)
    D = np.array([[J0 + J2h * s**2, m2 * L1 * l2 * c], [m2 * L1 * l2 * c, J2h]])
    rhs = np.array([tau - (-m2 * L1 * l2 * s * th2d**2 + 2 * J2h * s * c * phid * th2d),
                    0.0 - (-J2h * s * c * phid**2 + g * m2 * l2 * s)])
    phidd, th2dd = np.linalg.solve(D, rhs)
    return np.array([phidd, -th2dd])


def test_accelerations_match_cazzolato_prime():
    acc = _numeric_model(PLANT)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        x = np.concatenate([rng.uniform(-math.pi, math.pi, 2), rng.uniform(-15.0, 15.0, 2)])
        tau = rng.uniform(-0.5, 0.5)
        params = {k: v * rng.uniform(0.5, 1.5) for k, v in P.items()}
        a = acc(x, [tau], params)
        ref = _cazzolato_prime(x, tau, {**P, **params})
        assert np.linalg.norm(a - ref) <= 1e-9 * np.linalg.norm(ref)


def _book_a23(x, tau, P, *, corrected):
    """(A.23)-(A.30) with the table's l1 as the arm length L1 (A.24 writes l1, A.25 writes L1).

    ``corrected``: gravity on the pendulum's own centre of mass (l2, not l1, in A.30) and the
    pendulum's inertia J2 about the vertical (J2 sin^2 q2 in A.24, J2 in A.27-A.28).
    """
    q1, q2, q1d, q2d = x
    J1, L1, m2, l2, J2, g = (P[k] for k in ("J1", "L1", "m2", "l2", "J2", "g"))
    l1 = L1
    Jp = m2 * l2**2 + (J2 if corrected else 0.0)
    s, c = math.sin(q2), math.cos(q2)
    m11 = J1 + m2 * l1**2 + Jp * s**2
    m12 = m2 * L1 * l2 * c
    m22 = J2 + m2 * l2**2
    h1 = 2 * Jp * s * c * q1d * q2d - m2 * L1 * l2 * s * q2d**2
    h2 = -Jp * s * c * q1d**2
    g2 = -m2 * g * (l2 if corrected else l1) * s
    return np.linalg.solve(np.array([[m11, m12], [m12, m22]]), np.array([tau - h1, -h2 - g2]))


def test_book_appendix_model_a23_a30():
    """A.24-A.28 are a point-mass pendulum for the arm axis and A.30 uses the arm length for
    the pendulum's gravity: with both corrected the appendix model is this module's."""
    acc = _numeric_model(PLANT)
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(50):
        x = np.concatenate([rng.uniform(-1.5, 1.5, 2), rng.uniform(-5.0, 5.0, 2)])
        tau = rng.uniform(-0.5, 0.5)
        a = acc(x, [tau])
        assert np.linalg.norm(a - _book_a23(x, tau, P, corrected=True)) <= 1e-9 * np.linalg.norm(a)
        assert np.linalg.norm(a - _book_a23(x, tau, P, corrected=False)) > 1e-3 * np.linalg.norm(a)
    # the printed gravity row alone: upright stiffness m2 g l1 / (J2 + m2 l2^2) = 21.5 instead of 30.9
    assert P["m2"] * P["g"] * P["L1"] / _J2hat(P) == pytest.approx(21.53, abs=0.01)


def _energy(x, P):
    phi, th, phid, thd = x
    J0 = P["J1"] + P["m2"] * P["L1"] ** 2
    T = 0.5 * (J0 + _J2hat(P) * math.sin(th) ** 2) * phid**2 \
        + P["m2"] * P["L1"] * P["l2"] * math.cos(th) * phid * thd + 0.5 * _J2hat(P) * thd**2
    return T + P["m2"] * P["g"] * P["l2"] * math.cos(th)


def test_unforced_motion_conserves_energy():
    acc = _numeric_model(PLANT)

    def rhs(x):
        return np.concatenate([x[2:], acc(x, [0.0])])

    x = np.array([0.0, math.pi - 1.0, 3.0, 0.0])
    e0 = _energy(x, P)
    dt = 1e-3
    for _ in range(1000):
        k1 = rhs(x)
        k2 = rhs(x + dt / 2 * k1)
        k3 = rhs(x + dt / 2 * k2)
        k4 = rhs(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert abs(_energy(x, P) - e0) <= 1e-8 * (abs(e0) + P["m2"] * P["g"] * P["l2"])


def test_book_normal_form_4_46_is_the_non_collocated_one():
    """(4.46.b)-(4.46.f) are phi'' = F + G theta'' (the pendulum's acceleration as input, as A.32
    and A.33 do), not the collocated theta'' = f + g phi'' that (4.46.a) claims. With
    k1 = (J2 + m2 l2^2)/(m2 L1 l2), k2 = g/L1 (printed g l1/(L1 l2)) and k3 = k1 (printed l2/L1,
    the point-mass value) it holds; the collocated f, g are then -F/G and 1/G."""
    acc = _numeric_model(PLANT)
    f, g = _numeric_normal_form(PLANT)
    L1, l2, m2, gr = P["L1"], P["l2"], P["m2"], P["g"]
    k1 = _J2hat(P) / (m2 * L1 * l2)
    k2 = gr / L1
    k3 = k1
    k2_printed = gr * L1 / (L1 * l2)
    rng = np.random.default_rng(RNG_SEED + 2)
    for _ in range(50):
        phi, th = rng.uniform(-1.4, 1.4, 2)
        phid, thd = rng.uniform(-5.0, 5.0, 2)
        tau = rng.uniform(-0.5, 0.5)
        phidd, thdd = acc([phi, th, phid, thd], [tau])
        F = k2 * math.tan(th) + k3 * math.sin(th) * phid**2
        G = -k1 / math.cos(th)                                            # (4.46.c); A.35 has k1 cos(q2)
        assert phidd == pytest.approx(F + G * thdd, rel=1e-9, abs=1e-9)
        F_printed = k2_printed * math.tan(th) + (l2 / L1) * math.sin(th) * phid**2
        assert phidd != pytest.approx(F_printed + G * thdd, rel=1e-4, abs=1e-6)
        # the collocated normal form of this project
        assert f(th, phi, thd, phid) == pytest.approx(-F / G, rel=1e-9, abs=1e-12)
        assert g(th, phi, thd, phid) == pytest.approx(1.0 / G, rel=1e-9)
    # at the origin the book's g is -2.12; the collocated g is -0.472
    assert -k1 == pytest.approx(-2.1196, abs=1e-4)


def test_book_partial_derivatives_4_57_4_63():
    """The partials are those of the non-collocated F, G; (4.63) has the wrong sign."""
    q2, p1 = sp.symbols("q2 p1", real=True)
    k1, k2, k3 = sp.symbols("k1 k2 k3", positive=True)
    F = k2 * sp.tan(q2) + k3 * sp.sin(q2) * p1**2
    G = -k1 / sp.cos(q2)
    assert sp.simplify(sp.diff(F, p1) - 2 * k3 * sp.sin(q2) * p1) == 0                      # (4.57)
    assert sp.simplify(sp.diff(G, q2) + k1 * sp.sec(q2) * sp.tan(q2)) == 0                  # (4.60)
    assert sp.simplify(sp.diff(F, q2) - (k2 * sp.sec(q2) ** 2 + k3 * sp.cos(q2) * p1**2)) == 0  # (4.62)
    printed_463 = k1 * sp.sec(q2) * (sp.tan(q2) ** 2 + sp.sec(q2) ** 2)
    assert sp.simplify(sp.diff(G, q2, 2) + printed_463) == 0                                # (4.63): sign
