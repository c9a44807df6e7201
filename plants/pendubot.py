"""Pendubot: the two-link robot of section 4.5, actuated at the shoulder only.

The same bodies, parameters and coordinates as :mod:`plants.acrobot` (Table 4.9
equals Table 4.7): ``theta1`` link 1 from the upright, ``theta2`` the elbow angle
relative to link 1 (as in the book's A.55-A.62 and Spong's pendubot), so the
unactuated coordinate is the relative elbow angle. The torque ``tau1`` acts at
the shoulder (on ``theta1``). Both links upright is the origin. The book's
appendix A.5 copies the acrobot's normal form and input map; see
docs/book-errata.md.
"""

from __future__ import annotations

from .acrobot import TWO_LINK_PARAMS, TWO_LINK_STATE_UNITS, TWO_LINK_UNITS, two_link_dynamics
from .base import BookGains, Plant


def _dynamics(q, p, tau, P):
    return two_link_dynamics(q, p, tau["tau1"], 0, P)


PLANT = Plant(
    name="pendubot",
    title="Pendubot (section 4.5)",
    q_names=("theta1", "theta2"),
    unactuated=("theta2",),
    actuated=("theta1",),
    input_names=("tau1",),
    input_units=("N m",),
    params=TWO_LINK_PARAMS,
    param_units=TWO_LINK_UNITS,
    dynamics=_dynamics,
    equilibrium="both links upright (theta1 = 0 from the upright, elbow straight theta2 = 0)",
    book_gains=BookGains(K=((1.5,),), c1=5.0, c2=5.0, lam=0.05, source="Table 4.10 (K = 1.5)"),
    book_initial_condition={"theta1": 3.141592653589793 / 4, "theta2": 3.141592653589793 / 3},
    book_section="4.5, A.5",
    input_limit=None,
    book_duration_s=10.0,
    # With the elbow held within +-pi/2 the book's condition is 0.996 x of what 3 s of any
    # input reaches, and 1.23 x of what 6 s does: the default 3 s called it infeasible.
    limit_horizon_s=6.0,
    state_units=TWO_LINK_STATE_UNITS,
    notes=(
        "Initial condition of section 4.5.2 (q1 = pi/4, q2 = pi/3), read in this module's "
        "upright-zero coordinates (A.61 measures q1 from the horizontal). The book's figures "
        "carry no time axis in the text: 10 s is this project's span."
    ),
)
