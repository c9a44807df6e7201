"""Gantry crane: the rig of section 4.7, the cart-pole's pendulum hanging.

Same bodies and parameters as :mod:`plants.cartpole`; ``theta`` is measured
from the downward vertical (positive counter-clockwise), so the hanging
equilibrium is the origin and gravity restores. The book's equation (4.126)
keeps the inverted pendulum's gravity sign, which makes hanging unstable; see
docs/book-errata.md.
"""

from __future__ import annotations

from .base import BookGains, Plant
from .cartpole import FORCE_LIMIT_N, RAIL_HALF_LENGTH_M, RIG_PARAMS, RIG_UNITS, cart_pendulum_dynamics


def _dynamics(q, p, tau, P):
    return cart_pendulum_dynamics(q, p, tau, P, hanging=True)


PLANT = Plant(
    name="crane",
    title="Gantry crane (the rig of section 4.7, pendulum hanging)",
    q_names=("x", "theta"),
    unactuated=("theta",),
    actuated=("x",),
    input_names=("F",),
    input_units=("N",),
    params=RIG_PARAMS,
    param_units=RIG_UNITS,
    dynamics=_dynamics,
    equilibrium="payload hanging at rest (theta = 0), cart at the rail centre (x = 0)",
    book_gains=BookGains(K=((0.75,),), c1=4.0, c2=4.0, lam=0.001, source="Table 4.12 (k = 0.75)"),
    book_initial_condition={"theta": 0.3},
    book_section="4.7, A.6",
    input_limit=(FORCE_LIMIT_N,),
    book_duration_s=20.0,
    state_units={"x": "m", "theta": "rad", "x_dot": "m/s", "theta_dot": "rad/s"},
    state_limits={"x": RAIL_HALF_LENGTH_M},
    notes="The book gives no initial condition: 0.3 rad is this project's.",
)
