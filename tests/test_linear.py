"""The linear analysis agrees with the nonlinear kernel: the closed loop's Jacobian at
the equilibrium has exactly the zero-dynamics eigenvalues plus the poles of the
(chi, z1, z2) subsystem, for random gains on every plant with n1 = 1."""

import numpy as np
import pytest

import plants
from plants.numeric import compiled_plant
from rtctl.controller.linear import error_subsystem_eigs, linearise, zero_dynamics_eigs, controllability_rank
from rtctl.controller.gains import Gains
from rtctl.controller.kernel import load_kernel


def closed_loop_jacobian(plant, gains):
    kernel = load_kernel(plant)
    cp = compiled_plant(plant)
    L = kernel.layout
    buf = kernel.new_buffer(gains)
    buf[L.offset("dt")] = 0.0
    buf[L.offset("psi_min")] = 0.0
    P = cp.params()
    nx, na = 2 * plant.n, 2 * plant.n + plant.n2

    def field(xa):
        _, out = kernel.evaluate(buf, xa[:nx], xa[nx:])
        return np.concatenate([cp.derivative(xa[:nx], out[L.slice("tau")], P), out[L.slice("z1")]])

    J = np.zeros((na, na))
    h = 1e-6
    for i in range(na):
        e = np.zeros(na)
        e[i] = h
        J[:, i] = (field(e) - field(-e)) / (2 * h)
    return J


def matched(a, b, tol):
    """Every eigenvalue of a has a partner in b (greedy, one to one)."""
    b = list(b)
    for z in a:
        j = int(np.argmin([abs(z - w) for w in b]))
        if abs(z - b[j]) > tol * max(1.0, abs(z)):
            return False
        b.pop(j)
    return not b


@pytest.mark.parametrize("name", ["iwp", "tora", "furuta", "acrobot", "pendubot", "cartpole", "crane", "vtol"])
def test_closed_loop_poles_are_zero_dynamics_plus_error_poles(name):
    plant = plants.get(name)
    rng = np.random.default_rng(7)
    for _ in range(4):
        K1 = rng.uniform(-2, 2, (plant.n2, plant.n1))
        K2 = rng.uniform(-2, 2, (plant.n2, plant.n1))
        c1, c2, lam = rng.uniform(1, 6), rng.uniform(1, 6), rng.uniform(0.05, 1.0)
        gamma = rng.choice([1.0, rng.uniform(0.2, 30.0)])  # the book's coupling, and others
        gains = Gains(K1=tuple(map(tuple, K1)), K2=tuple(map(tuple, K2)), c1=c1, c2=c2, lam=lam, gamma=gamma)
        predicted = np.concatenate([zero_dynamics_eigs(plant, K1, K2),
                                    error_subsystem_eigs(c1, c2, lam, plant.n2, gamma)])
        actual = np.linalg.eigvals(closed_loop_jacobian(plant, gains))
        assert matched(predicted, actual, 1e-4), (predicted, actual)


def test_single_input_inverted_plant_zero_dynamics_need_k_g0_above_one():
    """Cart-pole (K1 = K2 = k): stable zero dynamics exactly for k g0 > 1."""
    plant = plants.get("cartpole")
    g0 = linearise(plant).g0.item()
    for k in np.linspace(0.2, 3.0, 15):
        eigs = zero_dynamics_eigs(plant, [[k]], [[k]])
        assert (np.max(eigs.real) < 0) == (k * g0 > 1.0), (k, eigs)


def test_controllability_of_the_linearisations():
    ranks = {name: controllability_rank(linearise(plants.get(name)).A, linearise(plants.get(name)).B)
             for name in plants.NAMES}
    full = {name: 2 * plants.get(name).n for name in plants.NAMES}
    assert {n for n in plants.NAMES if ranks[n] < full[n]} == {"usv", "manipulator"}
