"""Cart-pole inverted pendulum: the rig of the book's section 4.6.2.

Two rigid bodies, derived by Lagrange rather than taken from the book's lumped
model (appendix A.6 applies Newton's law to the whole mass M + m at the
pendulum's centre of mass, which is not this rig; see docs/book-errata.md):

- the cart, mass ``M``, at ``x`` on the rail, viscous rail friction ``b``;
- the pendulum, mass ``m``, centre of mass at distance ``l`` from the pivot,
  inertia ``J`` about its centre of mass (0.014 kg m^2 < m l^2, so the book's J
  cannot be about the pivot), optional pivot friction ``b_theta``.

``theta`` is measured from the upright vertical, positive counter-clockwise, so
the centre of mass sits at ``(x - l sin theta, l cos theta)`` as in the book's
equation (A.71). The force ``F`` acts on the cart along the rail.
"""

from __future__ import annotations

import math

from .base import BookGains, Plant, lagrangian_dynamics

# The rig of section 4.6.2 (Rudra et al.): SI units.
RIG_PARAMS = {
    "M": 1.12,       # cart mass, kg
    "m": 0.095,      # pendulum mass, kg
    "l": 0.402,      # pivot to centre of mass, m
    "J": 0.014,      # pendulum inertia about its centre of mass, kg m^2
    "b": 0.05,       # rail viscous friction, kg/s (N s/m)
    "b_theta": 0.0,  # pivot viscous friction, N m s/rad (the book gives none)
    "g": 9.81,       # gravity, m/s^2
}
RIG_UNITS = {"M": "kg", "m": "kg", "l": "m", "J": "kg m^2", "b": "kg/s", "b_theta": "N m s/rad", "g": "m/s^2"}
FORCE_LIMIT_N = 6.0  # the book's rig: motor capable of 16.5 N, used at 6 N
RAIL_HALF_LENGTH_M = 0.5  # the cart's travel either side of the rail centre


def cart_pendulum_dynamics(q, p, tau, P, *, hanging: bool):
    """``M q'' = F`` of a cart with a pendulum, upright (``hanging=False``) or hanging.

    Shared by the cart-pole and the gantry crane: the same rig, the pendulum
    measured from the upright or from the downward vertical.
    """
    import sympy as sp

    x, th = q["x"], q["theta"]
    xd, thd = p["x"], p["theta"]
    M, m, l, J, b, bt, g = (P[k] for k in ("M", "m", "l", "J", "b", "b_theta", "g"))
    if hanging:
        cx, cy = x + l * sp.sin(th), -l * sp.cos(th)
    else:
        cx, cy = x - l * sp.sin(th), l * sp.cos(th)
    vcx = sp.diff(cx, x) * xd + sp.diff(cx, th) * thd
    vcy = sp.diff(cy, th) * thd
    T = M * xd**2 / 2 + m * (vcx**2 + vcy**2) / 2 + J * thd**2 / 2
    V = m * g * cy
    return lagrangian_dynamics(T, V, [x, th], [xd, thd], [tau["F"] - b * xd, -bt * thd])


def _dynamics(q, p, tau, P):
    # sympy symbols are keyed by coordinate name for both q and p
    return cart_pendulum_dynamics(q, p, tau, P, hanging=False)


PLANT = Plant(
    name="cartpole",
    title="Cart-pole inverted pendulum (the rig of section 4.6.2)",
    q_names=("x", "theta"),
    unactuated=("theta",),
    actuated=("x",),
    input_names=("F",),
    input_units=("N",),
    params=RIG_PARAMS,
    param_units=RIG_UNITS,
    dynamics=_dynamics,
    equilibrium="pendulum upright (theta = 0), cart at the rail centre (x = 0)",
    book_gains=BookGains(K=((1.0,),), c1=10.0, c2=10.0, lam=0.001, source="Table 4.11 (k = 1)"),
    book_initial_condition={"theta": 0.1},
    book_section="4.6, A.6",
    input_limit=(FORCE_LIMIT_N,),
    book_duration_s=10.0,
    state_units={"x": "m", "theta": "rad", "x_dot": "m/s", "theta_dot": "rad/s"},
    state_limits={"x": RAIL_HALF_LENGTH_M},
    notes="The book gives no initial condition for the real-time run: 0.1 rad is this project's.",
    hanging={"theta": math.pi},  # the pendulum down, at rest: where a swing-up starts
    pendulum=lambda P: (P["J"] + P["m"] * P["l"] ** 2, P["m"] * P["g"] * P["l"]),
)
