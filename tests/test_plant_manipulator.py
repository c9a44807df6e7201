"""PPR manipulator with a passive revolute joint (plants.manipulator): the model
against hand computations, the joint-space dynamics of the classical underactuated
PPR robot (Oriolo & Nakamura 1991, Arai et al. 1998) written out independently and
mapped to centre-of-percussion coordinates, energy conservation, and the book's
section 5.3 / appendix A.9 (see docs/book-errata.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

import plants
from plants.manipulator import PLANT
from .helpers import accelerations_fn as _acc_fn, normal_form_fn as _nf_fn, rel_err as _rel

P = dict(PLANT.params)
RNG_SEED = 53


def _random_params(rng):
    M, l = rng.uniform(0.2, 3.0), rng.uniform(0.2, 1.5)
    return {"m": rng.uniform(0.2, 3.0), "M": M, "l": l,
            "I_j": M * l**2 + rng.uniform(0.0, 1.0), "k_s": rng.uniform(0.0, 3.0)}


def _A(prm):
    """(I_j (M + m) - M^2 l^2) / (M l): the book's 'M l' of (A.104) for the passive robot."""
    return (prm["I_j"] * (prm["M"] + prm["m"]) - prm["M"] ** 2 * prm["l"] ** 2) / (prm["M"] * prm["l"])


def test_registry_and_metadata():
    if "manipulator" in plants.NAMES:
        assert plants.get("manipulator") is PLANT
    assert PLANT.q_names == ("x", "y", "theta")
    assert PLANT.unactuated == ("y",) and PLANT.actuated == ("x", "theta")
    assert PLANT.input_names == ("F_x", "F_y")
    # Sect. 5.3.2: all plant parameters one; Table 5.5: c1 = c2 = 10, lambda = 0.01, K = [0.57 0]^T
    assert P == {"m": 1.0, "M": 1.0, "l": 1.0, "I_j": 1.0, "k_s": 0.0}
    gains = PLANT.book_gains
    assert gains.K == ((0.57,), (0.0,)) and (gains.c1, gains.c2, gains.lam) == (10.0, 10.0, 0.01)
    x0 = dict(zip(PLANT.state_names, PLANT.initial_state()))
    assert x0 == pytest.approx({"x": 1.0, "y": 0.755, "theta": math.pi / 4,
                                "x_dot": 0.5, "y_dot": 0.5, "theta_dot": 0.0})


def test_normal_form_is_the_book_a103():
    """x'' = u1, theta'' = u2, y'' = u1 tan(theta): f = 0, g = [tan theta, 0] exactly (k_s = 0);
    a spring adds f = -k_s theta / (M l cos theta)."""
    nf = PLANT.normal_form()
    th = sp.Symbol("theta", real=True)
    M, l, k_s = (nf.params[k] for k in ("M", "l", "k_s"))
    assert sp.simplify(nf.g[0] - sp.tan(th)) == 0 and sp.simplify(nf.g[1]) == 0
    assert sp.simplify(nf.f[0] + k_s * th / (M * l * sp.cos(th))) == 0
    assert sp.simplify(nf.f[0].subs(k_s, 0)) == 0


def test_passive_joint_row_is_the_book_constraint():
    """The model's third row is x'' sin - y'' cos = k_s theta / (M l), inputs absent (A.101, 4th line)."""
    model = PLANT.physical_model()
    th = model.q[2]
    assert sp.simplify(model.mass_matrix.row(2) - sp.Matrix([[sp.sin(th), -sp.cos(th), 0]])) == sp.zeros(1, 3)
    assert all(sp.diff(model.forces[2], t) == 0 for t in model.tau)


def test_linearisation_at_the_origin():
    """Hand computation at theta = 0, at rest: the carriage and link move together along x,
    (m + M) x'' = F_x; along y the centre of percussion stays, y_j'' = -d theta'',
    (m + M) y_j'' + M l theta'' = F_y  =>  theta'' = F_y M l / (M^2 l^2 - (m + M) I_j).
    f has no linear part (no stiffness, no damping) and g(0) = 0: y is linearly
    uncontrollable (second-order nonholonomic, Brockett); a spring gives stiffness -k_s/(M l)."""
    ev = _nf_fn(PLANT)
    for prm in (P, {**P, "m": 2.0, "M": 0.5, "l": 0.8, "I_j": 0.6, "k_s": 1.5}):
        f0, g0, a0, b0 = ev(np.zeros(6), prm)
        assert f0.ravel() == pytest.approx([0.0]) and g0.ravel() == pytest.approx([0.0, 0.0])
        assert a0.ravel() == pytest.approx([0.0, 0.0])
        m, M, l, I_j = prm["m"], prm["M"], prm["l"], prm["I_j"]
        assert b0 == pytest.approx(np.diag([m + M, (M**2 * l**2 - (m + M) * I_j) / (M * l)]))
        h = 1e-6
        jac = []
        for i in range(6):
            dx = np.zeros(6)
            dx[i] = h
            jac.append((ev(dx, prm)[0].ravel()[0] - ev(-dx, prm)[0].ravel()[0]) / (2 * h))
        assert jac == pytest.approx([0, 0, -prm["k_s"] / (M * l), 0, 0, 0], abs=1e-8)
    # book parameters: beta(0) = diag(2, -1)
    assert ev(np.zeros(6))[3] == pytest.approx(np.diag([2.0, -1.0]))


def _joint_space_accelerations(xj, tau, prm):
    """Independent: the PPR robot in joint coordinates (x_j, y_j, theta), link centre of
    mass at (x_j + l cos, y_j + l sin), the revolute joint unactuated:
      (m+M) x_j'' - M l sin th'' = F_x + M l cos th'^2
      (m+M) y_j'' + M l cos th'' = F_y + M l sin th'^2
      -M l sin x_j'' + M l cos y_j'' + I_j th'' = -k_s th"""
    m, M, l, I_j, k_s = (prm[k] for k in ("m", "M", "l", "I_j", "k_s"))
    th, thd = xj[2], xj[5]
    c, s = math.cos(th), math.sin(th)
    A = np.array([[m + M, 0.0, -M * l * s], [0.0, m + M, M * l * c], [-M * l * s, M * l * c, I_j]])
    b = np.array([tau[0] + M * l * c * thd**2, tau[1] + M * l * s * thd**2, -k_s * th])
    return np.linalg.solve(A, b)


def _cop_to_joint(x, prm):
    d = prm["I_j"] / (prm["M"] * prm["l"])
    X, Y, th, Xd, Yd, thd = x
    c, s = math.cos(th), math.sin(th)
    return np.array([X - d * c, Y - d * s, th, Xd + d * s * thd, Yd - d * c * thd, thd]), d


def test_matches_the_independent_joint_space_model():
    acc = _acc_fn(PLANT)
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(60):
        prm = _random_params(rng)
        x = rng.normal(0.0, 1.0, 6)
        tau = rng.normal(0.0, 3.0, 2)
        xj, d = _cop_to_joint(x, prm)
        xjdd, yjdd, thdd = _joint_space_accelerations(xj, tau, prm)
        th, thd = x[2], x[5]
        ref = [xjdd - d * math.sin(th) * thdd - d * math.cos(th) * thd**2,
               yjdd + d * math.cos(th) * thdd - d * math.sin(th) * thd**2, thdd]
        assert _rel(acc(x, tau, prm), ref) <= 1e-9


def test_unforced_robot_conserves_energy():
    acc = _acc_fn(PLANT)
    prm = {"m": 0.7, "M": 1.3, "l": 0.6, "I_j": 0.9, "k_s": 2.0}

    def rhs(x):
        return np.concatenate([x[3:], acc(x, [0.0, 0.0], prm)])

    def energy(x):
        xj, _ = _cop_to_joint(x, prm)
        th, thd = x[2], x[5]
        vc = np.array([xj[3] - prm["l"] * math.sin(th) * thd, xj[4] + prm["l"] * math.cos(th) * thd])
        return (prm["m"] * (xj[3] ** 2 + xj[4] ** 2) + prm["M"] * vc @ vc
                + (prm["I_j"] - prm["M"] * prm["l"] ** 2) * thd**2 + prm["k_s"] * th**2) / 2

    x0 = np.array([0.2, -0.1, 0.5, 0.4, -0.3, 1.1])
    x1 = _rk4(rhs, x0, 1e-3, 2000)
    assert abs(energy(x1) - energy(x0)) / energy(x0) < 1e-9


def _rk4(fn, x, h, steps):
    for _ in range(steps):
        k1 = fn(x)
        k2 = fn(x + h / 2 * k1)
        k3 = fn(x + h / 2 * k2)
        k4 = fn(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _book_a104(x, tau, prm, ml):
    th, thd = x[2], x[5]
    c, s = math.cos(th), math.sin(th)
    u1 = (tau[0] * c + tau[1] * s - ml * thd**2) * c / (prm["M"] + prm["m"])
    u2 = (tau[0] * s - tau[1] * c) / ml
    return np.array([u1, u2])


def test_book_a104_holds_for_the_book_parameters_only():
    """(A.104) u1 = (u_x cos + u_y sin - M l th'^2) cos / (M + m), u2 = (u_x sin - u_y cos) / (M l).
    For the passive robot the 'M l' is A = (I_j (M + m) - M^2 l^2) / (M l), which equals M l for
    the book's all-ones parameters (A = 1) but not in general."""
    acc = _acc_fn(PLANT)
    rng = np.random.default_rng(RNG_SEED + 1)
    for _ in range(20):
        x = rng.normal(0.0, 0.5, 6)
        tau = rng.normal(0.0, 3.0, 2)
        qdd = acc(x, tau)
        assert _rel(qdd[[0, 2]], _book_a104(x, tau, P, P["M"] * P["l"])) <= 1e-9
        assert qdd[1] == pytest.approx(qdd[0] * math.tan(x[2]), rel=1e-9, abs=1e-12)
        prm = {"m": 2.0, "M": 0.5, "l": 0.8, "I_j": 0.6, "k_s": 0.0}
        qdd = acc(x, tau, prm)
        assert _rel(qdd[[0, 2]], _book_a104(x, tau, prm, _A(prm))) <= 1e-9
        assert _rel(qdd[[0, 2]], _book_a104(x, tau, prm, prm["M"] * prm["l"])) > 1e-3


def test_book_a101_is_a_fully_actuated_robot_with_a_slaved_torque():
    """The book's own (A.101): joint coordinates, link centre of mass at (x - l cos, y - l sin),
    a torque u_theta on the revolute joint and I its inertia about the joint. With
    u_theta = (I / (M l)) (u_x sin - u_y cos) (A.102) the joint's normal acceleration vanishes,
    so (A.101)'s fourth line holds and (A.103), (A.104) follow for any parameters. This is
    what the book simulates; the robot of its prose has u_theta = 0 (modelled in plants.manipulator)."""
    rng = np.random.default_rng(RNG_SEED + 2)
    for _ in range(20):
        m, M, l = rng.uniform(0.3, 2.0, 3)
        I = M * l**2 + rng.uniform(0.0, 1.0)
        th, thd = rng.normal(0.0, 0.6), rng.normal(0.0, 1.0)
        ux, uy = rng.normal(0.0, 2.0, 2)
        c, s = math.cos(th), math.sin(th)
        u_th = I / (M * l) * (ux * s - uy * c)
        # Lagrange for the book's geometry: (m+M) a_j + M l th'' n + M l th'^2 e = u, n = (s, -c)
        A = np.array([[m + M, 0.0, M * l * s], [0.0, m + M, -M * l * c], [M * l * s, -M * l * c, I]])
        b = np.array([ux - M * l * thd**2 * c, uy - M * l * thd**2 * s, u_th])
        xdd, ydd, thdd = np.linalg.solve(A, b)
        assert xdd * s - ydd * c == pytest.approx(0.0, abs=1e-9)
        u1, u2 = _book_a104([0, 0, th, 0, 0, thd], [ux, uy], {"m": m, "M": M}, M * l)
        assert (xdd, thdd) == pytest.approx((u1, u2), rel=1e-9, abs=1e-9)


def test_singular_where_the_link_is_across_the_x_rail():
    """Like the USV, x'' cannot be assigned when theta = +-pi/2 (g = tan theta)."""
    ev = _nf_fn(PLANT)
    f, g, a, b = ev(np.array([0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0]))
    assert abs(g.ravel()[0]) > 1e15
    f, g, a, b = ev(np.array(PLANT.initial_state()))    # the book's theta = pi/4 is fine
    assert g.ravel()[0] == pytest.approx(1.0)
