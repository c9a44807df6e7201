"""TORA (translational oscillator with a rotational actuator): the plant of section 4.2.

The benchmark of Bupp, Bernstein & Coppola (1998), derived by Lagrange:

- the platform, mass ``M``, displacement ``x`` along the spring axis, linear
  spring ``K`` to the fixed frame (``x = 0`` unstretched);
- the rotor (proof mass), mass ``m`` with its centre of mass at eccentricity
  ``r`` from the rotation axis fixed on the platform, inertia ``J`` (the book's ``I``) about its
  centre of mass, angle ``theta`` (positive counter-clockwise) with
  ``theta = 0`` the proof mass perpendicular to the spring axis, so that the
  coupling is ``m r cos(theta)`` as in the book's (A.12).

The whole system moves in a horizontal plane (section 4.2: "Assuming that the
platform moves in the horizontal plane"; Fig. 4.8 is a top view), so gravity does
no work: the book's gravity term (A.15) is not part of this model (see
docs/book-errata.md). The rotor torque ``tau`` acts on ``theta``. Every
``theta`` with ``x = 0`` is an equilibrium; the origin is the one stabilised.
"""

from __future__ import annotations

from .base import BookGains, Plant, lagrangian_dynamics

# Table 4.3 (SI units). The table has no rotor inertia: J = 0 (a point proof mass) is this
# project's default; Table 4.3's l1 = 0.1 and l2 = 0.148 appear in no equation of the model.
PARAMS = {
    "M": 2.7,    # platform mass, kg
    "m": 0.2,    # rotor (proof mass) mass, kg
    "r": 0.18,   # rotor eccentricity, m (Table 4.3's R)
    "J": 0.0,    # rotor inertia about its centre of mass, kg m^2 (the book's I; not in Table 4.3)
    "K": 300.0,  # spring stiffness, N/m
}
UNITS = {"M": "kg", "m": "kg", "r": "m", "J": "kg m^2", "K": "N/m"}


def _dynamics(q, p, tau, P):
    import sympy as sp

    x, th = q["x"], q["theta"]
    xd, thd = p["x"], p["theta"]
    M, m, r, J, K = (P[k] for k in ("M", "m", "r", "J", "K"))
    # proof mass centre in the horizontal plane: along the spring axis, and across it
    c = sp.Matrix([x + r * sp.sin(th), r * sp.cos(th)])
    v = c.diff(x) * xd + c.diff(th) * thd
    T = M * xd**2 / 2 + m * v.dot(v) / 2 + J * thd**2 / 2
    V = K * x**2 / 2
    return lagrangian_dynamics(T, V, [x, th], [xd, thd], [0, tau["tau"]])


PLANT = Plant(
    name="tora",
    title="TORA: translational oscillator with a rotational actuator (section 4.2)",
    q_names=("x", "theta"),
    unactuated=("x",),
    actuated=("theta",),
    input_names=("tau",),
    input_units=("N m",),
    params=PARAMS,
    param_units=UNITS,
    dynamics=_dynamics,
    equilibrium="platform at the unstretched spring position (x = 0), rotor at rest at theta = 0",
    book_gains=BookGains(K=((0.5,),), c1=5.0, c2=5.0, lam=0.05, source="Table 4.4 (k = 0.5)"),
    book_initial_condition={"x": 1.0, "theta": 3.141592653589793 / 3},
    book_section="4.2, A.2",
    input_limit=None,
    # The platform's swing can only be damped as fast as the rotor's bounded reaction allows:
    # with |theta| < pi/2 (where the coupling m r cos(theta), and psi, keep their sign) the
    # proof mass moves at most r = 0.18 m against the platform, a force on the centre of mass
    # of at most K m r / (M + m) = 3.7 N, which takes an amplitude of 1 m down by at most
    # (2/pi) 3.7 / ((M + m) omega) = 0.08 m/s (omega = 10.2 rad/s): 12 s or more from the
    # book's condition. 30 s is this project's span, 20 s the physical limit's horizon.
    book_duration_s=30.0,
    limit_horizon_s=20.0,
    state_units={"x": "m", "theta": "rad", "x_dot": "m/s", "theta_dot": "rad/s"},
    notes=(
        "Initial condition of section 4.2.2 (q1 = 1, q2 = pi/3): a 1 m platform displacement, "
        "large for a 0.18 m rotor. Horizontal plane: no gravity. The book's figures carry no "
        "time axis in the text: 30 s is this project's span (the swing needs 12 s or more to die "
        "out with the rotor's bounded reaction)."
    ),
)
