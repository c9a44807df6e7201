"""Underactuated surface vessel (plants.usv): the model against hand computations,
the body-frame 3-DOF model of Fossen / Pettersen & Egeland (independently written,
with unequal surge and sway masses), energy and power balance, and the book's
section 5.2 / appendix A.8 (whose sway equation (A.96) is misprinted)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import plants
from plants.usv import PLANT
from .helpers import accelerations_fn as _acc_fn, normal_form_fn as _nf_fn, rel_err as _rel

P = dict(PLANT.params)
RNG_SEED = 52


def _random_params(rng):
    return {"m_x": rng.uniform(50, 300), "m_y": rng.uniform(50, 300), "Iz": rng.uniform(10, 120),
            "c_x": rng.uniform(0, 150), "c_y": rng.uniform(0, 150), "c_z": rng.uniform(0, 80)}


def _body_velocities(x):
    th, xd, yd = x[2], x[3], x[4]
    c, s = math.cos(th), math.sin(th)
    return xd * c + yd * s, -xd * s + yd * c, x[5]


def test_registry_and_metadata():
    if "usv" in plants.NAMES:
        assert plants.get("usv") is PLANT
    assert PLANT.q_names == ("x", "y", "theta")
    assert PLANT.unactuated == ("y",) and PLANT.actuated == ("x", "theta")
    assert PLANT.input_names == ("F", "T")
    # Table 5.3 (SI) and Table 5.4
    assert P == {"m_x": 200.0, "m_y": 200.0, "Iz": 80.0, "c_x": 70.0, "c_y": 100.0, "c_z": 50.0}
    gains = PLANT.book_gains
    assert gains.K == ((1.15,), (0.0,)) and (gains.c1, gains.c2, gains.lam) == (5.0, 5.0, 0.01)
    # Sect. 5.2.2: q1 = y = 0.8, q2 = [x theta] = [-0.19 pi/2], p1 = 0.1, p2 = [1.6 pi/2]
    x0 = dict(zip(PLANT.state_names, PLANT.initial_state()))
    assert x0 == pytest.approx({"x": -0.19, "y": 0.8, "theta": math.pi / 2,
                                "x_dot": 1.6, "y_dot": 0.1, "theta_dot": math.pi / 2})


def test_normal_form_is_the_corrected_a97():
    nf = PLANT.normal_form()
    th, xd, yd, thd = sp.Symbol("theta", real=True), *(sp.Symbol(n, real=True) for n in ("x_dot", "y_dot", "theta_dot"))
    mx, my, cy = (nf.params[k] for k in ("m_x", "m_y", "c_y"))
    assert sp.simplify(nf.g[0] - sp.tan(th)) == 0 and nf.g[1] == 0
    # equal masses: (A.97) y'' = u1 tan + (c_y/m)(x' tan - y'); unequal: plus the Munk term
    munk = -(mx - my) * (xd * sp.cos(th) + yd * sp.sin(th)) * thd / (my * sp.cos(th))
    assert sp.simplify(nf.f[0] - (cy / my * (xd * sp.tan(th) - yd) + munk)) == 0


def test_linearisation_at_the_origin():
    """Hand computation: at rest at the origin f = -(c_y/m_y) y' to first order (no stiffness),
    g = [tan 0, 0] = 0 (the sway is linearly uncontrollable: Brockett), beta = diag(m_x, Iz);
    open loop: eigenvalues 0, 0, 0, -c_x/m_x, -c_y/m_y, -c_z/Iz."""
    ev = _nf_fn(PLANT)
    f0, g0, a0, b0 = ev(np.zeros(6))
    assert f0.ravel() == pytest.approx([0.0]) and g0.ravel() == pytest.approx([0.0, 0.0])
    assert a0.ravel() == pytest.approx([0.0, 0.0])
    assert b0 == pytest.approx(np.diag([P["m_x"], P["Iz"]]))
    h = 1e-6
    jac = []
    for i in range(6):
        dx = np.zeros(6)
        dx[i] = h
        jac.append((ev(dx)[0].ravel()[0] - ev(-dx)[0].ravel()[0]) / (2 * h))
    expected = [0, 0, 0, 0, -P["c_y"] / P["m_y"], 0]
    assert jac == pytest.approx(expected, abs=1e-8) and jac[4] == pytest.approx(-0.5)
    # open-loop linearisation of the physical model (F = T = 0)
    acc = _acc_fn(PLANT)
    A = np.zeros((6, 6))
    A[:3, 3:] = np.eye(3)
    for i in range(6):
        dx = np.zeros(6)
        dx[i] = h
        A[3:, i] = (acc(dx, [0, 0]) - acc(-dx, [0, 0])) / (2 * h)
    eig = np.sort(np.linalg.eigvals(A).real)
    assert eig == pytest.approx(np.sort([0, 0, 0, -70 / 200, -100 / 200, -50 / 80]), abs=1e-7)


def _fossen_accelerations(x, tau, prm):
    """Independent: M nu' + C(nu) nu + D nu = tau_b in body axes (Fossen 2011, 3 DOF,
    diagonal M and D), then eta'' = d/dt (R(theta) nu)."""
    u, v, r = _body_velocities(x)
    mx, my, Iz, cx, cy, cz = (prm[k] for k in ("m_x", "m_y", "Iz", "c_x", "c_y", "c_z"))
    F, T = tau
    u_dot = (F - cx * u + my * v * r) / mx
    v_dot = (-cy * v - mx * u * r) / my
    r_dot = (T - cz * r - (my - mx) * u * v) / Iz
    th = x[2]
    c, s = math.cos(th), math.sin(th)
    xdd = u_dot * c - v_dot * s - r * (u * s + v * c)
    ydd = u_dot * s + v_dot * c + r * (u * c - v * s)
    return np.array([xdd, ydd, r_dot])


def test_matches_the_independent_body_frame_model():
    acc = _acc_fn(PLANT)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(60):
        prm = _random_params(rng)
        x = rng.normal(0.0, 1.5, 6)
        tau = [rng.normal(0, 300), rng.normal(0, 100)]
        assert _rel(acc(x, tau, prm), _fossen_accelerations(x, tau, prm)) <= 1e-9


def _rk4(fn, x, h, steps):
    for _ in range(steps):
        k1 = fn(x)
        k2 = fn(x + h / 2 * k1)
        k3 = fn(x + h / 2 * k2)
        k4 = fn(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _energy(x, prm):
    u, v, r = _body_velocities(x)
    return (prm["m_x"] * u**2 + prm["m_y"] * v**2 + prm["Iz"] * r**2) / 2


def test_undamped_unforced_hull_conserves_kinetic_energy():
    acc = _acc_fn(PLANT)
    prm = {"m_x": 120.0, "m_y": 260.0, "Iz": 40.0, "c_x": 0.0, "c_y": 0.0, "c_z": 0.0}

    def rhs(x):
        return np.concatenate([x[3:], acc(x, [0.0, 0.0], prm)])

    x0 = np.array([0.3, -0.2, 0.4, 1.0, -0.5, 0.8])
    x1 = _rk4(rhs, x0, 1e-3, 2000)
    assert abs(_energy(x1, prm) - _energy(x0, prm)) / _energy(x0, prm) < 1e-9


def test_power_balance_with_damping_and_inputs():
    """dE/dt = F u + T r - c_x u^2 - c_y v^2 - c_z r^2 at random states."""
    acc = _acc_fn(PLANT)
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(20):
        prm = _random_params(rng)
        x = rng.normal(0.0, 1.0, 6)
        tau = [rng.normal(0, 100), rng.normal(0, 50)]
        xdot = np.concatenate([x[3:], acc(x, tau, prm)])
        h = 1e-6
        dE = (_energy(x + h * xdot, prm) - _energy(x - h * xdot, prm)) / (2 * h)
        u, v, r = _body_velocities(x)
        power = tau[0] * u + tau[1] * r - prm["c_x"] * u**2 - prm["c_y"] * v**2 - prm["c_z"] * r**2
        assert dE == pytest.approx(power, rel=1e-6, abs=1e-6)


def test_book_a96_sway_equation_is_misprinted_and_a97_a98_a99_hold():
    """With the book's single mass (m_x = m_y): the printed third line of (A.96),
    m(-x'' cos + y'' sin) + c_y(-x' cos + y' sin) = 0, is violated by the model's
    accelerations; the corrected one (sway velocity -x' sin + y' cos) holds, and so
    do (A.97) and the input maps (A.98), (A.99)."""
    acc = _acc_fn(PLANT)
    ev = _nf_fn(PLANT)
    m, Iz, cx, cy, cz = P["m_y"], P["Iz"], P["c_x"], P["c_y"], P["c_z"]
    rng = np.random.default_rng(RNG_SEED + 2)
    printed_residuals = []
    for _ in range(30):
        x = rng.normal(0.0, 0.6, 6)
        tau = [rng.normal(0, 300), rng.normal(0, 100)]
        th, xd, yd, thd = x[2], x[3], x[4], x[5]
        c, s = math.cos(th), math.sin(th)
        xdd, ydd, thdd = acc(x, tau)
        # surge and yaw lines of (A.96) hold
        assert m * (xdd * c + ydd * s) + cx * (xd * c + yd * s) == pytest.approx(tau[0], rel=1e-9, abs=1e-9)
        assert Iz * thdd + cz * thd == pytest.approx(tau[1], rel=1e-9, abs=1e-9)
        # corrected sway line holds, the printed one does not
        assert m * (-xdd * s + ydd * c) + cy * (-xd * s + yd * c) == pytest.approx(0.0, abs=1e-9)
        printed_residuals.append(abs(m * (-xdd * c + ydd * s) + cy * (-xd * c + yd * s)))
        # (A.97) with (A.98), (A.99)
        u1 = (tau[0] * c - xd * (cy * s**2 + cx * c**2) + (cy - cx) * yd * s * c) / m
        u2 = (tau[1] - cz * thd) / Iz
        assert xdd == pytest.approx(u1, rel=1e-9, abs=1e-9) and thdd == pytest.approx(u2, rel=1e-9, abs=1e-9)
        assert ydd == pytest.approx(u1 * math.tan(th) + cy / m * (xd * math.tan(th) - yd), rel=1e-9, abs=1e-9)
        f, g, a, b = ev(x)
        assert _rel((a + b @ np.array([[u1], [u2]])).ravel(), tau) <= 1e-9
    assert min(printed_residuals) > 1e-3


def test_book_initial_condition_is_on_the_singularity():
    """theta = pi/2: the surge force cannot act on x, the input map blows up (F ~ m u1 / cos)."""
    ev = _nf_fn(PLANT)
    x0 = np.array(PLANT.initial_state())
    f, g, a, b = ev(x0)
    assert abs(math.cos(x0[2])) < 1e-15
    assert abs(g.ravel()[0]) > 1e15 and abs(b[0, 0]) > 1e15
