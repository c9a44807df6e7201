"""TORA (plants.tora): the model against hand computations, the independently
written normalised benchmark of Bupp, Bernstein & Coppola, energy conservation,
and the book's section 4.2 / appendix A.2 (see docs/book-errata.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import plants
from plants import tora as module
from .helpers import accelerations_fn as _numeric_model, scalar_normal_form_fns as _numeric_normal_form

PLANT = module.PLANT
P = dict(PLANT.params)
RNG_SEED = 20240202


def test_registered_in_plants():
    assert plants.get("tora") is PLANT


def test_normal_form_vanishes_at_the_origin():
    nf = PLANT.normal_form()
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    assert sp.simplify(nf.f[0].subs(zero)) == 0


def test_linearisation_is_an_oscillator():
    nf = PLANT.normal_form()
    x = nf.q1[0]
    vals = {nf.params[k]: v for k, v in P.items()}
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    stiffness = float(sp.diff(nf.f[0], x).subs(zero).subs(vals))
    g0 = float(nf.g[0].subs(zero).subs(vals))
    # by hand: f = -K x / (M + m) + ..., g = -m r cos(theta) / (M + m)
    assert stiffness == pytest.approx(-P["K"] / (P["M"] + P["m"]), rel=1e-12)
    assert stiffness == pytest.approx(-103.448, abs=1e-3) and stiffness < 0
    assert g0 == pytest.approx(-P["m"] * P["r"] / (P["M"] + P["m"]), rel=1e-12)
    # open loop (tau = 0): omega^2 = K m22 / det(M0), a double zero for the rotor
    acc = _numeric_model(PLANT)
    eps = 1e-7
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        A[2:, j] = (acc(dx, [0.0]) - acc(-dx, [0.0])) / (2 * eps)
    eig = np.linalg.eigvals(A)
    m22 = P["J"] + P["m"] * P["r"] ** 2
    omega = math.sqrt(P["K"] * m22 / ((P["M"] + P["m"]) * m22 - (P["m"] * P["r"]) ** 2))
    assert omega == pytest.approx(math.sqrt(P["K"] / P["M"]), rel=1e-12)  # I = 0: the rotor mass moves with x
    assert np.sort(eig.imag) == pytest.approx([-omega, 0.0, 0.0, omega], abs=1e-5)
    assert np.abs(eig.real).max() < 1e-5


def _bupp_bernstein_coppola(x, tau, P):
    """The normalised TORA benchmark (Bupp, Bernstein & Coppola, IJRNC 8, 1998), by hand.

    xi'' = -xi + eps (theta'^2 sin theta - theta'' cos theta),
    theta'' = -eps cos(theta) xi'' + v, in the time s = omega t, omega^2 = k / (M + m),
    xi = sqrt((M + m) / (I + m e^2)) x, eps = m e / sqrt((I + m e^2)(M + m)),
    v = (M + m) N / (k (I + m e^2)). Returns the physical accelerations.
    """
    xc, th, xcd, thd = x
    M, m, e, I, k = P["M"], P["m"], P["r"], P["J"], P["K"]
    J = I + m * e**2
    omega = math.sqrt(k / (M + m))
    scale = math.sqrt(J / (M + m))
    eps = m * e / math.sqrt(J * (M + m))
    xi, xi_s, th_s = xc / scale, xcd / (scale * omega), thd / omega
    v = (M + m) * tau / (k * J)
    A = np.array([[1.0, eps * math.cos(th)], [eps * math.cos(th), 1.0]])
    b = np.array([-xi + eps * th_s**2 * math.sin(th), v])
    xi_ss, th_ss = np.linalg.solve(A, b)
    return np.array([omega**2 * scale * xi_ss, omega**2 * th_ss])


def test_accelerations_match_the_normalised_benchmark():
    acc = _numeric_model(PLANT)
    rng = np.random.default_rng(RNG_SEED)
    for i in range(200):
        x = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-math.pi, math.pi),
                      rng.uniform(-5.0, 5.0), rng.uniform(-30.0, 30.0)])
        tau = rng.uniform(-1.0, 1.0)
        params = {k: v * rng.uniform(0.5, 1.5) for k, v in P.items()}
        params["J"] = 0.0 if i % 2 else rng.uniform(1e-5, 1e-2)  # the default point mass and a real rotor
        a = acc(x, [tau], params)
        ref = _bupp_bernstein_coppola(x, tau, {**P, **params})
        assert np.linalg.norm(a - ref) <= 1e-9 * np.linalg.norm(ref)


def _energy(x, P):
    xc, th, xcd, thd = x
    m, r = P["m"], P["r"]
    T = 0.5 * (P["M"] + m) * xcd**2 + m * r * math.cos(th) * xcd * thd + 0.5 * (P["J"] + m * r**2) * thd**2
    return T + 0.5 * P["K"] * xc**2


def test_unforced_motion_conserves_energy():
    acc = _numeric_model(PLANT)

    def rhs(x):
        return np.concatenate([x[2:], acc(x, [0.0])])

    x = np.array([0.2, 0.4, 0.0, 15.0])
    e0 = _energy(x, P)
    dt = 2e-4
    for _ in range(2500):
        k1 = rhs(x)
        k2 = rhs(x + dt / 2 * k1)
        k3 = rhs(x + dt / 2 * k2)
        k4 = rhs(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert abs(_energy(x, P) - e0) <= 1e-8 * e0


def test_horizontal_plane_has_no_gravity():
    """(A.15) puts a gravity term on the rotor; in the horizontal plane every rotor angle is an equilibrium."""
    acc = _numeric_model(PLANT)
    for th in np.linspace(-math.pi, math.pi, 13):
        assert np.abs(acc([0.0, th, 0.0, 0.0], [0.0])).max() < 1e-14


def test_book_normal_form_4_25():
    """(4.25.b)-(4.25.e) hold once p1^2 is p2^2 and k3 = +K/(M+m); as printed they do not."""
    f, g = _numeric_normal_form(PLANT)
    k2 = P["m"] * P["r"] / (P["M"] + P["m"])
    k3_right = P["K"] / (P["M"] + P["m"])
    k3_printed = -P["K"] / (P["M"] + P["m"])   # (4.25.e)
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(50):
        q1, q2 = rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi)
        p1, p2 = rng.uniform(-5, 5, 2)
        assert g(q1, q2, p1, p2) == pytest.approx(-k2 * math.cos(q2), rel=1e-12, abs=1e-15)  # (4.25.c)
        right = -k3_right * q1 + k2 * math.sin(q2) * p2**2
        printed = -k3_printed * q1 + k2 * math.sin(q2) * p1**2                               # (4.25.b)
        assert f(q1, q2, p1, p2) == pytest.approx(right, rel=1e-12, abs=1e-12)
        assert f(q1, q2, p1, p2) != pytest.approx(printed, rel=1e-3)
    # the printed k3 turns the spring into a negative stiffness: +103 s^-2 instead of -103 s^-2
    assert -k3_printed == pytest.approx(103.448, abs=1e-3)


def test_book_partial_derivatives_4_36_4_42():
    nf = PLANT.normal_form()
    q1, q2, p1, p2 = nf.q1[0], nf.q2[0], nf.p1[0], nf.p2[0]
    k2 = nf.params["m"] * nf.params["r"] / (nf.params["M"] + nf.params["m"])
    f, g = nf.f[0], nf.g[0]
    assert sp.simplify(sp.diff(f, p1)) == 0                                   # (4.36) says 2 k2 sin(q2) p1
    assert sp.simplify(sp.diff(f, p2) - 2 * k2 * sp.sin(q2) * p2) == 0
    assert sp.simplify(sp.diff(g, q2) - k2 * sp.sin(q2)) == 0                 # (4.39) says -k2 cos(q2)
    assert sp.simplify(sp.diff(g, q2, 2) - k2 * sp.cos(q2)) == 0              # (4.42) says k2 sin(q2)
    assert sp.simplify(sp.diff(f, q2) - k2 * sp.cos(q2) * p2**2) == 0         # (4.41) has p1^2
    assert sp.simplify(sp.diff(f, q1) + nf.params["K"] / (nf.params["M"] + nf.params["m"])) == 0  # (4.40): -k3
