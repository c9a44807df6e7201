"""Pendubot (plants.pendubot): the model against hand computations, Spong's
two-link equations written out by hand, energy conservation, and the book's
section 4.5 / appendix A.5 (see docs/book-errata.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import plants
from plants import pendubot as module
from .helpers import accelerations_fn as _numeric_model
from .two_link import book_symbols, close, energy_drift, to_module

PLANT = module.PLANT
P = dict(PLANT.params)
RNG_SEED = 20240505


def _spong_pendubot(q1, q2, q1d, q2d, tau, P):
    """Spong's two-link robot (Spong 1995; Spong & Block, "The Pendubot", 1995), by hand,
    driven at the shoulder. q1 is link 1 from the horizontal, q2 the elbow relative to link 1:
      d11 q1'' + d12 q2'' + h1 + phi1 = tau,   d12 q1'' + d22 q2'' + h2 + phi2 = 0.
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
    return np.linalg.solve(D, np.array([tau - h1 - phi1, -h2 - phi2]))


def _spong_in_upright_coordinates(x, tau, P):
    theta1, theta2, theta1d, theta2d = x
    # this module's theta1 is from the upright: Spong's q1 = theta1 + pi/2; q2 = theta2
    return _spong_pendubot(theta1 + math.pi / 2, theta2, theta1d, theta2d, tau, P)


def test_registered_in_plants():
    assert plants.get("pendubot") is PLANT


def test_normal_form_vanishes_at_the_origin():
    nf = PLANT.normal_form()
    assert [str(s) for s in nf.q1] == ["theta2"] and [str(s) for s in nf.q2] == ["theta1"]
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    assert sp.simplify(nf.f[0].subs(zero)) == 0


def test_accelerations_match_spong():
    acc = _numeric_model(PLANT)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(200):
        x = np.concatenate([rng.uniform(-math.pi, math.pi, 2), rng.uniform(-8.0, 8.0, 2)])
        tau = rng.uniform(-40.0, 40.0)
        params = {k: v * rng.uniform(0.5, 1.5) for k, v in P.items()}
        a = acc(x, [tau], params)
        ref = _spong_in_upright_coordinates(x, tau, {**P, **params})
        assert np.linalg.norm(a - ref) <= 1e-9 * np.linalg.norm(ref)


def test_linearisation_is_unstable_upright():
    nf = PLANT.normal_form()
    t2, t1 = nf.q1[0], nf.q2[0]
    vals = {nf.params[k]: v for k, v in P.items()}
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    m22 = P["m2"] * P["lc2"] ** 2 + P["I2"]
    m21 = m22 + P["m2"] * P["l1"] * P["lc2"]
    # by hand: f = m2 lc2 g sin(theta1 + theta2) / m22 + ..., g = -m21 / m22
    f_t2 = float(sp.diff(nf.f[0], t2).subs(zero).subs(vals))
    f_t1 = float(sp.diff(nf.f[0], t1).subs(zero).subs(vals))
    g0 = float(nf.g[0].subs(zero).subs(vals))
    assert f_t2 == pytest.approx(P["m2"] * P["lc2"] * P["g"] / m22, rel=1e-12)
    assert f_t1 == pytest.approx(f_t2, rel=1e-12)
    assert f_t2 == pytest.approx(7.3684, abs=1e-4) and f_t2 > 0
    assert g0 == pytest.approx(-m21 / m22, rel=1e-12)
    assert g0 == pytest.approx(-1.75188, abs=1e-5)
    # open loop (tau = 0): the same robot as the acrobot, both upright modes diverge
    acc = _numeric_model(PLANT)
    eps = 1e-7
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        A[2:, j] = (acc(dx, [0.0]) - acc(-dx, [0.0])) / (2 * eps)
    eig = np.sort(np.linalg.eigvals(A).real)
    assert eig == pytest.approx([-6.0980, -2.2389, 2.2389, 6.0980], abs=1e-3)


def test_unforced_motion_conserves_energy():
    drift = energy_drift(_numeric_model(PLANT), P, [math.pi - 0.7, 0.9, 0.0, 1.0])
    assert drift <= 1e-8 * 30.0  # scale: (m1 lc1 + m2 (l1 + lc2)) g ~ 24.5 J


# -- the book's normal form, input map and partial derivatives, in Spong's coordinates -----------------

def _to_module(expr, B, nf):
    return to_module(PLANT, expr, B, nf)


def _close(a, b, nf):
    return close(a, b, nf, P, seed=RNG_SEED + 1)


def test_book_normal_form_4_88_right_a70_copied_from_the_acrobot():
    """(4.88.b) f = -(h2 + phi2)/m22 and (4.88.c) g = -m21/m22 are right (q1 from the horizontal);
    (A.70.b)-(A.70.c) repeat the acrobot's f1 = -(h1 + phi1)/m11, g1 = -m12/m11, which are wrong here."""
    nf = PLANT.normal_form()
    B = book_symbols()
    assert _close(nf.f[0], _to_module(-(B["h2"] / B["m22"] + B["phi2"] / B["m22"]), B, nf), nf)  # (4.88.b)
    assert _close(nf.g[0], _to_module(-B["m12"] / B["m22"], B, nf), nf)                          # (4.88.c)
    assert not _close(nf.f[0], _to_module(-(B["h1"] / B["m11"] + B["phi1"] / B["m11"]), B, nf), nf)  # (A.70.b)
    assert not _close(nf.g[0], _to_module(-B["m12"] / B["m11"], B, nf), nf)                          # (A.70.c)


def test_book_input_map_a69_is_wrong():
    """(A.69) reuses the acrobot's numerator; the right map is
    tau = (Delta/m22) u + (m22 h1 - m12 h2 + m22 phi1 - m12 phi2)/m22."""
    nf = PLANT.normal_form()
    B = book_symbols()
    m11, m12, m22 = B["m11"], B["m12"], B["m22"]
    delta = m11 * m22 - m12**2
    right = delta / m22 * B["u"] + (m22 * B["h1"] - m12 * B["h2"] + m22 * B["phi1"] - m12 * B["phi2"]) / m22
    printed = m22 / delta * ((m11 * B["h2"] - m12 * B["h1"] + m11 * B["phi2"] - m12 * B["phi1"]) / m22
                             + delta / m22 * B["u"])
    u_mod = nf.u[0]
    derived = nf.alpha[0] + nf.beta[0, 0] * u_mod
    for u_val in (0.0, 3.0, -7.0):
        assert _close(derived.subs(u_mod, u_val), _to_module(right, B, nf).subs(B["u"], u_val), nf)
        assert not _close(derived.subs(u_mod, u_val), _to_module(printed, B, nf).subs(B["u"], u_val), nf)


def test_book_partial_derivatives_4_99_4_105_are_the_acrobots():
    """(4.99)-(4.105) repeat (4.78)-(4.84), the acrobot's partials; the pendubot's f = -(h2 + phi2)/m22
    has m22 constant and depends on p1 only."""
    B = book_symbols()
    q1, q2, p1, p2 = B["q1"], B["q2"], B["p1"], B["p2"]
    m11, m22, Ml, M1, M2 = B["m11"], B["m22"], B["Ml"], B["M1"], B["M2"]
    f = -(B["h2"] + B["phi2"]) / m22
    g = -B["m12"] / m22
    nf = PLANT.normal_form()

    def same(a, b):
        return _close(_to_module(a, B, nf), _to_module(b, B, nf), nf)

    assert not same(sp.diff(f, p1), 2 * Ml * sp.sin(q2) * p2 / m11)                 # (4.99)
    assert same(sp.diff(f, p1), -2 * Ml * sp.sin(q2) * p1 / m22)
    assert sp.diff(f, p2) == 0                                                        # (4.100) is not 0
    assert sp.diff(g, q1) == 0                                                        # (4.101) right
    assert not same(sp.diff(g, q2), -M1 * (M2 + Ml) * sp.sin(q2) / m11**2)           # (4.102)
    assert same(sp.diff(g, q2), Ml * sp.sin(q2) / m22)
    assert same(sp.diff(f, q1), B["phi_pp"] * sp.sin(q1 + q2) / m22)                 # (4.103) has phi' and m11
    assert same(sp.diff(g, q2, 2), Ml * sp.cos(q2) / m22)                            # (4.105) differs


def _coupling() -> float:
    """a in g = -(1 + a cos theta2): the elbow's inertial coupling to the shoulder, m2 l1 lc2 / (I2 + m2 lc2^2)."""
    return P["m2"] * P["l1"] * P["lc2"] / (P["I2"] + P["m2"] * P["lc2"] ** 2)


@pytest.mark.parametrize("K1,K2,hsat", [(-0.86, -0.036, 0.0), (-0.95, -0.2, 0.0), (-0.86, -0.036, 0.5)])
def test_psi_at_rest_is_one_plus_the_bounded_K1_times_the_coupling(K1, K2, hsat):
    """What stops the law from the book's condition (docs/book-errata.md): at rest psi is
    1 + s'(h) K1 (1 + a cos theta2), whatever theta1 and K2, so it vanishes where
    s'(h) |K1| (1 + a cos theta2) = 1; a bound on h (s' < 1) brings that zero nearer."""
    from rtctl.controller.backstepping import derive_law

    law = derive_law(PLANT)
    s = law.symbols
    values = dict(zip(s.params.values(), PLANT.param_vector({})))
    values.update({s.K1[0]: K1, s.K2[0]: K2, s.hsat[0]: hsat, s.sat[0]: 0.0, s.p[0]: 0.0, s.p[1]: 0.0})
    psi = sp.lambdify(tuple(s.q), law.psi[0].subs(values))
    a = _coupling()
    for theta1, theta2 in ((0.0, 0.0), (0.7854, 1.047), (-1.0, 1.35), (2.0, -2.0)):
        s_prime = (1 + hsat ** 2 * (K1 * theta2) ** 2) ** -1.5
        assert float(psi(theta1, theta2)) == pytest.approx(1 + s_prime * K1 * (1 + a * math.cos(theta2)), abs=1e-9)


def test_the_zero_dynamics_are_stable_only_for_K1_between_minus_one_and_minus_one_over_1_plus_a():
    """Where psi at rest keeps its sign: K1 in (-1, -1/(1 + a)) = (-1, -0.571), the only
    window of K1 (any K2 in [-3, 3]) with stable zero dynamics, keeps psi from vanishing at rest only
    while |theta2| < arccos((1/|K1| - 1)/a) < pi/2 (1.35 rad for the shipped K1 = -0.86)."""
    from rtctl.controller.linear import zero_dynamics_eigs

    a = _coupling()
    assert -1 / (1 + a) == pytest.approx(-0.571, abs=1e-3)

    def stable_somewhere(K1: float) -> bool:
        return any(np.max(zero_dynamics_eigs(PLANT, np.array([[K1]]), np.array([[K2]])).real) < -0.05
                   for K2 in np.linspace(-3.0, 3.0, 121))

    assert [stable_somewhere(K1) for K1 in (-0.5, -0.56, -0.6, -0.8, -0.95, -1.05, -1.5, -3.0)] == \
        [False, False, True, True, True, False, False, False]
    assert math.acos((1 / 0.86 - 1) / a) == pytest.approx(1.35, abs=0.01)
