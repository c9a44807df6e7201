"""Cart-pole and crane against a second, independent derivation (Newton-Euler by hand).

Free bodies: the cart (M) pushed by F, braked by b xdot and by the pivot force;
the pendulum (m, J about its centre of mass) under gravity and the pivot force.
Eliminating the pivot force gives, for the pendulum's centre of mass at
(x - l sin th, l cos th) (upright) or (x + l sin th, -l cos th) (hanging):

    (M + m) xdd + s m l cos th thdd - s m l sin th thd^2 = F - b xd
    (J + m l^2) thdd + s m l cos th xdd - m g l sin th * (+1 upright, -1 hanging) = -b_th thd

with s = -1 upright (the centre of mass moves opposite to x for positive th), +1 hanging.
"""

import numpy as np
import pytest

import plants

from .helpers import numeric_model, rel_err


def newton_euler(x, F, P, hanging):
    M, m, l, J, b, bt, g = P
    _, th, xd, thd = x
    s = 1.0 if hanging else -1.0
    grav = -1.0 if hanging else 1.0
    A = np.array([[M + m, s * m * l * np.cos(th)], [s * m * l * np.cos(th), J + m * l * l]])
    rhs = np.array([F - b * xd + s * m * l * np.sin(th) * thd**2, grav * m * g * l * np.sin(th) - bt * thd])
    return np.linalg.solve(A, rhs)


@pytest.mark.parametrize("name,hanging", [("cartpole", False), ("crane", True)])
def test_matches_newton_euler(name, hanging):
    plant = plants.get(name)
    model = numeric_model(plant)
    rng = np.random.default_rng(5)
    P = np.array(plant.param_vector({"b_theta": 0.003}))
    for _ in range(200):
        x = rng.normal(0.0, 1.0, 4)
        F = rng.normal(0.0, 5.0)
        assert rel_err(model.accelerations(x, np.array([F]), P), newton_euler(x, F, P, hanging)) <= 1e-9


def test_upright_is_unstable_and_hanging_is_stable():
    """Linearised pendulum stiffness: + m g l / (J + m l^2) upright, - hanging (no input)."""
    for name, sign in (("cartpole", 1.0), ("crane", -1.0)):
        plant = plants.get(name)
        model = numeric_model(plant)
        P = np.array(plant.param_vector())
        eps = 1e-6
        f_plus, *_ = model.normal_form(np.array([0.0, eps, 0.0, 0.0]), P)
        M, m, l, J, *_ , g = P
        assert f_plus.item() / eps == pytest.approx(sign * m * g * l / (J + m * l * l), rel=1e-6)


def test_rig_parameters_are_the_books():
    p = plants.get("cartpole")
    assert dict(p.params) | {} == {"M": 1.12, "m": 0.095, "l": 0.402, "J": 0.014, "b": 0.05, "b_theta": 0.0, "g": 9.81}
    assert p.input_limit == (6.0,)


def test_the_rail_is_a_state_limit_of_both_cart_plants_and_bad_limits_are_refused():
    import dataclasses

    import plants
    from rtctl.sim.region import default_state_bound

    for name in ("cartpole", "crane"):
        plant = plants.get(name)
        assert plant.state_limits == {"x": 0.5}
        assert default_state_bound(plant)[plant.q_names.index("x")] == 0.5
    plant = plants.get("cartpole")
    with pytest.raises(ValueError, match="state limits"):
        dataclasses.replace(plant, state_limits={"y": 1.0})
    with pytest.raises(ValueError, match="state limits"):
        dataclasses.replace(plant, state_limits={"x": 0.0})
