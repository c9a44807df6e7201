"""Acrobot (plants.acrobot): the model against hand computations, Spong's
published acrobot equations written out by hand, energy conservation, and the
book's section 4.4 / appendix A.4 (see docs/book-errata.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import plants
from plants import acrobot as module
from .helpers import accelerations_fn as _numeric_model
from .two_link import book_symbols, close, energy_drift, to_module

PLANT = module.PLANT
P = dict(PLANT.params)
RNG_SEED = 20240404


def _spong_acrobot(q1, q2, q1d, q2d, tau, P):
    """Spong, "The swing up control problem for the Acrobot", IEEE Control Systems 1995, by hand.

    q1 is link 1 from the horizontal, q2 the elbow relative to link 1:
      d11 q1'' + d12 q2'' + h1 + phi1 = 0,   d12 q1'' + d22 q2'' + h2 + phi2 = tau.
    """
    m1, m2, l1, lc1, lc2, I1, I2, g = (P[k] for k in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "g"))
    d11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * np.cos(q2)) + I1 + I2
    d12 = m2 * (lc2**2 + l1 * lc2 * np.cos(q2)) + I2
    d22 = m2 * lc2**2 + I2
    h1 = -m2 * l1 * lc2 * np.sin(q2) * q2d**2 - 2 * m2 * l1 * lc2 * np.sin(q2) * q2d * q1d
    h2 = m2 * l1 * lc2 * np.sin(q2) * q1d**2
    phi2 = m2 * lc2 * g * np.cos(q1 + q2)
    phi1 = (m1 * lc1 + m2 * l1) * g * np.cos(q1) + phi2
    D = np.array([[d11, d12], [d12, d22]])
    return np.linalg.solve(D, np.array([-h1 - phi1, tau - h2 - phi2]))


def _spong_in_upright_coordinates(x, tau, P):
    theta1, theta2, theta1d, theta2d = x
    # this module's theta1 is from the upright: Spong's q1 = theta1 + pi/2; q2 = theta2
    return _spong_acrobot(theta1 + math.pi / 2, theta2, theta1d, theta2d, tau, P)


def test_registered_in_plants():
    assert plants.get("acrobot") is PLANT


def test_normal_form_vanishes_at_the_origin():
    nf = PLANT.normal_form()
    assert [str(s) for s in nf.q1] == ["theta1"] and [str(s) for s in nf.q2] == ["theta2"]
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    assert sp.simplify(nf.f[0].subs(zero)) == 0


def test_accelerations_match_spong_1995():
    acc = _numeric_model(PLANT)
    rng = np.random.default_rng(RNG_SEED)
    n = 0
    for _ in range(200):
        x = np.concatenate([rng.uniform(-math.pi, math.pi, 2), rng.uniform(-8.0, 8.0, 2)])
        tau = rng.uniform(-20.0, 20.0)
        params = {k: v * rng.uniform(0.5, 1.5) for k, v in P.items()}
        a = acc(x, [tau], params)
        ref = _spong_in_upright_coordinates(x, tau, {**P, **params})
        assert np.linalg.norm(a - ref) <= 1e-9 * np.linalg.norm(ref)
        n += 1
    assert n >= 100


def test_linearisation_is_unstable_upright():
    nf = PLANT.normal_form()
    t1, t2 = nf.q1[0], nf.q2[0]
    vals = {nf.params[k]: v for k, v in P.items()}
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    m11 = P["m1"] * P["lc1"] ** 2 + P["m2"] * (P["l1"] ** 2 + P["lc2"] ** 2 + 2 * P["l1"] * P["lc2"]) \
        + P["I1"] + P["I2"]
    m12 = P["m2"] * (P["lc2"] ** 2 + P["l1"] * P["lc2"]) + P["I2"]
    assert m11 == pytest.approx(4.663) and m12 == pytest.approx(2.33)
    # by hand: f ~ [(m1 lc1 + m2 l1 + m2 lc2) g theta1 + m2 lc2 g theta2] / m11, g = -m12 / m11
    f_t1 = float(sp.diff(nf.f[0], t1).subs(zero).subs(vals))
    f_t2 = float(sp.diff(nf.f[0], t2).subs(zero).subs(vals))
    g0 = float(nf.g[0].subs(zero).subs(vals))
    assert f_t1 == pytest.approx((P["m1"] * P["lc1"] + P["m2"] * (P["l1"] + P["lc2"])) * P["g"] / m11, rel=1e-12)
    assert f_t2 == pytest.approx(P["m2"] * P["lc2"] * P["g"] / m11, rel=1e-12)
    assert f_t1 == pytest.approx(5.2541, abs=1e-4) and f_t1 > 0
    assert g0 == pytest.approx(-m12 / m11, rel=1e-12)
    # open loop (tau = 0): M0 q'' = G0 q, one real unstable pair and one oscillatory pair
    acc = _numeric_model(PLANT)
    eps = 1e-7
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        A[2:, j] = (acc(dx, [0.0]) - acc(-dx, [0.0])) / (2 * eps)
    M0 = np.array([[m11, m12], [m12, P["m2"] * P["lc2"] ** 2 + P["I2"]]])
    gl = P["g"]
    G0 = np.array([[(P["m1"] * P["lc1"] + P["m2"] * (P["l1"] + P["lc2"])) * gl, P["m2"] * P["lc2"] * gl],
                   [P["m2"] * P["lc2"] * gl, P["m2"] * P["lc2"] * gl]])
    mu = np.linalg.eigvals(np.linalg.solve(M0, G0))          # lambda^2
    expected = np.sort_complex(np.concatenate([np.sqrt(mu.astype(complex)), -np.sqrt(mu.astype(complex))]))
    got = np.sort_complex(np.linalg.eigvals(A))
    assert got == pytest.approx(expected, abs=1e-5)
    assert (mu > 0).all()  # both upright modes diverge: lambda = +-sqrt(mu)
    assert np.sqrt(np.sort(mu)) == pytest.approx([2.2389, 6.0980], abs=1e-3)


def test_unforced_motion_conserves_energy():
    drift = energy_drift(_numeric_model(PLANT), P, [math.pi - 0.7, 0.9, 0.0, 1.0])
    assert drift <= 1e-8 * 30.0  # scale: (m1 lc1 + m2 (l1 + lc2)) g ~ 24.5 J


# -- the book's normal form, input map and partial derivatives, in Spong's coordinates -----------------

def _to_module(expr, B, nf):
    return to_module(PLANT, expr, B, nf)


def _close(a, b, nf):
    return close(a, b, nf, P, seed=RNG_SEED + 1)


def test_book_normal_form_a54_agrees_in_spongs_coordinates():
    """(4.67.b)/(A.54.b) f = -(h1 + phi1)/m11 and (A.54.c) g = -m12/m11 are right in the book's
    own coordinates (q1 from the horizontal); this module's are the same functions of theta1 + pi/2."""
    nf = PLANT.normal_form()
    B = book_symbols()
    f_book = _to_module(-(B["h1"] / B["m11"] + B["phi1"] / B["m11"]), B, nf)
    g_book = _to_module(-B["m12"] / B["m11"], B, nf)
    assert _close(nf.f[0], f_book, nf)
    assert _close(nf.g[0], g_book, nf)
    # the book's origin (q1 = 0: link 1 horizontal) is not an equilibrium: f(0) = -phi1(0)/m11 != 0
    vals = {B["params"][k]: P[k] for k in B["params"]}
    zero = {B["q1"]: 0, B["q2"]: 0, B["p1"]: 0, B["p2"]: 0}
    assert float((-(B["h1"] + B["phi1"]) / B["m11"]).subs(zero).subs(vals)) == pytest.approx(-24.5 / 4.663, rel=1e-9)


def test_book_input_map_a53_has_a_spurious_factor():
    """(A.53) multiplies the right input map by m11/Delta."""
    nf = PLANT.normal_form()
    B = book_symbols()
    delta = B["m11"] * B["m22"] - B["m12"] ** 2
    inner = (B["m11"] * B["h2"] - B["m12"] * B["h1"] + B["m11"] * B["phi2"] - B["m12"] * B["phi1"]) / B["m11"] \
        + delta / B["m11"] * B["u"]
    u_mod = nf.u[0]
    right = _to_module(inner, B, nf).subs(B["u"], u_mod)
    printed = _to_module(B["m11"] / delta * inner, B, nf).subs(B["u"], u_mod)
    derived = nf.alpha[0] + nf.beta[0, 0] * u_mod
    for u_val in (0.0, 3.0, -7.0):
        assert _close(derived.subs(u_mod, u_val), right.subs(u_mod, u_val), nf)
        assert not _close(derived.subs(u_mod, u_val), printed.subs(u_mod, u_val), nf)


def test_book_partial_derivatives_4_78_4_84():
    B = book_symbols()
    q1, q2, p1, p2 = B["q1"], B["q2"], B["p1"], B["p2"]
    m11, Ml, M1, M2, phi_p, phi_pp = B["m11"], B["Ml"], B["M1"], B["M2"], B["phi_p"], B["phi_pp"]
    f = -(B["h1"] + B["phi1"]) / m11
    g = -B["m12"] / m11
    nf = PLANT.normal_form()

    def same(a, b):
        return _close(_to_module(a, B, nf), _to_module(b, B, nf), nf)

    assert same(sp.diff(f, p1), 2 * Ml * sp.sin(q2) * p2 / m11)                               # (4.78) right
    assert not same(sp.diff(f, p2), -4 * Ml * sp.sin(q2) * (p2 - p1) / m11)                   # (4.79) wrong
    assert same(sp.diff(f, p2), 2 * Ml * sp.sin(q2) * (p2 + p1) / m11)
    assert sp.diff(g, q1) == 0                                                                 # (4.80) right
    assert not same(sp.diff(g, q2), -M1 * (M2 + Ml) * sp.sin(q2) / m11**2)                    # (4.81) wrong
    assert same(sp.diff(g, q2), Ml * (M1 - 2 * M2) * sp.sin(q2) / m11**2)
    assert same(sp.diff(f, q1), (phi_p * sp.sin(q1) + phi_pp * sp.sin(q1 + q2)) / m11)        # (4.82) right
    printed_483 = (Ml * sp.cos(q2) * (p2**2 - 2 * p2 * p1) + phi_pp * sp.sin(q1 + q2) + 2 * Ml * sp.sin(q2)) / m11
    assert not same(sp.diff(f, q2), printed_483)                                               # (4.83) wrong
    assert same(sp.diff(f, q2),
                (Ml * sp.cos(q2) * (p2**2 + 2 * p2 * p1) + phi_pp * sp.sin(q1 + q2) + 2 * Ml * sp.sin(q2) * f) / m11)
    gsym = sp.Symbol("gsym")
    printed_484 = (2 * (1 + 2 * gsym) * Ml**2 * sp.sin(q2) ** 2 + m11 * (1 + 2 * gsym) * Ml * sp.cos(q2)) / m11**2
    assert not same(sp.diff(g, q2, 2), printed_484.subs(gsym, g))                            # (4.84) wrong
