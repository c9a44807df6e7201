"""The daemon's numpy-only linearisation and Riccati solution agree with the design
tools' (sympy's exact Jacobians, scipy's expm and solve_discrete_are) on every plant."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import plants
from rtctl.controller.linear import linearise
from rtctl.controller.numeric_linear import linear_model, solve_dare, zoh


@pytest.mark.parametrize("name", plants.NAMES)
def test_the_numeric_linearisation_and_kalman_equations_match_sympy_and_scipy(name):
    plant = plants.get(name)
    A, B, tau_eq = linear_model(plant)
    lin = linearise(plant)
    scale = max(1.0, float(np.max(np.abs(lin.A))))
    np.testing.assert_allclose(A, lin.A, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(B, lin.B, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(tau_eq, lin.tau_eq, rtol=1e-12, atol=1e-12)
    dt, n = 1e-3, plant.n
    Ad, Bd = zoh(lin.A, lin.B, dt)
    E = scipy.linalg.expm(np.block([[lin.A, lin.B], [np.zeros((B.shape[1], 2 * n + B.shape[1]))]]) * dt)
    np.testing.assert_allclose(Ad, E[:2 * n, :2 * n], rtol=0, atol=1e-13)
    np.testing.assert_allclose(Bd, E[:2 * n, 2 * n:], rtol=1e-12, atol=1e-18)
    C = np.hstack([np.eye(n), np.zeros((n, n))])
    G = np.vstack([0.5 * dt**2 * np.eye(n), dt * np.eye(n)])
    Q, R = G @ G.T * 0.01 + 1e-12 * np.eye(2 * n), np.diag(np.full(n, 1e-6))
    P = solve_dare(Ad, C, Q, R)
    expected = scipy.linalg.solve_discrete_are(Ad.T, C.T, Q, R)
    np.testing.assert_allclose(P, expected, rtol=0, atol=1e-9 * float(np.max(np.abs(expected))))


def test_zoh_takes_a_long_period_by_squaring():
    A = np.array([[0.0, 1.0], [-400.0, -2.0]])  # |A dt| = 40: five squarings
    B = np.array([[0.0], [1.0]])
    Ad, Bd = zoh(A, B, 0.1)
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * 0.1)
    np.testing.assert_allclose(Ad, E[:2, :2], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Bd, E[:2, 2:], rtol=1e-10, atol=1e-14)


def test_an_undetectable_plant_is_said_not_to_converge():
    A = np.diag([1.5, 0.5])  # the unstable mode is not measured
    C = np.array([[0.0, 1.0]])
    with pytest.raises(ValueError, match="did not converge"):
        solve_dare(A, C, np.eye(2), np.eye(1))
