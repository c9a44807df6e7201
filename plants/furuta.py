"""Furuta (rotary inverted) pendulum: the plant of section 4.3.

Two rigid bodies, derived by Lagrange from their 3-D kinematics (the book's
appendix A.3 mixes ``l1`` and ``L1``, puts the arm length into the gravity term
and drops the pendulum's own inertia about the vertical; see docs/book-errata.md):

- the arm, driven by the motor about the vertical axis, angle ``phi``, inertia
  ``J1`` about that axis (the arm and hub alone; Table 4.5's arm mass ``m1``
  only enters through ``J1``); the pendulum pivot sits at ``L1`` from the axis;
- the pendulum, mass ``m2``, centre of mass at ``l2`` from its pivot, inertia
  ``J2`` about its centre of mass for any axis across it, slender (no inertia
  about its own long axis); it swings in the plane perpendicular to the arm,
  angle ``theta`` from the upright, positive towards the arm's direction of
  positive rotation, so the coupling is ``+m2 L1 l2 cos(theta)`` as in (A.25).

The motor torque ``tau`` acts on ``phi``. The upright pendulum, arm at rest at
``phi = 0``, is the origin; gravity destabilises ``theta``. This is the
slender-link case of Cazzolato & Prime, "On the dynamics of the Furuta
pendulum" (J. Control Sci. Eng., 2011).
"""

from __future__ import annotations

import math

from .base import BookGains, Plant, lagrangian_dynamics

# Table 4.5 (SI units), read as: J1 arm inertia about the vertical axis, l1 = 0.150 the arm
# length to the pendulum pivot (this module's L1), J2, m2, l2 the pendulum. Table 4.5's
# "I1" = 0.1 and "I2" = 0.148 (no unit fits them) and m1 appear in no equation; g is not in
# the table.
PARAMS = {
    "J1": 3.127e-2,  # arm (and hub) inertia about the vertical axis, kg m^2
    "L1": 0.150,     # axis to pendulum pivot (arm length), m (Table 4.5's l1)
    "m2": 0.098,     # pendulum mass, kg
    "l2": 0.215,     # pendulum pivot to its centre of mass, m
    "J2": 2.169e-3,  # pendulum inertia about its centre of mass (across the pendulum), kg m^2
    "g": 9.81,       # gravity, m/s^2
}
UNITS = {"J1": "kg m^2", "L1": "m", "m2": "kg", "l2": "m", "J2": "kg m^2", "g": "m/s^2"}


def _dynamics(q, p, tau, P):
    import sympy as sp

    ph, th = q["phi"], q["theta"]
    phd, thd = p["phi"], p["theta"]
    J1, L1, m2, l2, J2, g = (P[k] for k in ("J1", "L1", "m2", "l2", "J2", "g"))
    radial = sp.Matrix([sp.cos(ph), sp.sin(ph), 0])      # along the arm
    tangent = sp.Matrix([-sp.sin(ph), sp.cos(ph), 0])    # horizontal, across the arm
    up = sp.Matrix([0, 0, 1])
    axis = sp.sin(th) * tangent + sp.cos(th) * up        # pendulum, pivot to centre of mass
    com = L1 * radial + l2 * axis
    v = com.diff(ph) * phd + com.diff(th) * thd
    # pendulum angular velocity: the arm's spin about the vertical plus its swing about the arm
    omega = phd * up - thd * radial
    omega_across = omega - omega.dot(axis) * axis       # slender: no inertia about its long axis
    # the arm angle drops out of the speeds (symmetry): trigsimp removes sin^2(phi) + cos^2(phi)
    T = J1 * phd**2 / 2 + sp.trigsimp(sp.expand(m2 * v.dot(v) / 2 + J2 * omega_across.dot(omega_across) / 2))
    V = m2 * g * com[2]
    return lagrangian_dynamics(T, V, [ph, th], [phd, thd], [tau["tau"], 0])


PLANT = Plant(
    name="furuta",
    title="Furuta (rotary inverted) pendulum (section 4.3)",
    q_names=("phi", "theta"),
    unactuated=("theta",),
    actuated=("phi",),
    input_names=("tau",),
    input_units=("N m",),
    params=PARAMS,
    param_units=UNITS,
    dynamics=_dynamics,
    equilibrium="pendulum upright (theta = 0), arm at rest at phi = 0",
    book_gains=BookGains(K=((1.35,),), c1=15.0, c2=15.0, lam=0.05, source="Table 4.6 (k = 1.35)"),
    book_initial_condition={"phi": 3.141592653589793 / 3, "theta": 3.141592653589793 / 6},
    book_section="4.3, A.3",
    # The book gives no hardware for this rig. The limit is a common rotary lab rig's motor:
    # the Quanser SRV02 servo (high gear, Kg = 70) at its 10 V rating, stall torque
    # eta_g Kg eta_m k_t V / R_m = 0.9 * 70 * 0.69 * 7.68e-3 * 10 / 2.6 = 0.99 N m at the arm.
    input_limit=(1.0,),
    book_duration_s=10.0,
    state_units={"phi": "rad", "theta": "rad", "phi_dot": "rad/s", "theta_dot": "rad/s"},
    notes=(
        "Initial condition of section 4.3.2 (arm q1 = phi = pi/3, pendulum q2 = theta = pi/6). "
        "The book's g in z1 is the non-collocated one of (A.33); this project's law uses the "
        "collocated g, so the same k gives a different closed loop. The book's figures carry no "
        "time axis in the text: 10 s is this project's span."
    ),
    hanging={"theta": math.pi},  # the pendulum down, at rest: where a swing-up starts
    # the pendulum about its pivot on the arm (the arm held still: the swing's energy)
    pendulum=lambda P: (P["J2"] + P["m2"] * P["l2"] ** 2, P["m2"] * P["g"] * P["l2"]),
)
