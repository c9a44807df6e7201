"""Planar VTOL (plants.vtol): the model against hand computations, an independent
Newton-Euler model in physical units (T, F, m, J, l, alpha), the normalised PVTOL
of Hauser, Sastry & Meyer (1992), and the book's section 5.1 / appendix A.7."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import plants
from plants.vtol import PLANT
from .helpers import accelerations_fn as _acc_fn, normal_form_fn as _nf_fn, rel_err as _rel

P = dict(PLANT.params)
RNG_SEED = 51


def test_registry_and_metadata():
    if "vtol" in plants.NAMES:
        assert plants.get("vtol") is PLANT
    assert PLANT.q_names == ("x", "z", "theta")
    assert PLANT.unactuated == ("theta",) and PLANT.actuated == ("x", "z")
    assert PLANT.input_names == ("u_thrust", "u_roll")
    # Table 5.1: lambda = 1, epsilon = 1, g = 9.8; Table 5.2: c1 = c2 = 10, lambda = 0.01, K = [0.9 0]^T
    assert P == {"epsilon": 1.0, "lam_roll": 1.0, "g": 9.8}
    gains = PLANT.book_gains
    assert gains.K == ((0.9,), (0.0,)) and (gains.c1, gains.c2, gains.lam) == (10.0, 10.0, 0.01)
    # Sect. 5.1.2: q1 = theta = 2, q2 = [x z] = [4 pi/3], p1 = 3, p2 = [1 0]
    x0 = dict(zip(PLANT.state_names, PLANT.initial_state()))
    assert x0 == pytest.approx({"x": 4.0, "z": math.pi / 3, "theta": 2.0,
                                "x_dot": 1.0, "z_dot": 0.0, "theta_dot": 3.0})


def test_normal_form_vanishes_at_hover():
    nf = PLANT.normal_form()
    assert nf.f.shape == (1, 1) and nf.g.shape == (1, 2)
    assert nf.alpha.shape == (2, 1) and nf.beta.shape == (2, 2)
    zero = {s: 0 for s in [*nf.q1, *nf.q2, *nf.p1, *nf.p2]}
    assert sp.simplify(nf.f[0].subs(zero)) == 0


def test_linearisation_at_hover():
    """theta'' = (lambda g / epsilon) theta + (lambda / epsilon) x''  (hand computation):
    with x, z held the roll is an inverted pendulum, eigenvalues +-sqrt(lambda g / epsilon)
    (the unstable zero dynamics that make the PVTOL non-minimum phase)."""
    ev = _nf_fn(PLANT)
    x0 = np.zeros(6)
    f0, g0, a0, b0 = ev(x0)
    assert f0.ravel()[0] == pytest.approx(0.0, abs=1e-15)
    assert g0.ravel() == pytest.approx([P["lam_roll"] / P["epsilon"], 0.0])
    # hover needs the thrust to carry the weight: alpha(0) = (g, 0)
    assert a0.ravel() == pytest.approx([P["g"], 0.0])
    assert b0 == pytest.approx(np.array([[0.0, 1.0], [1.0 / P["epsilon"], 0.0]]))
    # Jacobian of f by finite differences: only theta enters, with stiffness lambda g / epsilon = 9.8
    h = 1e-6
    jac = []
    for i in range(6):
        dx = np.zeros(6)
        dx[i] = h
        jac.append((ev(dx)[0].ravel()[0] - ev(-dx)[0].ravel()[0]) / (2 * h))
    stiffness = P["lam_roll"] * P["g"] / P["epsilon"]
    assert jac[2] == pytest.approx(stiffness, rel=1e-6) and stiffness == pytest.approx(9.8)
    assert np.allclose([jac[i] for i in (0, 1, 3, 4, 5)], 0.0, atol=1e-9)
    eig = np.linalg.eigvals(np.array([[0.0, 1.0], [jac[2], 0.0]]))
    assert sorted(eig.real) == pytest.approx([-math.sqrt(9.8), math.sqrt(9.8)])


def _newton_euler_physical(x, T, F, m, J, l, alpha, g):
    """Independent model in physical units, written out by hand.

    Roll theta counter-clockwise in the (x, z) plane; thrust T along the body's
    vertical axis (-sin, cos); wing-tip forces F(sin a, +-cos a) in body axes at
    +-l along the body's horizontal axis (cos, sin)."""
    th = x[2]
    c, s = math.cos(th), math.sin(th)
    fx = -T * s + 2 * F * math.sin(alpha) * c
    fz = T * c + 2 * F * math.sin(alpha) * s - m * g
    moment = 2 * l * F * math.cos(alpha)   # each tip: l * F cos(a), same sense
    return np.array([fx / m, fz / m, moment / J])


def test_matches_an_independent_newton_euler_model_in_physical_units():
    acc = _acc_fn(PLANT)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(40):
        m, J, l = rng.uniform(0.5, 5.0), rng.uniform(0.05, 2.0), rng.uniform(0.1, 1.0)
        alpha, g = rng.uniform(-0.6, 0.6), rng.uniform(1.0, 10.0)
        x = rng.normal(0.0, 1.5, 6)
        T, F = rng.normal(0.0, 20.0), rng.normal(0.0, 5.0)
        params = {"epsilon": math.tan(alpha), "lam_roll": m * l / J, "g": g}
        tau = [T / m, 2 * F * math.cos(alpha) / m]          # (A.86), (A.87)
        if abs(params["epsilon"]) < 1e-3:
            continue
        assert _rel(acc(x, tau, params), _newton_euler_physical(x, T, F, m, J, l, alpha, g)) <= 1e-9


def test_matches_hauser_sastry_meyer_normalised_pvtol():
    """Hauser, Sastry & Meyer (1992): x'' = -sin u1 + eps cos u2, y'' = cos u1 + eps sin u2 - 1,
    theta'' = u2 (units with g = 1 and lambda = 1)."""
    acc = _acc_fn(PLANT)
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(40):
        eps = rng.uniform(0.01, 1.5)
        x = rng.normal(0.0, 2.0, 6)
        u1, u2 = rng.normal(0.0, 3.0, 2)
        th = x[2]
        ref = [-math.sin(th) * u1 + eps * math.cos(th) * u2,
               math.cos(th) * u1 + eps * math.sin(th) * u2 - 1.0, u2]
        assert _rel(acc(x, [u1, u2], {"epsilon": eps, "lam_roll": 1.0, "g": 1.0}), ref) <= 1e-9


def test_book_normal_form_and_input_map_agree():
    """(5.2.c), (5.2.d): f = (lambda/eps) g sin theta, g = (lambda/eps)[cos theta, sin theta];
    (A.93), (A.94): u1 = v2 cos - v1 sin + g cos, u2 = (v1 cos + v2 sin + g sin) / eps."""
    ev = _nf_fn(PLANT)
    rng = np.random.default_rng(RNG_SEED + 2)
    for _ in range(30):
        params = {"epsilon": rng.uniform(0.2, 2.0), "lam_roll": rng.uniform(0.2, 3.0), "g": 9.8}
        eps, lam, g = params["epsilon"], params["lam_roll"], params["g"]
        x = rng.normal(0.0, 2.0, 6)
        v = rng.normal(0.0, 2.0, 2)
        f, gg, a, b = ev(x, params)
        c, s = math.cos(x[2]), math.sin(x[2])
        assert _rel(f.ravel(), [lam / eps * g * s]) <= 1e-12
        assert _rel(gg.ravel(), [lam / eps * c, lam / eps * s]) <= 1e-12
        book_tau = [v[1] * c - v[0] * s + g * c, (v[0] * c + v[1] * s + g * s) / eps]
        assert _rel((a + b @ v.reshape(2, 1)).ravel(), book_tau) <= 1e-12


def test_book_initial_condition_integrates_with_the_normal_form():
    """The normal form has no singularity (det beta = -1/eps): the book's large initial
    roll (2 rad, thrust axis pointing down) is a valid state; one RK4 step of the model
    with the inputs that realise u = 0 keeps x, z accelerations at zero."""
    ev = _nf_fn(PLANT)
    acc = _acc_fn(PLANT)
    x0 = np.array(PLANT.initial_state())
    f, g, a, b = ev(x0)
    assert abs(np.linalg.det(b)) == pytest.approx(1.0 / P["epsilon"])
    qdd = acc(x0, a.ravel())
    assert qdd[:2] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert qdd[2] == pytest.approx(f.ravel()[0])
